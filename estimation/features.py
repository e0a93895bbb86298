"""Acoustic features per video frame: line spectrum pairs (LSP) + log RMS energy.

Following Kuratate et al. (and Yehia et al. 1998), the speech acoustics are summarised
per frame by 10 line spectrum pair frequencies of an order-10 LPC model plus the
RMS amplitude.  For frame time ``t`` (s):

* a Hann window of ``window_s`` seconds is centred on sample ``t * sample_rate``
  (samples outside the signal are zeros);
* LPC: pre-emphasis ``x[n] - 0.97 x[n-1]`` (of the whole signal), windowing, the
  autocorrelation method solved by Levinson recursion (``scipy.linalg.solve_toeplitz``);
  convention ``A(z) = 1 + a1 z^-1 + ... + ap z^-p`` (``lpc`` returns ``[1, a1..ap]``,
  the same sign convention as SPTK, which stores the gain in place of the leading 1);
* LSP: angles in (0, pi) of the roots of ``P(z) = A(z) + z^-(p+1) A(1/z)`` and
  ``Q(z) = A(z) - z^-(p+1) A(1/z)`` (trivial roots at z = -1 / +1 removed);
* log RMS: natural log of the RMS of the Hann-windowed *un-pre-emphasised* signal,
  normalised by the window's RMS (so a steady sine of amplitude 1 gives log(1/sqrt 2)),
  floored at ``log(rms_floor)``.

Silent frames (windowed RMS below ``rms_floor``) get the LSP of ``A(z) = 1``, i.e.
evenly spaced frequencies ``pi k / (p + 1)``, and the floor energy: never NaN.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)

PRE_EMPHASIS = 0.97
RMS_FLOOR = 1e-5
FEATURE_NAMES = tuple([f"lsp{i + 1}" for i in range(10)] + ["log_rms"])


def neutral_lsp(order: int = 10) -> np.ndarray:
    """LSP of the flat spectrum ``A(z) = 1``: ``pi * k / (order + 1)``, k = 1..order."""
    return np.pi * np.arange(1, order + 1) / (order + 1)


def lpc(frame: np.ndarray, order: int = 10) -> np.ndarray:
    """LPC coefficients of a (windowed) frame by the autocorrelation method.

    Parameters
    ----------
    frame : (N,) float, N > order
    order : int

    Returns
    -------
    a : (order + 1,) float, ``a[0] = 1``; ``A(z) = sum_i a[i] z^-i``.  An all-zero frame
        gives ``[1, 0, ..., 0]``.
    """
    from scipy.linalg import solve_toeplitz

    frame = np.asarray(frame, dtype=np.float64)
    if frame.ndim != 1 or frame.shape[0] <= order:
        raise AvstimError(f"lpc: frame has shape {frame.shape}; expected (N,) with N > order={order}")
    n = frame.shape[0]
    r = np.array([np.dot(frame[: n - k], frame[k:]) for k in range(order + 1)])
    a = np.zeros(order + 1)
    a[0] = 1.0
    if not r[0] > 0 or not np.isfinite(r[0]):
        return a
    r = r.copy()
    r[0] *= 1.0 + 1e-9  # white-noise correction: keeps the Toeplitz system positive definite
    a[1:] = solve_toeplitz(r[:order], -r[1: order + 1])
    return a


def lpc_to_lsp(a: np.ndarray) -> np.ndarray:
    """Line spectrum pair frequencies of an LPC polynomial.

    Parameters
    ----------
    a : (p + 1,) float with ``a[0] = 1`` (``A(z) = 1 + a1 z^-1 + ...``), minimum phase.

    Returns
    -------
    lsp : (p,) float, radians, strictly increasing in (0, pi).
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] < 2 or a[0] == 0 or not np.all(np.isfinite(a)):
        raise AvstimError(f"lpc_to_lsp: LPC vector has shape {a.shape} / bad values; "
                          "expected finite (p+1,) with a[0] != 0 (as returned by lpc())")
    a = a / a[0]
    p = a.shape[0] - 1
    ext = np.concatenate([a, [0.0]])
    rev = ext[::-1]
    P = ext + rev  # symmetric, degree p+1
    Q = ext - rev  # antisymmetric
    # Remove the trivial roots: Q always has z = +1; for even p, P has z = -1,
    # for odd p, Q also has z = -1.
    if p % 2 == 0:
        P = np.polydiv(P, [1.0, 1.0])[0]
        Q = np.polydiv(Q, [1.0, -1.0])[0]
    else:
        Q = np.polydiv(Q, [1.0, 0.0, -1.0])[0]
    w = []
    for poly in (P, Q):
        roots = np.roots(poly)
        ang = np.angle(roots)
        ang = np.sort(np.abs(ang))
        # complex-conjugate pairs: each frequency appears twice
        w.append(ang[::2] if ang.size % 2 == 0 else ang[1::2])
    lsp = np.sort(np.concatenate(w))[:p]
    if lsp.shape[0] != p:
        raise AvstimError("lpc_to_lsp: root finding failed; the LPC polynomial is not minimum phase")
    # Guard against round-off ties / endpoints (keeps the set strictly increasing in (0, pi)).
    eps = 1e-9
    lsp = np.clip(lsp, eps, np.pi - eps)
    for i in range(1, p):
        if lsp[i] <= lsp[i - 1]:
            lsp[i] = lsp[i - 1] + eps
    return lsp


