"""Shared machinery of the recurrent EMG -> face-PC estimators.

A recurrent estimator maps, for frame ``n``, its estimates of frames ``n-1`` and
``n-2`` and the EMG features around frame ``n`` to the estimate of frame ``n``.  EMG
features are the per-frame envelopes of :func:`estimation.emg.preprocess.emg_features`
(T, F); ``emg_lags`` lists which frames' features feed step ``n``: lag ``l`` means
frame ``n - l`` (lag 1 = the paper's ``e_{n-1}``; negative lags look ahead, allowed
offline).  Frames before 0 / after T-1 repeat the edge frame.
"""

from __future__ import annotations

import numpy as np

from render.errors import AvstimError

from ..base import BaseEstimator, as_sequences
from .resets import run_closed_loop


def lagged(E: np.ndarray, lags) -> np.ndarray:
    """E (T, F) -> (T, F * len(lags)); block j holds E[n - lags[j]] (edges repeated)."""
    T = E.shape[0]
    idx = np.arange(T)
    return np.hstack([E[np.clip(idx - int(lag), 0, T - 1)] for lag in lags])


class RecurrentFaceModel(BaseEstimator):
    """Base: subclasses define ``_fit(Us, Ys)`` and ``_step(y1, y2, u)`` in model units."""

    def _check_E(self, E, where):
        E = np.asarray(E, dtype=np.float64)
        if E.ndim != 2 or E.shape[1] != self.n_features_in_:
            raise AvstimError(f"{type(self).__name__}.{where}: EMG features have shape {E.shape}; expected "
                              f"(T, {self.n_features_in_}) (channels x samples per frame the model was trained on)")
        if not np.all(np.isfinite(E)):
            raise AvstimError(f"{type(self).__name__}.{where}: EMG features hold NaN/inf; preprocess the EMG first")
        return E

    def _sequences(self, E, Y, where):
        Es, Ys = as_sequences(E, Y, where=f"{type(self).__name__}.{where}")
        F = Es[0].shape[1]
        K = Ys[0].shape[1]
        for i, (e, y) in enumerate(zip(Es, Ys)):
            if e.shape[1] != F or y.shape[1] != K:
                raise AvstimError(f"{type(self).__name__}.{where}: utterance {i} has {e.shape[1]} features / "
                                  f"{y.shape[1]} PCs; expected {F} / {K} like utterance 0")
            if not np.all(np.isfinite(e)):
                raise AvstimError(f"{type(self).__name__}.{where}: EMG features of utterance {i} hold NaN/inf")
        return Es, Ys

    def inputs(self, E) -> np.ndarray:
        """Per-frame step inputs (T, D) in model units from EMG features (T, F)."""
        self._check_fitted()
        return self._inputs(self._check_E(E, "inputs"))

    def simulate(self, E, y_init, *, measured=None, threshold_mm=None, basis=None):
        """Closed-loop estimate of an utterance.

        Parameters
        ----------
        E : (T, F) EMG features
        y_init : (2, K) face PCs of frames 0 and 1 (measured, or zeros = neutral face)
        measured, threshold_mm, basis : see :func:`estimation.emg.resets.run_closed_loop`

        Returns
        -------
        (yhat (T, K) face PCs, resets (int array of frame indices))
        """
        self._check_fitted()
        E = self._check_E(E, "simulate")
        y_init = np.asarray(y_init, dtype=np.float64)
        if y_init.shape != (2, self.n_targets_):
            raise AvstimError(f"{type(self).__name__}.simulate: y_init has shape {y_init.shape}; "
                              f"expected (2, {self.n_targets_})")
        u = self._inputs(E)
        ys = self._y_scale()
        step = lambda a, b, x: self._step(a / ys, b / ys, x) * ys  # noqa: E731
        return run_closed_loop(step, u, y_init, measured=measured, threshold_mm=threshold_mm, basis=basis)

    def predict(self, E, y_init=None) -> np.ndarray:
        """EMG features (T, F) -> PCs (T, K), closed loop without resets from ``y_init`` (default 0)."""
        self._check_fitted()
        y0 = np.zeros((2, self.n_targets_)) if y_init is None else y_init
        return self.simulate(E, y0)[0]

    def _y_scale(self):
        return np.ones(self.n_targets_)
