"""Closed-loop recurrent estimation with resets to measured values (paper §2.1).

The recurrent estimators predict frame ``n`` from their own estimates of frames
``n-1`` and ``n-2`` and the EMG.  They start from the measured face PCs of frames 0
and 1.  With a threshold, after each step the marker-space error of the estimate is

    err_n = max over markers m of || sum_k (yhat_n,k - y_n,k) * basis[k, m] ||   (mm)

i.e. the largest Euclidean distance between the markers rebuilt from the estimated
and from the measured PCs (so the PCA truncation residual of the measurement, which
no estimator can remove, does not count).  When ``err_n > threshold_mm`` the state is
re-initialised: the recursion state (frames ``n`` and ``n-1``) is set to the measured
values, the output at frame ``n`` is the measured value (earlier outputs are kept) and
a reset is counted.
Frames whose measurement is missing (NaN) are never checked.
"""

from __future__ import annotations

import numpy as np

from render.errors import AvstimError


def marker_error_mm(dpc: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Max-over-markers Euclidean error.  dpc (..., K) PC errors, basis (K, M, 3) -> (...) mm."""
    d = np.einsum("...k,kmc->...mc", dpc, basis)
    return np.sqrt(np.sum(d * d, axis=-1)).max(axis=-1)


def run_closed_loop(step, inputs: np.ndarray, y_init: np.ndarray, *, measured: np.ndarray | None = None,
                    threshold_mm: float | None = None, basis: np.ndarray | None = None):
    """Run ``y_n = step(y_{n-1}, y_{n-2}, inputs[n])`` for n = 2..T-1.

    Parameters
    ----------
    step : callable (y1 (1, K), y2 (1, K), u (1, D)) -> (1, K)
    inputs : (T, D) per-frame inputs
    y_init : (2, K) values of frames 0 and 1
    measured : (T, K) measured PCs (NaN where missing); needed with a threshold
    threshold_mm : reset threshold in mm, or None for no resets
    basis : (K, M, 3) PCA basis in mm per PC unit (needed with a threshold)

    Returns
    -------
    (yhat (T, K), resets: int array of the frame indices where a reset happened)
    """
    u = np.asarray(inputs, dtype=np.float64)
    y0 = np.asarray(y_init, dtype=np.float64)
    if u.ndim != 2:
        raise AvstimError(f"run_closed_loop: inputs have shape {u.shape}; expected (T, D)")
    T = u.shape[0]
    if y0.ndim != 2 or y0.shape[0] != 2:
        raise AvstimError(f"run_closed_loop: y_init has shape {y0.shape}; expected (2, K)")
    K = y0.shape[1]
    if threshold_mm is not None:
        if measured is None or basis is None:
            raise AvstimError("run_closed_loop: a reset threshold needs the measured PCs and the PCA basis")
        if not (np.isfinite(threshold_mm) and threshold_mm > 0):
            raise AvstimError(f"run_closed_loop: threshold_mm={threshold_mm!r}; pass a positive number of mm or None")
        measured = np.asarray(measured, dtype=np.float64)
        if measured.shape != (T, K):
            raise AvstimError(f"run_closed_loop: measured has shape {measured.shape}; expected ({T}, {K})")
        if basis.shape[0] != K:
            raise AvstimError(f"run_closed_loop: basis has {basis.shape[0]} components; expected {K}")
    if not np.all(np.isfinite(y0)):
        raise AvstimError("run_closed_loop: the initial values hold NaN; start on two measured frames")
    yhat = np.zeros((T, K))
    yhat[: min(T, 2)] = y0[: min(T, 2)]
    s1, s2 = yhat[1].copy(), yhat[0].copy()  # recursion state: estimates of frames n-1, n-2
    resets = []
    for n in range(2, T):
        p = step(s1[None], s2[None], u[n][None])[0]
        s2 = s1
        if threshold_mm is not None:
            m = measured[n]
            if np.all(np.isfinite(m)) and marker_error_mm(p - m, basis) > threshold_mm:
                p = m.copy()
                if np.all(np.isfinite(measured[n - 1])):
                    s2 = measured[n - 1].copy()
                resets.append(n)
        yhat[n] = p
        s1 = p
    return yhat, np.array(resets, dtype=int)
