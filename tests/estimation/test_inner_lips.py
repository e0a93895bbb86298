"""Inner lips in the motion model (issue 15): the gap helper, the talker checks, the closure mode,
gap-preserving centring, projection of measured markers by name, and the tracks' marker names."""

import numpy as np
import pytest

from estimation.analysis import (BILABIAL_WORDS, closure_scores, has_inner_lips, inner_gap_mm, onset_window_minima,
                                 silence_mask)
from estimation.closure import close_lips, closure_direction, closure_weight, project_markers, track_basis
from estimation.models import MODELS_DIR, load_pca
from estimation.pca import FacePCA
from estimation.track import FaceTrack
from estimation.train import centre_utterance, inner_indices
from render.errors import AvstimError

NAMES = ("nose_tip", "ul_mid", "ll_mid", "ul_inner_mid", "ll_inner_mid")
INNER_LIP_NAMES = ("ul_inner_mid", "ul_inner_left", "ul_inner_right", "ll_inner_mid", "ll_inner_left",
                   "ll_inner_right", "lc_inner_left", "lc_inner_right")


def _mouth(gaps, *, jaw=None):
    """(T, 5, 3) markers of NAMES: the lower inner lip ``gaps`` mm below the upper one."""
    g = np.asarray(gaps, float)
    m = np.zeros((len(g), 5, 3))
    m[:, 0] = [0, 30, 20]
    m[:, 1] = [0, 2, 5]
    m[:, 2, 1] = -4 - (g if jaw is None else jaw)
    m[:, 3, 1] = 0.0
    m[:, 4, 1] = -g
    return m


def test_inner_gap_by_name_from_arrays_and_tracks():
    m = _mouth([0.3, 2.0, 5.0])
    assert np.allclose(inner_gap_mm(m, NAMES), [0.3, 2.0, 5.0])
    perm = [4, 0, 3, 2, 1]  # any order: found by name
    assert np.allclose(inner_gap_mm(m[:, perm], [NAMES[i] for i in perm]), [0.3, 2.0, 5.0])
    assert np.isclose(inner_gap_mm(m[1], NAMES), 2.0)
    tr = FaceTrack(fps=25.0, face_pcs=np.zeros((3, 1)), head_pose=np.zeros((3, 6)), pca_mean=m[1],
                   pca_basis=np.eye(15)[:1].reshape(1, 5, 3), marker_names=NAMES)
    assert np.allclose(inner_gap_mm(tr), 2.0)
    with pytest.raises(AvstimError, match="no ul_inner_mid / ll_inner_mid"):
        inner_gap_mm(m[:, :3], NAMES[:3])
    with pytest.raises(AvstimError, match="expected"):
        inner_gap_mm(m, NAMES[:4])


def test_onset_windows_silence_and_closure_scores_closed_form():
    fps = 25.0
    T = 50
    t = np.arange(T) / fps
    gap = np.full(T, 4.0)
    gap[t < 0.4] = 0.2  # leading silence, closed
    gap[(t >= 0.72) & (t <= 0.8)] = 0.5  # the /b/ of 'bin' at 0.8 s closes
    gap[(t >= 1.3) & (t <= 1.4)] = 3.0  # 'green' at 1.4 s: apart (window minimum 3.0)
    labels = ["sil", "bin", "sil", "green", "sil"]
    times = [[0, 0.4], [0.8, 1.0], [1.0, 1.1], [1.4, 1.8], [1.8, 2.0]]
    assert np.allclose(onset_window_minima(gap, fps, labels, times, BILABIAL_WORDS), [0.5])
    assert np.allclose(onset_window_minima(gap, fps, labels, times, ("green",)), [3.0])
    sil = silence_mask(T, fps, labels, times)
    assert sil.sum() == 10 and sil[:10].all()  # only the 400 ms stretch counts (>= 300 ms)
    env = np.log(gap + 0.1)
    env_lead = np.roll(env, 2)  # the sound follows the mouth by 2 frames
    r = closure_scores([(gap, env_lead, None, labels, times)], fps, max_lag=4)
    assert r["bilabial_closure_rate"] == 1.0 and r["n_bilabial"] == 1 and r["n_velar"] == 1
    assert np.isclose(r["bilabial_velar_contrast_mm"], 2.5)
    assert r["silence_rest_share"] == 1.0 and np.isclose(r["silence_gap_median_mm"], 0.2)
    assert r["envelope_lag_ms"] == 80.0 and r["envelope_r"] > 0.9  # lag > 0: the mouth leads


def test_centring_keeps_the_inner_gap_and_centres_the_other_markers():
    rng = np.random.default_rng(1)
    m = _mouth(np.abs(rng.normal(2, 1, 30))) + rng.normal(0, 3, 3)  # a session offset
    mean = _mouth([1.0])[0]
    inner = inner_indices(NAMES)
    assert inner == (3, 4)
    c = centre_utterance(m, np.ones(30, bool), mean, inner)
    assert np.allclose(inner_gap_mm(c, NAMES), inner_gap_mm(m, NAMES))  # the recording's own gap
    assert np.allclose(c[:, :3].mean(0), mean[:3])  # the others: own mean removed, the mean added
    assert np.allclose(c[:, 3:].mean(0).mean(0), mean[3:].mean(0))  # inner centroid on the mean's


