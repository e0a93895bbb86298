import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimation.analysis import f0_head_correlation, sentence_f0_head_correlation
from estimation.rigid import rigid_pose
from render.errors import AvstimError


def _head_markers(rng, M=6):
    return rng.normal(size=(M, 3)) * [60, 40, 30]


def test_kabsch_recovers_known_rigid_motion():
    rng = np.random.default_rng(0)
    ref = _head_markers(rng)
    T = 20
    truth = np.column_stack([rng.uniform(-10, 10, (T, 3)), rng.uniform(-20, 20, (T, 3))])
    R = Rotation.from_euler("xyz", truth[:, :3], degrees=True)
    markers = np.stack([R[i].apply(ref) + truth[i, 3:] for i in range(T)])
    markers += 0.01 * rng.normal(size=markers.shape)  # sub-0.1 mm tracking noise
    markers[4, 2] = np.nan  # one marker missing: pose from the remaining 5
    markers[7, :4] = np.nan  # only 2 left: no pose
    pose = rigid_pose(markers, ref)
    ok = np.arange(T) != 7
    assert np.all(np.isnan(pose[7]))
    assert np.max(np.abs(pose[ok, :3] - truth[ok, :3])) < 0.05  # deg
    assert np.max(np.abs(pose[ok, 3:] - truth[ok, 3:])) < 0.05  # mm
    # the convention of the track/grid data: p = R p_ref + t with from_euler('xyz', ...)
    back = Rotation.from_euler("xyz", pose[0, :3], degrees=True).apply(ref) + pose[0, 3:]
    assert np.allclose(back, markers[0], atol=0.05)
    # default reference = first complete frame: that frame gets the zero pose
    rel = rigid_pose(markers)
    assert np.allclose(rel[0], 0, atol=1e-9)


@pytest.mark.parametrize("args,msg", [
    ((np.zeros((5, 2, 3)),), "M >= 3"),
    ((np.zeros((5, 4, 2)),), r"expected \(T, M, 3\)"),
    ((np.full((5, 4, 3), np.nan),), "no frame has all head markers"),
    ((np.zeros((5, 4, 3)), np.zeros((3, 3))), "reference has shape"),
])
def test_kabsch_bad_input(args, msg):
    with pytest.raises(AvstimError, match=msg):
        rigid_pose(*args)


def test_f0_head_correlation_per_sentence():
    rng = np.random.default_rng(1)
    sentences = []
    for s in range(5):
        T = 75
        f0 = 120 + 20 * np.sin(np.linspace(0, 3, T) + s) + rng.normal(0, 1, T)
        f0[:10] = 0  # unvoiced: excluded
        pose = rng.normal(size=(T, 6))
        pose[:, 0] = 0.05 * f0 + rng.normal(0, 0.1, T)  # pitch follows F0
        pose[:10] = 1e3  # would wreck r if unvoiced frames were used
        valid = np.ones(T, bool)
        valid[20:25] = False
        pose[20:25] = np.nan  # invalid frames: masked, never propagated
        sentences.append((f0, pose, valid))
    sentences.append((np.zeros(75), np.zeros((75, 6)), None))  # no voiced frames: skipped
    res = f0_head_correlation(sentences)
    assert res["n_sentences"] == 5 and res["components"][0] == "rx"
    assert res["mean_r"][0] > 0.9 and all(abs(r) < 0.5 for r in res["mean_r"][1:])
    assert res["multiple_r_mean"] >= res["mean_abs_r"][0] - 1e-9
    assert res["multiple_r_adj_mean"] <= res["multiple_r_mean"] + 1e-12
    assert all(np.isfinite(v) for v in res["mean_r"])
    one = sentence_f0_head_correlation(*sentences[0])
    assert one["n_frames"] == 75 - 10 - 5
    with pytest.raises(AvstimError, match=r"expected \(T,\) and \(T, 6\)"):
        sentence_f0_head_correlation(np.zeros(10), np.zeros((9, 6)))
