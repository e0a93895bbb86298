"""Log mel filterbank energies per video frame (input of the ``context-mlp`` face model).

Beyond the paper's 10 LSPs: the short-time power spectrum on a mel-spaced triangular
filterbank (Davis & Mermelstein 1980, "Comparison of parametric representations for
monosyllabic word recognition", IEEE TASSP 28(4)), the standard front end of speech
recognisers.  Because a video frame (40 ms at 25 fps) is longer than the ~20-30 ms over
which speech is stationary, each frame gets ``len(offsets_s)`` short analyses centred at
``t + offset`` (default four 25 ms windows 10 ms apart around the frame time ``t``),
concatenated: (T, len(offsets_s) * n_mels).

Per analysis: pre-emphasis ``x[n] - 0.97 x[n-1]``, Hann window of ``window_s``
(samples outside the signal are zeros), ``|rfft|^2`` with ``n_fft`` points, mel filterbank
(HTK mel scale ``2595 log10(1 + f / 700)``, ``n_mels`` triangles from ``fmin`` to
``fmax``), natural log with a floor (``log(energy + floor)``; silence gives the floor,
never -inf).
"""

from __future__ import annotations

import functools

import numpy as np

from render.errors import AvstimError

from .features import PRE_EMPHASIS, _framed

DEFAULT_MEL = {"n_mels": 40, "window_s": 0.025, "offsets_s": (-0.015, -0.005, 0.005, 0.015),
               "n_fft": 512, "fmin": 50.0, "fmax": 8000.0, "floor": 1e-8}


def _hz_to_mel(f):
    return 2595.0 * np.log10(1.0 + np.asarray(f, dtype=np.float64) / 700.0)


def _mel_to_hz(m):
    return 700.0 * (10.0 ** (np.asarray(m, dtype=np.float64) / 2595.0) - 1.0)


@functools.lru_cache(maxsize=8)
def mel_filterbank(n_mels: int, n_fft: int, sample_rate: float, fmin: float, fmax: float) -> np.ndarray:
    """Triangular mel filterbank, (n_mels, n_fft // 2 + 1), peak 1 (HTK style)."""
    if not (0 <= fmin < fmax <= sample_rate / 2 + 1e-9) or n_mels < 1:
        raise AvstimError(f"mel_filterbank: fmin={fmin}, fmax={fmax} Hz, n_mels={n_mels} invalid at "
                          f"{sample_rate} Hz; need 0 <= fmin < fmax <= sample_rate/2 and n_mels >= 1")
    edges = _mel_to_hz(np.linspace(_hz_to_mel(fmin), _hz_to_mel(fmax), n_mels + 2))
    f = np.arange(n_fft // 2 + 1) * sample_rate / n_fft
    lo, mid, hi = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    fb = np.maximum(0.0, np.minimum((f - lo) / (mid - lo), (hi - f) / (hi - mid)))
    fb.setflags(write=False)
    return fb


def log_mel_features(audio: np.ndarray, sample_rate: float, frame_times: np.ndarray, *,
                     n_mels: int = 40, window_s: float = 0.025,
                     offsets_s=(-0.015, -0.005, 0.005, 0.015), n_fft: int = 512,
                     fmin: float = 50.0, fmax: float = 8000.0, floor: float = 1e-8) -> np.ndarray:
    """Log mel energies of short windows around each frame time.

    Parameters
    ----------
    audio : (N,) float mono (full scale 1)
    sample_rate : Hz (``fmax`` is capped at the Nyquist frequency)
    frame_times : (T,) s
    offsets_s : analysis centres relative to each frame time (s)

    Returns
    -------
    (T, len(offsets_s) * n_mels) float64: offset-major (all bands of the first offset,
    then the next ...).
    """
    audio = np.asarray(audio, dtype=np.float64)
    frame_times = np.asarray(frame_times, dtype=np.float64)
    if audio.ndim != 1:
        raise AvstimError(f"log_mel_features: audio has shape {audio.shape}; expected mono (N,)")
    if frame_times.ndim != 1:
        raise AvstimError(f"log_mel_features: frame_times has shape {frame_times.shape}; expected (T,)")
    n_win = int(round(window_s * sample_rate))
    if n_win < 8 or n_win > n_fft:
        raise AvstimError(f"log_mel_features: window of {window_s} s is {n_win} samples at {sample_rate} Hz; "
                          f"it must be 8..n_fft={n_fft} samples - change window_s or n_fft")
    fb = mel_filterbank(int(n_mels), int(n_fft), float(sample_rate), float(fmin),
                        float(min(fmax, sample_rate / 2)))
    win = np.hanning(n_win + 2)[1:-1]
    pre = np.concatenate([audio[:1], audio[1:] - PRE_EMPHASIS * audio[:-1]])
    out = []
    for off in offsets_s:
        centres = np.round((frame_times + float(off)) * sample_rate).astype(np.int64)
        frames = _framed(pre, centres - n_win // 2, n_win) * win
        power = np.abs(np.fft.rfft(frames, int(n_fft), axis=1)) ** 2
        out.append(np.log(power @ fb.T + floor))
    return np.concatenate(out, axis=1) if out else np.zeros((frame_times.shape[0], 0))
