"""Fundamental frequency (F0) per video frame: a YIN-style periodicity detector.

For each frame time ``t`` the cumulative-mean-normalised difference function (CMNDF,
de Cheveigné & Kawahara 2002) is computed over an integration window of
``integration_s`` seconds centred on ``t`` for lags ``sr/fmax .. sr/fmin``:

* candidate period = the first local minimum of the CMNDF below ``threshold``
  (else the global minimum), refined by parabolic interpolation;
* voiced if the CMNDF at the candidate (the aperiodicity) is below ``voicing_threshold``
  and the frame's RMS is above ``silence_threshold`` x the utterance's maximum frame
  RMS (like Praat's silence threshold);
* octave-error protection: voiced frames whose F0 lies more than ~0.6 octave from the
  utterance's median voiced F0 are moved to the sub/super-multiple lag nearest the
  median when the CMNDF there is nearly as good (within ``octave_tolerance``);
  isolated single voiced frames between unvoiced neighbours whose aperiodicity is
  marginal are set unvoiced.

Returns Hz, 0 for unvoiced frames.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)


def _cmndf(frames: np.ndarray, n_int: int, tau_max: int) -> np.ndarray:
    """CMNDF (T, tau_max+1) of frames (T, n_int + tau_max)."""
    T, L = frames.shape
    nfft = 1 << int(np.ceil(np.log2(L + n_int)))
    X = np.fft.rfft(frames, nfft, axis=1)
    H = np.fft.rfft(frames[:, :n_int], nfft, axis=1)
    cross = np.fft.irfft(X * np.conj(H), nfft, axis=1)[:, : tau_max + 1]
    sq = np.concatenate([np.zeros((T, 1)), np.cumsum(frames ** 2, axis=1)], axis=1)
    e0 = sq[:, n_int][:, None]
    taus = np.arange(tau_max + 1)
    e_tau = sq[:, taus + n_int] - sq[:, taus]
    d = np.maximum(e0 + e_tau - 2.0 * cross, 0.0)
    d[:, 0] = 0.0
    cum = np.cumsum(d[:, 1:], axis=1)
    out = np.ones_like(d)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[:, 1:] = np.where(cum > 0, d[:, 1:] * taus[1:] / cum, 1.0)
    return out


def _parabolic(c: np.ndarray, k: int) -> tuple[float, float]:
    if 1 <= k < c.shape[0] - 1:
        a, b, g = c[k - 1], c[k], c[k + 1]
        den = a - 2 * b + g
        if den > 0:
            off = 0.5 * (a - g) / den
            off = float(np.clip(off, -0.5, 0.5))
            return k + off, float(b - 0.25 * (a - g) * off)
    return float(k), float(c[k])


def extract_f0(audio: np.ndarray, sample_rate: float, frame_times: np.ndarray, *,
               fmin: float = 60.0, fmax: float = 400.0, integration_s: float = 0.03,
               threshold: float = 0.15, voicing_threshold: float = 0.3,
               silence_threshold: float = 0.03, octave_tolerance: float = 0.1) -> np.ndarray:
    """F0 (Hz) per frame, 0 for unvoiced.

    Parameters
    ----------
    audio : (N,) float mono
    sample_rate : Hz
    frame_times : (T,) s (analysis centres)
    fmin, fmax : search range (Hz)

    Returns
    -------
    f0 : (T,) float64, Hz; 0 where unvoiced.
    """
    audio = np.asarray(audio, dtype=np.float64)
    frame_times = np.asarray(frame_times, dtype=np.float64)
    if audio.ndim != 1:
        raise AvstimError(f"extract_f0: audio has shape {audio.shape}; expected mono (N,)")
    if frame_times.ndim != 1:
        raise AvstimError(f"extract_f0: frame_times has shape {frame_times.shape}; expected (T,)")
    if not (0 < fmin < fmax < sample_rate / 2):
        raise AvstimError(f"extract_f0: fmin={fmin}, fmax={fmax} Hz invalid at {sample_rate} Hz; "
                          "need 0 < fmin < fmax < sample_rate/2")
    T = frame_times.shape[0]
    if T == 0:
        return np.zeros(0)
    tau_min = max(2, int(np.floor(sample_rate / fmax)))
    tau_max = int(np.ceil(sample_rate / fmin))
    n_int = max(int(round(integration_s * sample_rate)), tau_max)
    L = n_int + tau_max
    centres = np.round(frame_times * sample_rate).astype(np.int64)
    starts = centres - L // 2
    pad_l = int(max(0, -starts.min()))
    pad_r = int(max(0, starts.max() + L - audio.shape[0]))
    xp = np.concatenate([np.zeros(pad_l), audio, np.zeros(pad_r)])
    frames = xp[(starts + pad_l)[:, None] + np.arange(L)[None, :]]
    rms = np.sqrt(np.mean(frames[:, :n_int] ** 2, axis=1))
    peak = rms.max()
    f0 = np.zeros(T)
    if not peak > 0:
        return f0
    frames = frames - frames.mean(axis=1, keepdims=True)
    cm = _cmndf(frames, n_int, tau_max)
    period = np.zeros(T)
    aper = np.ones(T)
    for i in range(T):
        c = cm[i]
        seg = c[tau_min: tau_max + 1]
        below = np.nonzero(seg < threshold)[0]
        if below.size:
            k = below[0]
            while k + 1 < seg.size and seg[k + 1] < seg[k]:
                k += 1
        else:
            k = int(np.argmin(seg))
        tau, val = _parabolic(c, k + tau_min)
        period[i] = tau
        aper[i] = val
    voiced = (aper < voicing_threshold) & (rms > silence_threshold * peak)
    f0[voiced] = sample_rate / period[voiced]
    # Octave-error protection about the utterance median.
    if voiced.sum() >= 3:
        med = np.median(f0[voiced])
        for i in np.nonzero(voiced)[0]:
            ratio = np.log2(f0[i] / med)
            if abs(ratio) < 0.6:
                continue
            target = sample_rate / med
            best = None
            for mult in (0.25, 1 / 3, 0.5, 2.0, 3.0, 4.0):
                tau_c = period[i] * mult
                if abs(np.log2(tau_c / target)) > 0.5 or not (tau_min <= tau_c <= tau_max - 1):
                    continue
                k = int(round(tau_c))
                lo, hi = max(tau_min, k - 2), min(tau_max, k + 2)
                k = lo + int(np.argmin(cm[i, lo: hi + 1]))
                tau, val = _parabolic(cm[i], k)
                if val <= aper[i] + octave_tolerance and (best is None or val < best[1]):
                    best = (tau, val)
            if best is not None:
                f0[i] = sample_rate / best[0]
    # Isolated voiced frames with marginal periodicity -> unvoiced.
    v = f0 > 0
    for i in range(T):
        if v[i] and (i == 0 or not v[i - 1]) and (i == T - 1 or not v[i + 1]) and aper[i] > 0.5 * voicing_threshold:
            f0[i] = 0.0
    return f0
