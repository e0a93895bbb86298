"""Measured markers -> track (issue 19, item 6): 'avstim estimate run --markers REC.npz', and
'avstim render --track' reading what the farm's motion = "measured" reads (a GRID motion .npz).

Before: 'estimate run' had no --markers (argparse refused it), and 'render --track rec.npz'
refused a GRID recording ("track is missing field 'pca_basis'") that the farm renders, and any
track at another rate than --fps.
"""

import json
from fractions import Fraction
from types import SimpleNamespace

import numpy as np
import pytest

from estimation.models import MODELS_DIR
from render.cli import main
from render.errors import AvstimError

shipped = pytest.mark.skipif(not (MODELS_DIR / "face_closure.npz").is_file(), reason="shipped models absent")


def _expected(rec):
    """The projection of ``rec`` done by hand: NaN frames interpolated, markers + inner lips on the
    shipped PCA and closure mode."""
    from estimation.closure import project_markers
    from estimation.models import load_closure_model, load_pca

    with np.load(rec) as z:
        m = np.concatenate([z["markers"], z["inner_lips"]], axis=1).astype(np.float64)
        names = tuple(z["marker_names"]) + tuple(z["inner_lip_names"])
        pose = z["head_pose"].astype(np.float64)
    t = np.arange(len(m))
    flat = m.reshape(len(m), -1)
    for j in range(flat.shape[1]):
        ok = np.isfinite(flat[:, j])
        flat[:, j] = np.interp(t, t[ok], flat[ok, j])
    pca = load_pca()
    return project_markers(pca, flat.reshape(m.shape), names, load_closure_model(pca=pca)), pose