def _frame_starts(frame_times: np.ndarray, sample_rate: float, n_win: int) -> np.ndarray:
    centres = np.round(np.asarray(frame_times, dtype=np.float64) * sample_rate).astype(np.int64)
    return centres - n_win // 2


def _framed(x: np.ndarray, starts: np.ndarray, n_win: int) -> np.ndarray:
    """(T, n_win) frames of ``x`` starting at ``starts`` (zeros outside the signal)."""
    pad_l = int(max(0, -starts.min())) if starts.size else 0
    pad_r = int(max(0, starts.max() + n_win - x.shape[0])) if starts.size else 0
    xp = np.concatenate([np.zeros(pad_l), x, np.zeros(pad_r)])
    idx = (starts + pad_l)[:, None] + np.arange(n_win)[None, :]
    return xp[idx]


def acoustic_features(audio: np.ndarray, sample_rate: float, frame_times: np.ndarray, *,
                      window_s: float = 0.04, order: int = 10,
                      rms_floor: float = RMS_FLOOR) -> np.ndarray:
    """LSP + log RMS per frame.

    Parameters
    ----------
    audio : (N,) float mono signal (full scale = 1)
    sample_rate : Hz
    frame_times : (T,) s, window centres
    window_s : Hann window length (s)
    order : LPC order (number of LSPs)

    Returns
    -------
    features : (T, order + 1) float: ``order`` LSP values (rad) then log RMS.
    """
    audio = np.asarray(audio, dtype=np.float64)
    frame_times = np.asarray(frame_times, dtype=np.float64)
    if audio.ndim != 1:
        raise AvstimError(f"acoustic_features: audio has shape {audio.shape}; expected mono (N,) - mix channels first")
    if frame_times.ndim != 1:
        raise AvstimError(f"acoustic_features: frame_times has shape {frame_times.shape}; expected (T,)")
    if not np.all(np.isfinite(audio)):
        raise AvstimError("acoustic_features: audio holds NaN/inf samples; clean the signal first")
    n_win = int(round(window_s * sample_rate))
    if n_win <= order + 1:
        raise AvstimError(f"acoustic_features: window of {window_s} s is {n_win} samples at {sample_rate} Hz; "
                          f"it must exceed order+1={order + 1} samples - use a longer window")
    win = np.hanning(n_win + 2)[1:-1]  # strictly positive Hann
    win_rms = np.sqrt(np.mean(win ** 2))
    pre = np.concatenate([audio[:1], audio[1:] - PRE_EMPHASIS * audio[:-1]])
    starts = _frame_starts(frame_times, sample_rate, n_win)
    raw = _framed(audio, starts, n_win) * win
    emph = _framed(pre, starts, n_win) * win
    rms = np.sqrt(np.mean(raw ** 2, axis=1)) / win_rms
    T = frame_times.shape[0]
    out = np.empty((T, order + 1))
    neutral = neutral_lsp(order)
    n_silent = 0
    for i in range(T):
        if rms[i] < rms_floor or not np.any(emph[i]):
            out[i, :order] = neutral
            n_silent += 1
        else:
            out[i, :order] = lpc_to_lsp(lpc(emph[i], order))
    out[:, order] = np.log(np.maximum(rms, rms_floor))
    if n_silent:
        log.debug("acoustic_features: %d of %d frames silent (neutral LSP)", n_silent, T)
    return out
