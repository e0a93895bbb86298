import numpy as np
import pytest

from estimation.features import acoustic_features, lpc, lpc_to_lsp, neutral_lsp
from render.errors import AvstimError


def _ar_signal(rng, n=2000):
    # stable AR(4) filtered noise -> a realistic spectrum with two resonances
    from scipy.signal import lfilter
    poles = [0.95 * np.exp(1j * 0.5), 0.9 * np.exp(1j * 1.7)]
    a = np.real(np.poly(poles + [np.conj(p) for p in poles]))
    return lfilter([1.0], a, rng.standard_normal(n))


@pytest.mark.parametrize("seed", range(6))
def test_lsp_matches_pysptk(seed):
    pysptk = pytest.importorskip("pysptk")
    rng = np.random.default_rng(seed)
    x = _ar_signal(rng)[:640] * np.hanning(640)
    a = lpc(x, 10)
    ref = pysptk.lpc2lsp(np.r_[1.0, a[1:]], numsp=512, maxiter=20, eps=1e-12)[1:]  # [gain, a1..ap]
    ours = lpc_to_lsp(a)
    assert np.max(np.abs(ours - ref)) < 1e-6


def test_lpc_matches_pysptk_levinson():
    pysptk = pytest.importorskip("pysptk")
    rng = np.random.default_rng(1)
    x = _ar_signal(rng)[:640] * np.hanning(640)
    ref = pysptk.lpc(x, 10)
    assert np.allclose(lpc(x, 10)[1:], ref[1:], atol=1e-6)


@pytest.mark.parametrize("order", [8, 10, 11])
def test_lsp_strictly_increasing_in_open_interval(order):
    rng = np.random.default_rng(order)
    for _ in range(20):
        x = _ar_signal(rng, 700)[:512] * np.hanning(512)
        w = lpc_to_lsp(lpc(x, order))
        assert w.shape == (order,)
        assert np.all(w > 0) and np.all(w < np.pi)
        assert np.all(np.diff(w) > 0)


def test_flat_spectrum_gives_neutral_lsp():
    a = np.zeros(11)
    a[0] = 1.0
    assert np.allclose(lpc_to_lsp(a), neutral_lsp(10), atol=1e-9)


def test_features_shape_silence_and_energy():
    sr = 16000
    t = np.arange(sr) / sr
    x = np.zeros(2 * sr)
    x[sr:] = 0.5 * np.sin(2 * np.pi * 200 * t)
    times = np.arange(50) / 25
    F = acoustic_features(x, sr, times)
    assert F.shape == (50, 11) and np.all(np.isfinite(F))
    assert np.allclose(F[:20, :10], neutral_lsp(10))  # silent part
    assert np.all(F[:20, 10] == F[0, 10])  # floor
    assert np.all(F[30:, 10] > F[0, 10] + 5)
    # steady sine: log RMS close to log(0.5 / sqrt 2)
    assert abs(np.median(F[30:, 10]) - np.log(0.5 / np.sqrt(2))) < 0.05
    assert np.all(np.diff(F[:, :10], axis=1) > 0)


def test_features_bad_input():
    with pytest.raises(AvstimError, match="mono"):
        acoustic_features(np.zeros((100, 2)), 16000, np.arange(3) / 25)
