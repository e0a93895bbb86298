import json

import numpy as np
import pytest

from estimation.models import MODELS_DIR

MARKER_NAMES = ("chin_mid", "chin_left", "chin_right", "ul_mid", "ul_left", "ul_right", "ll_mid", "ll_left",
                "ll_right", "lc_left", "lc_right", "cheek_mid_left", "cheek_mid_right", "cheek_low_left",
                "cheek_low_right", "jaw_left", "jaw_right", "nose_tip")


def _write_recording(folder, arctic, *, n_utt=2, seconds=1.6, nan_frames=(), pose_frames=None,
                     audio_cut=0, markers_per_frame=None):
    """A recording folder in the grid_s1 layout made from real speech (CMU ARCTIC) and
    synthetic markers: the shipped PCA's mean with lower lip and chin lowered in
    proportion to the audio's log RMS (so a model that tracks the jaw scores r > 0) + noise."""
    import soundfile as sf

    from estimation.features import acoustic_features
    from estimation.models import load_pca

    x, sr = sf.read(arctic)
    assert sr == 16000
    pca = load_pca() if (MODELS_DIR / "face_pca.npz").is_file() else None
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    ids = []
    n = int(seconds * sr)
    fps = 25.0
    T = int(round(seconds * fps))
    for u in range(n_utt):
        uid = f"utt{u}"
        seg = x[u * n // 2: u * n // 2 + n]
        sf.write(folder / f"{uid}.flac", seg[: len(seg) - audio_cut], sr, subtype="PCM_16")
        rms = acoustic_features(seg, sr, np.arange(T) / fps)[:, -1]
        markers = np.repeat((pca.mean_ if pca is not None else np.zeros((len(MARKER_NAMES), 3)))[None], T, 0)
        z = (rms - rms.mean()) / (rms.std() + 1e-9)
        jaw = [i for i, nm in enumerate(MARKER_NAMES) if nm.startswith(("ll_", "chin_"))]
        markers[:, jaw, 1] -= 3.0 * z[:, None]  # loud speech: the jaw opens (lower lip and chin drop)
        markers = markers + 0.2 * rng.normal(size=markers.shape)
        if markers_per_frame is not None:
            markers = markers[:markers_per_frame]
        valid = np.ones(markers.shape[0], bool)
        for f in nan_frames:
            markers[f] = np.nan
        pose = np.cumsum(0.1 * rng.normal(size=(pose_frames or markers.shape[0], 6)), axis=0)
        np.savez(folder / f"{uid}.npz", id=uid, fps=fps, sample_rate=sr, markers=markers.astype(np.float32),
                 marker_names=np.array(MARKER_NAMES), head_pose=pose.astype(np.float32), valid=valid)
        ids.append(uid)
    (folder / "manifest.json").write_text(json.dumps({"utterances": [{"id": i} for i in ids]}))
    return folder


@pytest.fixture
def make_recording(tmp_path, arctic):
    def make(name="rec", **kw):
        return _write_recording(tmp_path / name, arctic, **kw)
    return make
