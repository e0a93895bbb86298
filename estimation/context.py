"""Beyond the paper: ridge regression with temporal context.

Each frame's input is the standardised feature vector of that frame and of its
``n_context`` neighbours on either side (edges padded by repeating the first/last
frame of the utterance), i.e. ``F * (2 N + 1)`` inputs.  A ridge regression with
intercept maps it to the targets.  The penalty ``alpha`` is chosen from ``alphas``
by validation (variance-weighted R^2 of all targets) on held-out utterances (the last ``val_fraction`` of the utterances
passed to ``fit``, in the order given; a single array is split into a leading train
and trailing validation block), then the model is refitted on everything.

Used for face PCs from LSP + log RMS (``ContextRidge``, method ``"context-ridge"``;
with squared features and +-12 frames, method ``"context-ridge-quad"``)
and, via :mod:`estimation.head`, for head pose from F0 features.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

from .base import BaseEstimator, as_sequences

log = logging.getLogger(__name__)

DEFAULT_ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4, 3e4, 1e5, 3e5, 1e6)


def stack_context(X: np.ndarray, n_context: int) -> np.ndarray:
    """(T, F) -> (T, F * (2 N + 1)): frames t-N..t+N side by side, edge padded."""
    X = np.asarray(X, dtype=np.float64)
    if n_context == 0:
        return X
    T = X.shape[0]
    Xp = np.concatenate([np.repeat(X[:1], n_context, 0), X, np.repeat(X[-1:], n_context, 0)])
    return np.hstack([Xp[k: k + T] for k in range(2 * n_context + 1)])


def _ridge_solutions(Z: np.ndarray, y: np.ndarray, alphas) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ridge (with intercept) for several alphas: list of (coef (K, D), intercept (K,))."""
    zm = Z.mean(axis=0)
    ym = y.mean(axis=0)
    Zc = Z - zm
    G = Zc.T @ Zc
    b = Zc.T @ (y - ym)
    evals, evecs = np.linalg.eigh(G)
    bt = evecs.T @ b
    out = []
    for a in alphas:
        W = evecs @ (bt / (evals + a)[:, None])  # (D, K)
        out.append((W.T, ym - zm @ W))
    return out


class ContextRidge(BaseEstimator):
    """Ridge regression on features stacked over +-``n_context`` frames.

    Parameters
    ----------
    n_context : int, frames of context each side (N).
    alphas : candidate ridge penalties (on standardised inputs).
    val_fraction : share of the training utterances used to choose alpha.
    quadratic : also feed the squares of the standardised features (a cheap
        nonlinearity; method ``"context-ridge-quad"``).
    """

    _state_names = ("mean_", "scale_", "coef_", "intercept_", "alpha_", "n_features_in_", "val_scores_")

    def __init__(self, *, n_context: int = 5, alphas: tuple = DEFAULT_ALPHAS, val_fraction: float = 0.2,
                 quadratic: bool = False):
        self.n_context = n_context
        self.alphas = alphas
        self.val_fraction = val_fraction
        self.quadratic = quadratic

    def _design(self, Xs: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for x in Xs:
            z = (x - self.mean_) / self.scale_
            if self.quadratic:
                z = np.hstack([z, (z ** 2 - 1.0) / np.sqrt(2.0)])
            out.append(stack_context(z, int(self.n_context)))
        return out

    @staticmethod
    def _rows(Zs, ys):
        Z = np.concatenate(Zs)
        y = np.concatenate(ys)
        ok = np.all(np.isfinite(Z), axis=1) & np.all(np.isfinite(y), axis=1)
        return Z[ok], y[ok]

    def fit(self, X, y) -> "ContextRidge":
        """X: (T, F) or list of (T_i, F) (one per utterance); y: (T, K) or list.

        Frames whose target holds NaN are left out (their features still serve as
        context for their neighbours).
        """
        Xs, ys = as_sequences(X, y, where=f"{type(self).__name__}.fit")
        F = Xs[0].shape[1]
        for i, x in enumerate(Xs):
            if x.shape[1] != F:
                raise AvstimError(f"{type(self).__name__}.fit: X[{i}] has {x.shape[1]} features, X[0] has {F}")
            if not np.all(np.isfinite(x)):
                raise AvstimError(f"{type(self).__name__}.fit: X[{i}] holds NaN/inf features; features must be finite")
        if len(Xs) == 1:  # split one long sequence into blocks
            T = Xs[0].shape[0]
            cut = int(round(T * (1 - self.val_fraction)))
            tr_x, va_x = [Xs[0][:cut]], [Xs[0][cut:]]
            tr_y, va_y = [ys[0][:cut]], [ys[0][cut:]]
        else:
            n_val = max(1, int(round(len(Xs) * self.val_fraction)))
            tr_x, va_x, tr_y, va_y = Xs[:-n_val], Xs[-n_val:], ys[:-n_val], ys[-n_val:]
        allx = np.concatenate(Xs)
        self.mean_ = allx.mean(axis=0)
        sd = allx.std(axis=0)
        self.scale_ = np.where(sd > 1e-12, sd, 1.0)
        self.n_features_in_ = F
        alphas = tuple(float(a) for a in self.alphas)
        scores = np.full(len(alphas), -np.inf)
        if len(alphas) > 1 and all(v.shape[0] > 0 for v in va_x) and sum(t.shape[0] for t in tr_x) > 10:
            Ztr, ytr = self._rows(self._design(tr_x), tr_y)
            Zva, yva = self._rows(self._design(va_x), va_y)
            var = max(float(yva.var(axis=0).sum()), 1e-12)
            for j, (W, b) in enumerate(_ridge_solutions(Ztr, ytr, alphas)):
                err = float(((Zva @ W.T + b - yva) ** 2).mean(axis=0).sum())
                scores[j] = 1 - err / var  # validation R^2 of all targets together (variance-weighted)
            best = int(np.argmax(scores))
        else:
            best = 0
        self.alpha_ = alphas[best]
        self.val_scores_ = scores
        Z, yy = self._rows(self._design(Xs), ys)
        if Z.shape[0] < 2:
            raise AvstimError(f"{type(self).__name__}.fit: fewer than 2 usable frames; pass more data")
        (W, b), = _ridge_solutions(Z, yy, [self.alpha_])
        self.coef_, self.intercept_ = W, b
        log.info("%s: alpha=%g (validation R^2 %s)", type(self).__name__, self.alpha_,
                 np.array2string(scores, precision=3))
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """X (T, F) for one utterance -> (T, K)."""
        X = self._check_X(X)
        if X.shape[0] == 0:
            return np.zeros((0, self.coef_.shape[0]))
        return self._design([X])[0] @ self.coef_.T + self.intercept_


class QuadContextRidge(ContextRidge):
    """ContextRidge with squared features, +-12 frames by default (``"context-ridge-quad"``)."""

    def __init__(self, *, n_context: int = 12, alphas: tuple = DEFAULT_ALPHAS, val_fraction: float = 0.2,
                 quadratic: bool = True):
        super().__init__(n_context=n_context, alphas=alphas, val_fraction=val_fraction, quadratic=quadratic)