def test_closure_direction_is_the_conditional_mean_displacement():
    rng = np.random.default_rng(0)
    g = rng.uniform(0, 6, 400)
    m = _mouth(g, jaw=0.5 * g) + 0.01 * rng.normal(size=(400, 5, 3))
    d = closure_direction(m, NAMES)
    # per mm of vertical gap (upper minus lower inner lip): the lower inner lip moves -1, ll_mid -0.5
    assert np.isclose(d[3, 1] - d[4, 1], 1.0)
    assert np.isclose(d[4, 1], -1.0, atol=0.02) and np.isclose(d[2, 1], -0.5, atol=0.02)
    assert np.abs(d[0]).max() < 0.02 and np.abs(d[1]).max() < 0.02  # nose and upper lip stay


def test_close_lips_draws_the_gap_to_the_closure_gap_and_never_opens():
    m = _mouth([3.0, 3.0, 3.0, 0.1])
    d = np.zeros((5, 3))
    d[4, 1] = -1.0  # the lower inner lip carries the gap
    prob = np.array([0.0, 0.65, 1.0, 1.0])
    dy = close_lips(m, prob, NAMES, direction=d, closed_gap_mm=0.4)
    closed = m + dy[:, None, None] * d[None]
    w = closure_weight(prob)
    assert np.allclose(w, [0, 0.5, 1, 1])
    assert np.allclose(inner_gap_mm(closed, NAMES), [3.0, 1.7, 0.4, 0.1])  # (1-w) g + w 0.4, never opened


def _pca(rng, names=NAMES):
    g = rng.uniform(0, 6, 300)
    m = _mouth(g, jaw=0.5 * g) + rng.normal(0, 0.3, (300, len(names), 3))
    pca = FacePCA(n_components=4).fit(m)
    pca.meta = {"marker_names": list(names)}
    return pca, m


def test_project_markers_by_name_and_keeps_the_measured_gap():
    rng = np.random.default_rng(2)
    pca, m = _pca(rng)
    x = m[:20]
    full = project_markers(pca, x, NAMES)
    assert np.allclose(full, pca.transform(x))
    sub = [0, 1, 2]  # an older recording: no inner lips -> least squares on the markers it has
    part = project_markers(pca, x[:, sub], [NAMES[i] for i in sub])
    B = pca.components_[:, sub].reshape(4, -1).T
    want = np.linalg.lstsq(B, (x[:, sub] - pca.mean_[sub]).reshape(20, -1).T, rcond=None)[0].T
    assert np.allclose(part, want)

    class Head:  # a closure head's stored closure mode
        meta = {"direction": closure_direction(m, NAMES).tolist()}

    coef = project_markers(pca, x, NAMES, Head())
    mean, basis = track_basis(pca, Head())
    assert coef.shape == (20, 5) and basis.shape == (5, 5, 3)
    rec = mean + np.einsum("tk,kmc->tmc", coef, basis)
    assert np.allclose(rec[:, 3, 1] - rec[:, 4, 1], x[:, 3, 1] - x[:, 4, 1])  # the measured vertical gap
    assert np.abs(inner_gap_mm(pca.inverse_transform(full), NAMES) - inner_gap_mm(x, NAMES)).max() > 0.05


def test_old_18_marker_track_still_loads(tmp_path):
    names = tuple(f"m{i}" for i in range(18))
    tr = FaceTrack(fps=25.0, face_pcs=np.zeros((3, 2)), head_pose=np.zeros((3, 6)), pca_mean=np.zeros((18, 3)),
                   pca_basis=np.zeros((2, 18, 3)), marker_names=names)
    back = FaceTrack.load(tr.save(tmp_path / "old.npz"))
    assert back.marker_names == names and back.markers().shape == (3, 18, 3)
    assert not has_inner_lips(back.marker_names)


shipped_inner = pytest.mark.skipif(
    not (MODELS_DIR / "face_closure.npz").is_file() or not has_inner_lips(load_pca().meta.get("marker_names", [])),
    reason="shipped models were trained without the inner lips")


@shipped_inner
def test_tracks_carry_the_inner_lip_names_and_close_in_leading_silence(arctic):
    from estimation.audio import load_audio
    from estimation.pipeline import estimate_track

    x, sr = load_audio(arctic)  # the demo audio, as the acceptance line says (an excerpt shifts the levels)
    tr = estimate_track(x, sr)
    assert tr.marker_names[-8:] == INNER_LIP_NAMES and len(tr.marker_names) == 26
    pca = load_pca()
    assert tr.face_pcs.shape[1] == pca.components_.shape[0] + 1  # + the closure mode
    assert tr.rest is not None and inner_gap_mm(tr.rest, tr.marker_names) < 1.0  # the rest is lips-closed
    gap = inner_gap_mm(tr)
    assert np.all(gap[:5] <= 1.5)  # the ARCTIC recording starts with ~0.4 s of silence: lips closed
    assert gap.max() > 3.0  # and they open for the speech
    head_only = inner_gap_mm(estimate_track(x, sr, rest=False))
    assert head_only[:5].min() > 1.5  # the closure head alone leaves them apart here (more than the closed 1.5 mm)
    raw = estimate_track(x, sr, closure=False)
    assert raw.face_pcs.shape[1] == pca.components_.shape[0] and np.all(inner_gap_mm(raw) >= gap - 0.05)  # never opened
    # (by 0.05 mm at most: the closure mode also moves the points' depth a little, 0.28 mm per mm)


