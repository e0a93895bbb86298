"""Bad input of issue 3, table-driven: each case is handled as stated or a clear error."""

import logging

import numpy as np
import pytest

from estimation.audio import clipped_fraction
from estimation.models import MODELS_DIR
from estimation.pipeline import estimate_track
from estimation.train import load_utterance

from render.errors import AvstimError

INNER_LIP_NAMES = ("ul_inner_mid", "ul_inner_left", "ul_inner_right", "ll_inner_mid", "ll_inner_left",
                   "ll_inner_right", "lc_inner_left", "lc_inner_right")  # as in ../shared/data/grid_s1

needs_models = pytest.mark.skipif(not (MODELS_DIR / "face_pca.npz").is_file(),
                                  reason="shipped models missing; run 'avstim estimate train'")


def _speech(arctic, seconds=1.2):
    import soundfile as sf

    x, sr = sf.read(arctic)
    return x[int(0.5 * sr): int((0.5 + seconds) * sr)], sr


def _resampled(x, sr):
    from scipy.signal import resample_poly

    return resample_poly(x, 441, 160), 44100


# (name, transform(speech, sr) -> (audio, sr), expected log text or None)
WARN_CASES = [
    ("other sample rate", _resampled, "resampling audio from 44100"),
    ("silent", lambda x, sr: (np.zeros_like(x), sr), "silent"),
    ("clipped", lambda x, sr: (np.clip(4 * x, -0.5, 0.5), sr), "clipped"),
    ("stereo", lambda x, sr: (np.column_stack([x, x]), sr), None),
]


@needs_models
@pytest.mark.parametrize("name,transform,expect", WARN_CASES, ids=[c[0] for c in WARN_CASES])
def test_audio_handled_with_warning(arctic, caplog, name, transform, expect):
    x, sr = _speech(arctic)
    audio, rate = transform(x, sr)
    with caplog.at_level(logging.WARNING):
        tr = estimate_track(audio, rate, fps=25)
    assert tr.n_frames == 30
    assert np.all(np.isfinite(tr.face_pcs)) and np.all(np.isfinite(tr.head_pose))
    if expect:
        assert expect in caplog.text
    else:  # the ARCTIC talker is not the training talker: the voice report's warning is the one allowed
        assert not [r for r in caplog.records if r.name != "estimation.voice"]
    if name == "silent":
        assert np.allclose(tr.face_pcs, tr.face_pcs[0])


ERROR_CASES = [
    ("shorter than one window", lambda x, sr: (x[:100], sr), "shorter than one 40 ms analysis window"),
    ("NaN samples", lambda x, sr: (np.where(np.arange(x.size) == 5, np.nan, x), sr), "NaN/inf"),
    ("3-D audio", lambda x, sr: (x[:, None, None], sr), "expected \\(N,\\) mono"),
    ("bad rate", lambda x, sr: (x, 0), "sample_rate"),
]


@needs_models
@pytest.mark.parametrize("name,transform,msg", ERROR_CASES, ids=[c[0] for c in ERROR_CASES])
def test_audio_errors(arctic, name, transform, msg):
    x, sr = _speech(arctic)
    audio, rate = transform(x, sr)
    with pytest.raises(AvstimError, match=msg):
        estimate_track(audio, rate)


def test_clipping_detector():
    t = np.arange(16000) / 16000
    s = 0.9 * np.sin(2 * np.pi * 200 * t)
    assert clipped_fraction(s) == 0.0
    assert clipped_fraction(np.clip(3 * s, -1, 1)) > 0.3
    assert clipped_fraction(np.zeros(10)) == 0.0


RECORDING_CASES = [
    ("motion/pose frame mismatch", dict(pose_frames=39),
     "field 'head_pose' has shape \\(39, 6\\); expected \\(40, 6\\)"),
    ("audio shorter than motion", dict(audio_cut=8000), "audio is 1.100 s but 'utt0.npz' has 40 frames"),
]


@pytest.mark.parametrize("name,kw,msg", RECORDING_CASES, ids=[c[0] for c in RECORDING_CASES])
def test_recording_errors(make_recording, name, kw, msg):
    d = make_recording(n_utt=1, **kw)
    with pytest.raises(AvstimError, match=msg):
        load_utterance(d, "utt0")


def test_recording_without_inner_lips_loads_its_markers(make_recording):
    d = make_recording(n_utt=1, inner_lips=False)
    u, names, _ = load_utterance(d, "utt0")
    assert len(names) == 18 and "ul_inner_mid" not in names and u.markers.shape[1] == 18 and u.word_times is None


def test_inner_lips_of_the_wrong_shape_are_refused(make_recording):
    d = make_recording(n_utt=1)
    z = dict(np.load(d / "utt0.npz"))
    z["inner_lips"] = z["inner_lips"][:, :5]
    np.savez(d / "utt0.npz", **z)
    with pytest.raises(AvstimError,
                       match=r"utt0.npz: field 'inner_lips' has shape \(40, 5, 3\); expected \(40, 8, 3\)"):
        load_utterance(d, "utt0")


def test_nan_marker_frames_are_masked(make_recording):
    d = make_recording(n_utt=1, nan_frames=(3, 4, 10))
    u, names, fps = load_utterance(d, "utt0")
    assert fps == 25.0 and len(names) == 26 and names[18:] == INNER_LIP_NAMES  # inner lips appended, by name
    assert u.markers.shape == (40, 26, 3) and len(u.word_labels) == u.word_times.shape[0] > 0
    assert not u.valid[[3, 4, 10]].any() and u.valid.sum() == 37
    cm = u.centred_markers
    assert np.all(np.isfinite(cm[u.valid]))  # the NaN frames did not leak into the utterance mean
    assert np.all(np.isfinite(u.features)) and np.all(np.isfinite(u.mel))
