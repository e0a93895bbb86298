import json

import numpy as np
import pytest

from estimation.f0 import extract_f0


@pytest.mark.parametrize("f0_true", [90.0, 130.0, 220.0, 330.0])
def test_harmonic_signal(f0_true):
    sr = 16000
    t = np.arange(int(1.2 * sr)) / sr
    x = sum((0.6 / k) * np.sin(2 * np.pi * k * f0_true * t + k) for k in range(1, 8))
    x[: sr // 5] = 0.0  # leading silence
    times = np.arange(30) / 25
    f0 = extract_f0(x, sr, times)
    voiced = f0 > 0
    assert not voiced[:4].any()  # silence unvoiced
    inner = voiced[8:28]
    assert inner.all()
    assert np.max(np.abs(f0[8:28] - f0_true) / f0_true) < 0.01


def test_noise_is_mostly_unvoiced():
    rng = np.random.default_rng(0)
    f0 = extract_f0(rng.standard_normal(16000) * 0.1, 16000, np.arange(25) / 25)
    assert np.mean(f0 > 0) < 0.2


def test_silence_all_zero():
    f0 = extract_f0(np.zeros(8000), 16000, np.arange(12) / 25)
    assert np.all(f0 == 0)


def _praat_at(x, sr, times):
    parselmouth = pytest.importorskip("parselmouth")
    p = parselmouth.Sound(x, sampling_frequency=sr).to_pitch_ac(time_step=0.01, pitch_floor=60, pitch_ceiling=400)
    f, xs = p.selected_array["frequency"], p.xs()
    idx = np.clip(np.round((times - xs[0]) / (xs[1] - xs[0])).astype(int), 0, len(f) - 1)
    return np.where(np.abs(xs[idx] - times) < 0.006, f[idx], 0.0)


def test_against_praat(grid_dir):
    """Gross pitch error (> 20 % off, frames voiced in both) <= 2 %, voicing error <= 10 %."""
    import soundfile as sf

    ids = [u["id"] for u in json.loads((grid_dir / "manifest.json").read_text())["utterances"]]
    ids = ids[::40]  # 20 utterances spread over the folder
    gross = both_n = verr = n = 0
    for uid in ids:
        x, sr = sf.read(grid_dir / f"{uid}.flac")
        times = np.arange(len(x) // 640) / 25
        ours = extract_f0(x, sr, times)
        ref = _praat_at(x, sr, times)
        both = (ours > 0) & (ref > 0)
        gross += np.sum(np.abs(ours[both] - ref[both]) > 0.2 * ref[both])
        both_n += both.sum()
        verr += np.sum((ours > 0) != (ref > 0))
        n += len(ours)
    assert both_n > 0.1 * n  # sanity: the sample holds voiced speech
    assert gross / both_n <= 0.02, f"gross pitch error {gross / both_n:.3f}"
    assert verr / n <= 0.10, f"voicing error {verr / n:.3f}"
