import numpy as np
import pytest
from scipy import signal

from estimation.emg.preprocess import check_emg, emg_features, feature_names, mains_frequencies
from render.errors import AvstimError

RATE = 1000.0


def _carrier(rng, n):
    """Unit-SD Gaussian noise band-limited to 60-300 Hz (muscle-like)."""
    sos = signal.butter(4, (60, 300), btype="bandpass", fs=RATE, output="sos")
    x = signal.sosfilt(sos, rng.normal(size=n))
    return x / x.std()


def test_known_envelope_recovered_and_hum_drift_removed():
    rng = np.random.default_rng(0)
    n = 6000
    t = np.arange(n) / RATE
    env = 1.0 + 0.8 * np.sin(2 * np.pi * 1.3 * t) * np.sin(2 * np.pi * 0.37 * t + 0.5)
    hum = 3.0 * np.sin(2 * np.pi * 50 * t) + 1.0 * np.sin(2 * np.pi * 150 * t + 1.0)
    drift = 5.0 * np.sin(2 * np.pi * 0.2 * t) + 2.0 * t
    emg = np.stack([env * _carrier(rng, n) + hum + drift, hum + drift], axis=1)
    frames = np.arange(0, 5.9, 0.04)
    F = emg_features(emg, RATE, frames, channels=["A", "HUM"], compress="none", envelope_hz=4.0)
    assert F.shape == (frames.size, 4)
    truth = np.interp(frames, t, env)
    est = F[:, 0:2].mean(axis=1)
    inner = slice(5, -5)  # filter edge effects
    assert np.corrcoef(truth[inner], est[inner])[0, 1] > 0.96
    # scale: E|x| of the (in-band part of the) unit carrier is ~ sqrt(2/pi) ~ 0.8
    ratio = est[inner] / truth[inner]
    assert 0.55 < np.median(ratio) < 0.85 and ratio.std() < 0.1
    # hum (3 V at 50 Hz, 1 V at 150 Hz) and drift are removed: envelope < 1 % of the hum amplitude
    assert np.abs(F[inner, 2:]).max() < 0.03


def test_sqrt_compression_and_names():
    rng = np.random.default_rng(1)
    emg = rng.normal(size=(2000, 3))
    frames = np.arange(0, 1.9, 0.04)
    lin = emg_features(emg, RATE, frames, compress="none")
    sq = emg_features(emg, RATE, frames, compress="sqrt")
    assert np.allclose(sq, np.sqrt(np.maximum(lin, 0)))
    names = feature_names(["A", "B", "C"], 25.0, 2)
    assert names == ["A@-10ms", "A@+10ms", "B@-10ms", "B@+10ms", "C@-10ms", "C@+10ms"]


def test_mains_harmonics_below_band_edge():
    assert mains_frequencies((50,), 450) == [50, 100, 150, 200, 250, 300, 350, 400]
    assert mains_frequencies((50, 60), 130) == [50, 60, 100, 120]


def test_short_nan_runs_are_interpolated():
    rng = np.random.default_rng(2)
    emg = rng.normal(size=(3000, 2))
    bad = emg.copy()
    bad[1000:1020, 0] = np.nan  # 20 ms
    bad[2000, 1] = np.nan
    fixed = check_emg(bad, RATE, ["a", "b"])
    assert np.all(np.isfinite(fixed))
    assert np.allclose(fixed[1010, 0], np.interp(1010, [999, 1020], emg[[999, 1020], 0]))
    frames = np.arange(75) * 0.04
    a = emg_features(emg, RATE, frames)
    b = emg_features(bad, RATE, frames)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.99


def _base():
    return np.random.default_rng(3).normal(size=(3000, 3))


def _flat(x):
    x = x.copy()
    x[:, 1] = 0.25
    return x


def _nanrun(x):
    x = x.copy()
    x[500:700, 2] = np.nan  # 200 ms
    return x


@pytest.mark.parametrize("emg, rate, frames, match", [
    (_base(), 800.0, np.arange(75) * 0.04, r"'emg_rate' is 800 Hz, not above 2 x the band-pass edge 450"),
    (_flat(_base()), RATE, np.arange(75) * 0.04, r"channel\(s\) B .* are flat"),
    (_nanrun(_base()), RATE, np.arange(75) * 0.04, r"channel 'C' .* NaN/inf run of 200 samples"),
    (_base()[:2000], RATE, np.arange(75) * 0.04, r"EMG is shorter than the motion"),
    (_base()[:, 0], RATE, np.arange(75) * 0.04, r"field 'emg' has shape \(3000,\)"),
    (_base(), float("nan"), np.arange(75) * 0.04, r"field 'emg_rate' is nan"),
])
def test_bad_input(emg, rate, frames, match):
    with pytest.raises(AvstimError, match=match):
        emg_features(emg, rate, frames, channels=["A", "B", "C"], where="take.npz")


def test_multiscale_log_take_level_features():
    """Several cut-offs x offsets, channel-major; log + take-level normalisation removes each
    channel's gain (a channel recorded 3x louder gives the same features)."""
    from estimation.emg.ctxmlp import WINDOW_PREPROCESS as W

    rng = np.random.default_rng(4)
    n = 3000
    t = np.arange(n) / RATE
    env = 1.0 + 0.9 * np.sin(2 * np.pi * 2.0 * t)
    emg = np.stack([env * _carrier(rng, n), _carrier(rng, n)], axis=1)
    frames = np.arange(75) * 0.04
    F = emg_features(emg, RATE, frames, channels=["A", "B"], **W)
    n_cut, S = len(W["envelope_hz"]), len(W["offsets_ms"])
    assert F.shape == (75, 2 * n_cut * S) and np.allclose(F.mean(axis=0), 0, atol=1e-9)
    names = feature_names(["A", "B"], 25.0, envelope_hz=W["envelope_hz"], offsets_ms=W["offsets_ms"])
    assert len(names) == F.shape[1] and names[0] == "A@4Hz-15ms" and names[n_cut * S] == "B@4Hz-15ms"
    loud = emg * np.array([3.0, 1.0])
    assert np.allclose(emg_features(loud, RATE, frames, **W), F, atol=1e-6)
    # the 4 Hz log envelope of channel A follows the true (log) envelope
    inner = slice(5, -5)
    assert np.corrcoef(F[inner, 0], np.log(np.interp(frames - 0.015, t, env))[inner])[0, 1] > 0.9
    # channel B (constant envelope) varies far less than A
    assert F[:, n_cut * S].std() < 0.5 * F[:, 0].std()
    with pytest.raises(AvstimError, match="level='gain' is unknown"):
        emg_features(emg, RATE, frames, level="gain")