@shipped
def test_estimate_run_markers_writes_the_projected_track(make_recording, tmp_path, capsys):
    from estimation.track import FaceTrack

    rec = make_recording(n_utt=1, seconds=1.2, nan_frames=(0, 1, 7)) / "utt0.npz"
    out = tmp_path / "t.npz"
    assert main(["estimate", "run", "--markers", str(rec), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    tr = FaceTrack.load(out)
    pcs, pose = _expected(rec)
    assert tr.fps == 25.0 and tr.n_frames == 30 and np.all(np.isfinite(tr.face_pcs))
    assert np.allclose(tr.face_pcs, pcs, atol=1e-9) and np.allclose(tr.head_pose, pose, atol=1e-6)
    assert tr.marker_names[-8:][0] == "ul_inner_mid" and tr.source == f"measured: {rec}"
    # at 50 fps: the same motion at the shared instants
    out50 = tmp_path / "t50.npz"
    assert main(["estimate", "run", "--markers", str(rec), "--fps", "50", "--out", str(out50)]) == 0
    t50 = FaceTrack.load(out50)
    assert t50.n_frames == 60 and np.array_equal(t50.face_pcs[::2], tr.face_pcs)
    assert "resampled from 25 to 50 fps" in t50.source


@shipped
def test_render_and_farm_read_a_recording_the_same_way(make_recording):
    """One reader (estimation.markers.load_motion) for 'render --track', the farm's measured motion
    and 'estimate run --markers'."""
    from estimation.markers import load_motion
    from render.farm.plan import _measured_track

    rec = make_recording(n_utt=1, seconds=0.8) / "utt0.npz"
    a = load_motion(rec)
    b = _measured_track(SimpleNamespace(track=rec, id="a"), 25.0)
    assert np.array_equal(a.face_pcs, b.face_pcs) and np.array_equal(a.head_pose, b.head_pose)
    c = _measured_track(SimpleNamespace(track=rec, id="a"), 50.0)  # the farm used to refuse another rate
    assert c.fps == 50.0 and np.array_equal(c.face_pcs[::2], a.face_pcs)


@shipped
def test_render_track_accepts_a_grid_recording_at_an_ntsc_rate(make_recording, tmp_path, face):
    """'render --track REC.npz --fps 30000/1001': the GRID recording (25 fps) is read as the farm
    reads it and resampled; the video's rate, the EXR header and the sidecar hold 30000/1001 exactly."""
    import av

    from render.exr import read_exr

    d = make_recording(n_utt=1, seconds=0.4)
    out = tmp_path / "o"
    assert main(["render", "--audio", str(d / "utt0.flac"), "--track", str(d / "utt0.npz"), "--fps", "30000/1001",
                 "--size", "32x24", "--spp", "1", "--out", str(out), "--quiet"]) == 0
    side = json.loads((out / "utt0.json").read_text())
    fps = Fraction(30000, 1001)
    assert side["fps_rational"] == "30000/1001" and side["fps"] == float(fps)
    assert side["frame_count"] == round(float(fps) * 0.4) == 12
    assert side["inputs"]["track"] == f"{d / 'utt0.npz'} (resampled from 25 to 30000/1001 fps, pchip)"
    with av.open(str(out / "utt0.mp4")) as c:
        vs = c.streams.video[0]
        assert vs.average_rate == fps and vs.frames in (0, 12)
    hdr = read_exr(out / "utt0_exr" / "000011.exr")[1]
    assert hdr["framesPerSecond"] == fps  # was 2997/100 for --fps 29.97


@pytest.mark.parametrize("make, extra, match", [
    ("track", [], r"--markers .*already a face track \(it has pca_basis\)"),
    ("text", [], r"--markers .*not a marker recording \(not a NumPy .npz archive"),
    ("other", [], r"--markers .*not a marker recording \(it holds a, b\)"),
    ("rec", ["--face-method", "linear"], r"--face-method do\(es\) not apply to a track from measured markers"),
    ("rec", ["--eyes", "open"], r"--eyes do\(es\) not apply to a track from measured markers"),
    ("rec", ["--fps", "fast"], r"--fps fast: the frame rate must be"),
    ("nan", [], r"field 'markers' has no valid frame; pick another utterance"),
])
def test_estimate_run_markers_refuses_bad_input(make_recording, tmp_path, make, extra, match):
    d = make_recording(n_utt=1, seconds=0.4)
    src = {"rec": d / "utt0.npz", "text": tmp_path / "x.npz", "other": tmp_path / "o.npz",
           "track": tmp_path / "tr.npz", "nan": tmp_path / "nan.npz"}[make]
    if make == "text":
        src.write_text("not numpy")
    elif make == "other":
        np.savez(src, a=1, b=2)
    elif make == "track":
        from estimation.markers import load_motion

        load_motion(d / "utt0.npz").save(src)
    elif make == "nan":
        with np.load(d / "utt0.npz") as z:
            arrays = {k: z[k] for k in z.files}
        arrays["markers"] = np.full_like(arrays["markers"], np.nan)
        np.savez(src, **arrays)
    from render.cli import build_parser

    out = tmp_path / "t.npz"
    a = build_parser().parse_args(["estimate", "run", "--markers", str(src), "--out", str(out), *extra])
    with pytest.raises(AvstimError, match=match):
        a.func(a)
    assert not out.exists()


def test_render_track_refuses_a_file_that_is_no_motion(tmp_path, speech_wav, capsys):
    bad = tmp_path / "x.npz"
    np.savez(bad, a=1)
    assert main(["render", "--audio", str(speech_wav), "--track", str(bad), "--size", "32x24", "--spp", "1",
                 "--out", str(tmp_path / "o"), "--quiet", "--no-exr"]) == 2
    err = capsys.readouterr().err
    assert "--track is not a track file (it holds a)" in err and "GRID motion .npz" in err
    assert not (tmp_path / "o").exists()


@pytest.fixture
def grid_rec(grid_dir):
    return sorted(grid_dir.glob("*.npz"))[0]


@shipped
def test_markers_of_a_real_grid_recording(grid_rec, tmp_path):
    """A GRID recording of the shared set (invalid frames among them where the file has some):
    finite track, the measured inner gap reproduced on the valid frames."""
    from estimation.markers import load_motion

    tr = load_motion(grid_rec)
    with np.load(grid_rec) as z:
        ok, il = z["valid"], z["inner_lips"]
        assert tr.n_frames == len(ok) and np.allclose(tr.head_pose[ok], z["head_pose"][ok], atol=1e-5)
    m = tr.markers()
    assert np.all(np.isfinite(m))
    assert np.allclose((m[:, 18, 1] - m[:, 21, 1])[ok], (il[:, 0, 1] - il[:, 3, 1])[ok], atol=1e-4)
