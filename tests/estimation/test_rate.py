"""Motion at any frame rate (issue 19, item 4) and exact rational frame rates (item 7's 30000/1001).

The models run at their training rate (25 fps) and the track is resampled to the output rate
(estimation.track.resample_frames, PCHIP), so a 50 or 100 fps track shows the 25 fps motion at the
instants both have.  Before, the estimators' context was counted in output frames: at 50 fps the
lip gap differed from the 25 fps one by up to 4.4 mm and the head pitch by 2.2 deg on a GRID
sentence (bbaf3s), 1.3 mm RMS.
"""

from fractions import Fraction

import numpy as np
import pytest

from estimation.cliargs import fps_text, parse_fps
from estimation.closure import INNER_GAP_MARKERS
from estimation.track import FaceTrack, resample_frames
from render.errors import AvstimError

GAP_TOL_MM = 0.2  # the bound on the lip gap at shared instants
# head angles at shared instants: measured 0.0 deg difference (bit-identical) on bbaf3s and the
# ARCTIC excerpt at 50 and 100 fps; 0.01 deg leaves room for a BLAS that sums in another order
HEAD_TOL_DEG = 0.01


def _gap(track) -> np.ndarray:
    m, n = track.markers(), list(track.marker_names)
    return m[:, n.index(INNER_GAP_MARKERS[0]), 1] - m[:, n.index(INNER_GAP_MARKERS[1]), 1]


@pytest.fixture(scope="module")
def speech(arctic):
    """2 s of real speech (CMU ARCTIC, 16 kHz) and its 25 fps track."""
    import soundfile as sf

    from estimation.pipeline import estimate_track

    x, sr = sf.read(arctic)
    x = x[int(0.3 * sr): int(2.3 * sr)]
    return x, sr, estimate_track(x, sr, fps=25.0)


@pytest.mark.parametrize("fps", [50.0, 100.0, 75.0])
def test_motion_agrees_with_25_fps_at_shared_instants(speech, fps):
    from estimation.pipeline import estimate_track

    x, sr, t25 = speech
    tr = estimate_track(x, sr, fps=fps)
    k = int(fps // 25)
    assert tr.n_frames == round(fps * len(x) / sr) and tr.fps == fps
    n = min(t25.n_frames, len(range(0, tr.n_frames, k)))
    gap_err = np.abs(_gap(tr)[::k][:n] - _gap(t25)[:n])
    head_err = np.abs(tr.head_pose[::k][:n, :3] - t25.head_pose[:n, :3])
    assert gap_err.max() <= GAP_TOL_MM, f"lip gap differs by {gap_err.max():.2f} mm at shared instants"
    assert head_err.max() <= HEAD_TOL_DEG, f"head angles differ by {head_err.max():.3f} deg at shared instants"
    assert np.ptp(_gap(t25)) > 2.0  # the speech moves the lips: the agreement is not that of a still face
    assert "resampled to" in tr.source and "resampled" not in t25.source


def test_in_between_frames_follow_the_25_fps_motion(speech):
    """A 50 fps frame between two 25 fps frames lies near them (PCHIP does not overshoot a
    component), and frames between two closed 25 fps frames stay closed."""
    from estimation.models import load_closure_model, load_pca
    from estimation.pipeline import estimate_track

    x, sr, t25 = speech
    g25, g50 = _gap(t25), _gap(estimate_track(x, sr, fps=50.0))
    mid = g50[1:2 * (len(g25) - 1):2]
    lo, hi = np.minimum(g25[:-1], g25[1:]), np.maximum(g25[:-1], g25[1:])
    assert np.all(mid >= lo - 0.5) and np.all(mid <= hi + 0.5)
    closed_gap = float(load_closure_model(pca=load_pca()).meta["closed_gap_mm"])
    both = (g25[:-1] <= closed_gap + 1e-6) & (g25[1:] <= closed_gap + 1e-6)
    assert both.any() and np.all(mid[both] <= closed_gap + 0.05)


def test_ntsc_track_is_the_25_fps_motion_resampled(speech, tmp_path):
    """At 30000/1001 fps (no instant but 0 shared with 25 fps in 2 s) the track is the 25 fps
    track's PCHIP at its instants, stored with its exact rate."""
    from estimation.pipeline import estimate_track

    x, sr, t25 = speech
    fps = float(Fraction(30000, 1001))
    tr = estimate_track(x, sr, fps=fps, eyes=None)
    assert tr.n_frames == round(fps * len(x) / sr)
    want = resample_frames(t25.head_pose, 25.0, fps, tr.n_frames)
    assert np.allclose(tr.head_pose, want, atol=1e-9)
    assert np.allclose(tr.face_pcs[:, :-1], resample_frames(t25.face_pcs[:, :-1], 25.0, fps, tr.n_frames), atol=1e-9)
    path = tr.save(tmp_path / "t.npz")
    with np.load(path) as z:
        assert str(z["fps_rational"]) == "30000/1001" and float(z["fps"]) == fps
    assert FaceTrack.load(path).fps == fps


def test_blinks_keep_their_timing_at_any_rate(speech):
    """The eye model runs at the output rate on the resampled head: the blink events (seconds,
    from the audio) are the same, and the lids at shared instants agree."""
    from estimation.pipeline import estimate_track

    x, sr, t25 = speech
    t50 = estimate_track(x, sr, fps=50.0)
    ev25, ev50 = t25.meta["eyes"]["blink_events"], t50.meta["eyes"]["blink_events"]
    assert ev25 == ev50
    assert np.abs(t50.eye_state[::2][:t25.n_frames, :2] - t25.eye_state[:, :2]).max() <= 0.03


def test_resample_frames_is_exact_where_rates_meet_and_does_not_overshoot():
    a = np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0], [0.3, 0.5], [0.3, 0.5]])
    out = resample_frames(a, 25.0, 100.0, 20)
    assert np.array_equal(out[:17:4], a)  # every 4th frame is an input frame, bit for bit
    assert np.all(out[:5] == a[0])  # a run of equal rows stays equal (lips held closed stay closed)
    assert out.min() >= 0.0 and out.max() <= 1.0  # values in [0, 1] stay in it
    assert np.all(out[16:] == a[-1])  # past the last input frame: held
    assert np.array_equal(resample_frames(a, 25.0, 25.0, 5), a)
    ntsc = resample_frames(a, 30000 / 1001, 60000 / 1001, 9)
    assert np.array_equal(ntsc[::2], a)  # exact rates: 30000/1001 -> 60000/1001 meets at every other frame