@shipped_inner
def test_measured_motion_projects_markers_and_inner_lips(grid_dir, tmp_path):
    """The farm's motion = "measured" track of a GRID recording: marker names of the shipped
    layout, the vertical inner gap as measured (so the lips meet where the talker's do), and an
    18-marker copy of the recording (inner lips dropped) still gives a track."""
    from types import SimpleNamespace

    from render.farm.plan import _measured_track

    src = sorted(grid_dir.glob("*.npz"))[0]  # any recording of the folder (the shared set changes)
    st = SimpleNamespace(track=src, id="a")
    tr = _measured_track(st, 25.0)
    z = np.load(src)
    ok = z["valid"]
    assert tr.marker_names[18:] == tuple(z["inner_lip_names"]) == INNER_LIP_NAMES
    rec = tr.markers()
    want = z["inner_lips"][:, 0, 1] - z["inner_lips"][:, 3, 1]
    assert np.allclose((rec[:, 18, 1] - rec[:, 21, 1])[ok], want[ok], atol=1e-4)
    measured, est = inner_gap_mm(z["inner_lips"][ok], INNER_LIP_NAMES), inner_gap_mm(tr)[ok]
    assert np.corrcoef(measured, est)[0, 1] > 0.98
    closed = measured <= 1.0
    assert closed.any() and np.mean(est[closed] <= 1.0) >= 0.9
    old = tmp_path / "old.npz"
    np.savez(old, **{k: z[k] for k in z.files if not k.startswith("inner_lip")})
    tr18 = _measured_track(SimpleNamespace(track=old, id="b"), 25.0)
    assert tr18.marker_names == tr.marker_names and np.all(np.isfinite(tr18.face_pcs))


def test_face_only_training_writes_a_consistent_set_with_a_closure_head(make_recording, arctic, tmp_path):
    """train_all on recordings with inner lips, face part only (as 'estimate train --only face'):
    PCA + face model + closure head, no head models; the set estimates tracks whose marker names
    carry the inner lips and whose basis has the closure mode; a set trained without inner lips
    has no closure head and still estimates 18-marker tracks."""
    from estimation.audio import load_audio
    from estimation.models import load_closure_model
    from estimation.pipeline import estimate_track
    from estimation.train import evaluate, train_all

    d = make_recording(n_utt=3, seconds=1.6)
    out = tmp_path / "models"
    paths = train_all(d, out, face_methods=("linear",), head_methods=(), progress=False)
    assert sorted(p.name for p in paths.values()) == ["face_closure.npz", "face_linear.npz", "face_pca.npz"]
    pca = load_pca(models_dir=out)
    closure = load_closure_model(models_dir=out, pca=pca)
    assert closure is not None and 0 <= closure.meta["closed_gap_mm"] <= 1.5
    assert np.asarray(closure.meta["direction"]).shape == (26, 3)
    import shutil

    for f in MODELS_DIR.glob("head_linear.npz"):  # the head model the pipeline needs, as shipped
        shutil.copy(f, out / f.name)
    if not (out / "head_linear.npz").is_file():
        pytest.skip("no shipped head model")
    x, sr = load_audio(arctic)
    tr = estimate_track(x[: int(1.0 * sr)], sr, face_method="linear", head_method="linear", models_dir=out)
    assert tr.marker_names[-8:] == INNER_LIP_NAMES and tr.face_pcs.shape[1] == pca.components_.shape[0] + 1
    assert "closure=closure-mlp" in tr.source
    res = evaluate(d, models_dir=out, face_methods=("linear",), head_methods=("linear",), progress=False,
                   test_split=0.34)
    assert res["n_utterances"] == 1 and "lips" in res["methods"]["linear"] and "models trained with" in res["split"]
    d18 = make_recording("rec18", n_utt=3, seconds=1.6, inner_lips=False)
    (out / "face_closure.npz").touch()  # a stale head from another layout is removed, not paired
    paths = train_all(d18, out, face_methods=("linear",), head_methods=(), progress=False)
    assert not (out / "face_closure.npz").exists() and "face_closure" not in paths
    tr18 = estimate_track(x[: int(1.0 * sr)], sr, face_method="linear", head_method="linear", models_dir=out)
    assert len(tr18.marker_names) == 18 and tr18.face_pcs.shape[1] == load_pca(models_dir=out).components_.shape[0]
