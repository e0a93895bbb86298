"""Principal component analysis of 3-D marker positions.

``FacePCA`` works on marker arrays (T, M, 3); frames with any NaN are skipped in
``fit``.  ``mean_`` is the mean of the training frames, ``components_`` (K, M, 3) are
orthonormal (as flattened vectors), so ``markers ~ mean_ + sum_k pcs[:, k] *
components_[k]`` with PCs in mm.

Centring choice used for the shipped model (see :mod:`estimation.train`): each
utterance's own mean marker shape is removed and the *global* mean shape added back
before fitting, so ``mean_`` is the dataset-mean face and the components describe
within-utterance (speech) motion rather than the between-session offsets that
dominate the raw data (README of grid_s1).  The PCA itself applies no per-utterance
centring: ``transform`` simply subtracts ``mean_``.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

from .base import BaseEstimator

log = logging.getLogger(__name__)


class FacePCA(BaseEstimator):
    """PCA over markers.

    Parameters
    ----------
    n_components : int, number of components K kept (<= min(n_frames - 1, 3M)).
    """

    _state_names = ("mean_", "components_", "explained_variance_", "explained_variance_ratio_",
                    "n_markers_")

    def __init__(self, *, n_components: int = 7):
        self.n_components = n_components

    def _check_markers(self, markers, where: str) -> np.ndarray:
        m = np.asarray(markers, dtype=np.float64)
        if m.ndim != 3 or m.shape[2] != 3:
            raise AvstimError(f"FacePCA.{where}: markers have shape {m.shape}; expected (T, M, 3)")
        if hasattr(self, "n_markers_") and m.shape[1] != self.n_markers_:
            raise AvstimError(f"FacePCA.{where}: markers have {m.shape[1]} markers; the model was fitted "
                              f"on {self.n_markers_}")
        return m

    def fit(self, markers: np.ndarray) -> "FacePCA":
        """Fit on markers (T, M, 3) mm; frames holding NaN are skipped."""
        m = self._check_markers(markers, "fit")
        T, M, _ = m.shape
        X = m.reshape(T, M * 3)
        ok = np.all(np.isfinite(X), axis=1)
        X = X[ok]
        K = int(self.n_components)
        if K < 1 or K > min(X.shape[0] - 1, M * 3):
            raise AvstimError(f"FacePCA: n_components={K} invalid for {X.shape[0]} valid frames x {M * 3} "
                              f"coordinates; use 1..{max(1, min(X.shape[0] - 1, M * 3))}")
        mean = X.mean(axis=0)
        Xc = X - mean
        _, s, vt = np.linalg.svd(Xc, full_matrices=False)
        # deterministic sign: largest-magnitude coordinate of each component positive
        signs = np.sign(vt[np.arange(vt.shape[0]), np.argmax(np.abs(vt), axis=1)])
        signs[signs == 0] = 1
        vt = vt * signs[:, None]
        var = s ** 2 / max(X.shape[0] - 1, 1)
        self.mean_ = mean.reshape(M, 3)
        self.components_ = vt[:K].reshape(K, M, 3)
        self.explained_variance_ = var[:K]
        self.explained_variance_ratio_ = var[:K] / var.sum()
        self.n_markers_ = M
        log.info("FacePCA: %d components explain %.1f %% of the variance (%d frames)",
                 K, 100 * self.explained_variance_ratio_.sum(), X.shape[0])
        return self

    def transform(self, markers: np.ndarray) -> np.ndarray:
        """Markers (T, M, 3) -> PCs (T, K); NaN frames give NaN rows."""
        self._check_fitted()
        m = self._check_markers(markers, "transform")
        T = m.shape[0]
        X = (m - self.mean_[None]).reshape(T, -1)
        return X @ self.components_.reshape(self.components_.shape[0], -1).T

    def inverse_transform(self, pcs: np.ndarray) -> np.ndarray:
        """PCs (T, K) -> markers (T, M, 3)."""
        self._check_fitted()
        p = np.asarray(pcs, dtype=np.float64)
        K = self.components_.shape[0]
        if p.ndim != 2 or p.shape[1] != K:
            raise AvstimError(f"FacePCA.inverse_transform: pcs have shape {p.shape}; expected (T, {K})")
        return self.mean_[None] + np.einsum("tk,kmc->tmc", p, self.components_)