@pytest.mark.parametrize("rows, n, match", [
    (np.zeros((0, 2)), 3, r"rows have shape \(0, 2\)"),
    (np.zeros(4), 3, r"rows have shape \(4,\)"),
    (np.zeros((4, 2)), 0, r"n_out=0"),
])
def test_resample_frames_refuses_bad_input(rows, n, match):
    with pytest.raises(AvstimError, match=match):
        resample_frames(rows, 25.0, 50.0, n)


@pytest.mark.parametrize("value, want", [
    (25, Fraction(25)), ("50", Fraction(50)), ("30000/1001", Fraction(30000, 1001)),
    ("2997/100", Fraction(2997, 100)), (29.97, Fraction(30000, 1001)), ("23.976", Fraction(24000, 1001)),
    (59.94, Fraction(60000, 1001)), (12.5, Fraction(25, 2)), (float(Fraction(30000, 1001)), Fraction(30000, 1001)),
])
def test_frame_rates_are_exact_fractions(value, want):
    assert parse_fps(value) == want
    assert fps_text(float(want)) == (str(want.numerator) if want.denominator == 1 else
                                     f"{want.numerator}/{want.denominator}")


def test_29_97_is_the_ntsc_rate_with_a_warning(caplog):
    """29.97 is snapped to 30000/1001 (what video tools mean by it), not stored as 2997/100; the
    fraction 2997/100 stays exact for whoever wants exactly 29.97 fps."""
    with caplog.at_level("WARNING"):
        r = parse_fps("29.97")
    assert r == Fraction(30000, 1001) and r != Fraction(2997, 100)
    assert "29.97 taken as 30000/1001" in caplog.text and "2997/100" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert parse_fps("2997/100") == Fraction(2997, 100) and parse_fps(float(r)) == r
    assert caplog.text == ""


@pytest.mark.parametrize("value", ["0", "-25", "nan", "inf", "x", "1/0", "30000/", "/1001", "", True, None, [25]])
def test_bad_frame_rates_are_refused(value):
    with pytest.raises(AvstimError, match=r"--fps .*positive, finite number of Hz or a fraction"):
        parse_fps(value)


def test_estimate_run_writes_an_exact_ntsc_track(tmp_path, arctic):
    """'estimate run --fps 30000/1001' (argparse used to refuse the fraction) stores the rate exactly."""
    import soundfile as sf

    from render.cli import main

    x, sr = sf.read(arctic)
    sf.write(tmp_path / "a.wav", x[: int(1.0 * sr)], sr)
    for fps, text in (("30000/1001", "30000/1001"), ("29.97", "30000/1001"), ("2997/100", "2997/100")):
        out = tmp_path / f"t{text.replace('/', '_')}.npz"
        assert main(["estimate", "run", "--audio", str(tmp_path / "a.wav"), "--fps", fps, "--out", str(out)]) == 0
        with np.load(out) as z:
            assert str(z["fps_rational"]) == text and float(z["fps"]) == float(Fraction(text))
            assert z["face_pcs"].shape[0] == round(float(Fraction(text)) * 1.0)


JOB = """\
[job]
out = "out"
fps = FPS
width = 32
height = 24
spp = 1

[[stimulus]]
id = "a"
audio = "speech.wav"
"""


@pytest.mark.parametrize("fps, want", [('"30000/1001"', Fraction(30000, 1001)), ("29.97", Fraction(30000, 1001)),
                                       ('"2997/100"', Fraction(2997, 100)), ("25", Fraction(25))])
def test_farm_job_fps_takes_fractions(tmp_path, speech_wav, fps, want):
    """[job] fps = "30000/1001" (a string: TOML has no fractions) or 29.97 is the NTSC rate."""
    from estimation.cliargs import fps_fraction
    from render.farm.spec import load_job

    (tmp_path / "speech.wav").write_bytes(speech_wav.read_bytes())
    (tmp_path / "job.toml").write_text(JOB.replace("FPS", fps))
    job = load_job(tmp_path / "job.toml")
    assert type(job.fps) is float and fps_fraction(job.fps) == want and job.fps == float(want)


@pytest.mark.parametrize("fps", ['"fast"', "0", "true", '"1/0"'])
def test_farm_job_refuses_bad_fps(tmp_path, speech_wav, fps):
    from render.farm.spec import load_job

    (tmp_path / "speech.wav").write_bytes(speech_wav.read_bytes())
    (tmp_path / "job.toml").write_text(JOB.replace("FPS", fps))
    with pytest.raises(AvstimError, match=r"\[job\] fps: .*a positive number or a fraction string"):
        load_job(tmp_path / "job.toml")
