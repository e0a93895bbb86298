"""The paper's linear acoustics-to-face map: ``p = A y + b`` by least squares.

Kuratate et al. (and Yehia et al. 1998) estimate the face components ``p`` (K) from the
10 LSP values ``y`` of the same frame with one affine map fitted by least squares.
``use_energy=False`` (default, as in the paper) uses only the LSP columns of the
(T, 11) feature matrix; ``use_energy=True`` adds the log RMS column.
"""

from __future__ import annotations

import numpy as np

from render.errors import AvstimError

from .base import BaseEstimator, as_sequences


class LinearFaceEstimator(BaseEstimator):
    """Affine least-squares map from acoustic features (T, 11) to face PCs (T, K)."""

    _state_names = ("coef_", "intercept_", "n_features_in_")

    def __init__(self, *, use_energy: bool = False, n_lsp: int = 10):
        self.use_energy = use_energy
        self.n_lsp = n_lsp

    def _cols(self, X: np.ndarray) -> np.ndarray:
        return X if self.use_energy else X[:, : self.n_lsp]

    def fit(self, X, y) -> "LinearFaceEstimator":
        """X: (T, 11) or list of (T_i, 11); y: (T, K) or list.  Rows with NaN are skipped."""
        Xs, ys = as_sequences(X, y, n_features=self.n_lsp + 1, where="LinearFaceEstimator.fit")
        Xa = self._cols(np.concatenate(Xs))
        ya = np.concatenate(ys)
        ok = np.all(np.isfinite(Xa), axis=1) & np.all(np.isfinite(ya), axis=1)
        if ok.sum() <= Xa.shape[1]:
            raise AvstimError(f"LinearFaceEstimator.fit: only {ok.sum()} usable frames for "
                              f"{Xa.shape[1]} features; pass more data")
        D = np.hstack([Xa[ok], np.ones((ok.sum(), 1))])
        W, *_ = np.linalg.lstsq(D, ya[ok], rcond=None)
        self.coef_ = W[:-1].T  # (K, F)
        self.intercept_ = W[-1]  # (K,)
        self.n_features_in_ = self.n_lsp + 1
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """X (T, 11) -> PCs (T, K)."""
        X = self._check_X(X)
        return self._cols(X) @ self.coef_.T + self.intercept_
