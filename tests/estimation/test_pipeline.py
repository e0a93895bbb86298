import json

import numpy as np
import pytest

from estimation.audio import load_audio
from estimation.models import MODELS_DIR
from estimation.pipeline import estimate_track
from estimation.track import FaceTrack
from render.errors import AvstimError

needs_models = pytest.mark.skipif(not (MODELS_DIR / "face_pca.npz").is_file(),
                                  reason="shipped models missing; run 'avstim estimate train'")


@needs_models
def test_silent_audio_gives_finite_neutral_track():
    tr = estimate_track(np.zeros(16000), 16000)
    assert tr.n_frames == 25 and tr.face_pcs.shape[0] == 25
    assert np.all(np.isfinite(tr.face_pcs)) and np.all(np.isfinite(tr.head_pose))
    assert np.allclose(tr.face_pcs, tr.face_pcs[0])  # constant rest face
    assert np.all(np.isfinite(tr.markers()))


@needs_models
def test_too_short_audio_raises():
    with pytest.raises(AvstimError, match="shorter than one .* analysis window"):
        estimate_track(np.zeros(100), 16000)


@needs_models
@pytest.mark.parametrize("face", ["linear", "context-ridge", "context-ridge-quad", "paper-nn", "context-mlp"])
def test_methods_and_resampling(face, caplog):
    sr = 22050
    t = np.arange(int(0.8 * sr)) / sr
    x = 0.3 * np.sin(2 * np.pi * 150 * t) * (t > 0.3)
    with caplog.at_level("WARNING"):
        tr = estimate_track(x, sr, fps=30, face_method=face, head_method="linear")
    assert "resampl" in caplog.text
    assert tr.n_frames == 24 and tr.fps == 30
    assert np.all(np.isfinite(tr.face_pcs))
    assert face in tr.source


@needs_models
def test_bad_method():
    with pytest.raises(AvstimError, match="choose one of"):
        estimate_track(np.zeros(16000), 16000, face_method="nope")


def test_track_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    tr = FaceTrack(fps=25.0, face_pcs=rng.normal(size=(10, 3)), head_pose=rng.normal(size=(10, 6)),
                   pca_mean=rng.normal(size=(4, 3)), pca_basis=rng.normal(size=(3, 4, 3)),
                   marker_names=("a", "b", "c", "d"), source="test")
    back = FaceTrack.load(tr.save(tmp_path / "t.npz"))
    for k in ("face_pcs", "head_pose", "pca_mean", "pca_basis"):
        assert np.array_equal(getattr(back, k), getattr(tr, k))
    assert back.marker_names == tr.marker_names and back.fps == tr.fps and back.source == "test"


def test_load_audio(tmp_path):
    import soundfile as sf

    x = np.stack([np.linspace(-0.5, 0.5, 800), np.linspace(0.5, -0.5, 800)], axis=1)
    sf.write(tmp_path / "s.wav", x, 8000)
    a, sr = load_audio(tmp_path / "s.wav")
    assert sr == 8000 and a.shape == (800,) and np.allclose(a, 0, atol=1e-4)
    b, sr2 = load_audio(tmp_path / "s.wav", target_rate=16000)
    assert sr2 == 16000 and b.shape == (1600,)
    with pytest.raises(AvstimError, match="not found"):
        load_audio(tmp_path / "missing.wav")
    (tmp_path / "t.wav").write_text("not audio")
    with pytest.raises(AvstimError, match="t.wav: not a readable audio file"):
        load_audio(tmp_path / "t.wav")
    sf.write(tmp_path / "e.wav", np.zeros((0, 1)), 8000)
    with pytest.raises(AvstimError, match="no samples"):
        load_audio(tmp_path / "e.wav")


@needs_models
def test_real_utterance_correlates(grid_dir):
    """A data utterance: the predicted lower lip follows the measured one (r > 0.5)."""
    uid = json.loads((grid_dir / "manifest.json").read_text())["utterances"][0]["id"]
    audio, sr = load_audio(grid_dir / f"{uid}.flac")
    with np.load(grid_dir / f"{uid}.npz") as z:
        markers, valid, names = z["markers"], z["valid"], list(z["marker_names"])
    tr = estimate_track(audio, sr, n_frames=markers.shape[0])
    i = names.index("ll_mid")
    pred, meas = tr.markers()[valid, i, 1], markers[valid, i, 1]
    assert np.corrcoef(pred, meas)[0, 1] > 0.5


@pytest.mark.parametrize("fmt, match", [
    ("avstim-track/2", r"'avstim-track/2'; this avstim reads 'avstim-track/1' — .*upgrade avstim or remake"),
    ("avstim-face/1", r"'avstim-face/1'; .*not an avstim face track"),
    ("", r"''; .*not an avstim face track"),
    (None, None),  # files without the field (older ones) read as avstim-track/1
])
def test_track_file_format_is_checked(tmp_path, fmt, match):
    rng = np.random.default_rng(1)
    tr = FaceTrack(fps=25.0, face_pcs=rng.normal(size=(5, 2)), head_pose=np.zeros((5, 6)),
                   pca_mean=rng.normal(size=(3, 3)), pca_basis=rng.normal(size=(2, 3, 3)), marker_names=("a", "b", "c"))
    path = tr.save(tmp_path / "t.npz")
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    assert str(d.pop("format")) == "avstim-track/1"
    if fmt is not None:
        d["format"] = np.array(fmt)
    np.savez(path, **d)
    if match is None:
        assert np.array_equal(FaceTrack.load(path).face_pcs, tr.face_pcs)
    else:
        with pytest.raises(AvstimError, match=r"t\.npz: field 'format' is " + match):
            FaceTrack.load(path)
