"""Paper Eq. 1: linear second-order autoregressive (ARX) estimator.

Kuratate et al. §2.1 (after Yehia et al.):  y_n = A1 y_{n-1} + A2 y_{n-2} + B1 e_{n-1}
with y the face PCs and e the EMG.  Here an intercept ``c`` is added (the EMG
envelopes are not zero-mean) and the coefficients are the ordinary least-squares
solution of the one-step-ahead equations over all training frames n >= 2 whose
frames n, n-1, n-2 are measured (``np.linalg.lstsq``; ``ridge`` > 0 adds a Tikhonov
term on A1, A2, B1).  In estimation the recursion runs closed loop on its own
estimates (see :mod:`estimation.emg.resets`).
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

from .recurrent import RecurrentFaceModel, lagged

log = logging.getLogger(__name__)


class AR2(RecurrentFaceModel):
    """y_n = A1 y_{n-1} + A2 y_{n-2} + B1 [e_{n-l} for l in emg_lags] + c.

    Parameters
    ----------
    emg_lags : tuple of int, frames of EMG features feeding step n (default (1,) = Eq. 1)
    ridge : float, Tikhonov weight (0 = plain least squares)
    """

    _state_names = ("A1_", "A2_", "B1_", "c_", "n_features_in_", "n_targets_")

    def __init__(self, *, emg_lags: tuple = (1,), ridge: float = 0.0):
        self.emg_lags = emg_lags
        self.ridge = ridge

    def design(self, E: np.ndarray, Y: np.ndarray):
        """One utterance -> (D (n_rows, 2K + F*L + 1), target (n_rows, K)) over usable n >= 2."""
        U = lagged(E, self.emg_lags)
        T = Y.shape[0]
        n = np.arange(2, T)
        D = np.hstack([Y[n - 1], Y[n - 2], U[n], np.ones((n.size, 1))])
        t = Y[n]
        ok = np.all(np.isfinite(D), axis=1) & np.all(np.isfinite(t), axis=1)
        return D[ok], t[ok]

    def fit(self, E, Y) -> "AR2":
        """E: (T, F) EMG features or a list; Y: (T, K) face PCs (NaN = missing) or a list."""
        Es, Ys = self._sequences(E, Y, "fit")
        parts = [self.design(e, y) for e, y in zip(Es, Ys)]
        D = np.concatenate([p[0] for p in parts])
        t = np.concatenate([p[1] for p in parts])
        K, F = Ys[0].shape[1], Es[0].shape[1]
        if D.shape[0] < D.shape[1]:
            raise AvstimError(f"AR2.fit: {D.shape[0]} usable frames for {D.shape[1]} coefficients; pass more data")
        if self.ridge > 0:
            R = float(self.ridge) * np.eye(D.shape[1])
            R[-1, -1] = 0.0
            W = np.linalg.solve(D.T @ D + R, D.T @ t)
        else:
            W, *_ = np.linalg.lstsq(D, t, rcond=None)
        self.A1_ = W[:K].T
        self.A2_ = W[K:2 * K].T
        self.B1_ = W[2 * K:-1].T
        self.c_ = W[-1]
        self.n_features_in_ = F
        self.n_targets_ = K
        res = t - D @ W
        log.info("AR2: %d frames, one-step RMS residual %s", D.shape[0], np.sqrt(np.mean(res ** 2, axis=0)).round(3))
        return self

    def _inputs(self, E):
        return lagged(E, self.emg_lags)

    def _step(self, y1, y2, u):
        return y1 @ self.A1_.T + y2 @ self.A2_.T + u @ self.B1_.T + self.c_
