"""Small scikit-learn-style base class shared by the estimators.

Conventions: keyword-only ``__init__`` that only stores its parameters; ``fit``
returns ``self``; learned state lives in attributes ending in ``_`` (numpy arrays or
json-able scalars) so that :mod:`estimation.models` can store it in ``.npz`` files
without pickling; ``predict`` / ``transform`` raise :class:`AvstimError` before ``fit``.
"""

from __future__ import annotations

import inspect

import numpy as np

from render.errors import AvstimError


class BaseEstimator:
    """Parameter handling + fitted-state checks."""

    #: names of learned attributes (trailing underscore) written by ``fit``
    _state_names: tuple[str, ...] = ()

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p.name for p in sig.parameters.values()
                if p.name != "self" and p.kind == p.KEYWORD_ONLY]

    def get_params(self) -> dict:
        """The constructor parameters as a dict (json-able values)."""
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params) -> "BaseEstimator":
        valid = self._param_names()
        for k, v in params.items():
            if k not in valid:
                raise AvstimError(f"{type(self).__name__}: unknown parameter '{k}'; valid: {', '.join(valid)}")
            setattr(self, k, v)
        return self

    def is_fitted(self) -> bool:
        return all(hasattr(self, n) for n in self._state_names)

    def _check_fitted(self) -> None:
        if not self.is_fitted():
            raise AvstimError(f"{type(self).__name__} is not fitted; call fit() first or load a trained "
                              "model with estimation.models (retrain: 'avstim estimate train')")

    def _check_X(self, X) -> np.ndarray:
        """Fitted check + ``X`` as (T, n_features_in_) float64 for ``predict``."""
        self._check_fitted()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features_in_:
            raise AvstimError(f"{type(self).__name__}.predict: X has shape {X.shape}; "
                              f"expected (T, {self.n_features_in_})")
        return X

    def state(self) -> dict:
        """Learned attributes, for saving."""
        self._check_fitted()
        return {n: getattr(self, n) for n in self._state_names}

    def set_state(self, state: dict) -> "BaseEstimator":
        missing = [n for n in self._state_names if n not in state]
        if missing:
            raise AvstimError(f"{type(self).__name__}: stored model lacks {', '.join(missing)}; "
                              "retrain it with 'avstim estimate train'")
        for n in self._state_names:
            v = state[n]
            if isinstance(v, np.ndarray) and v.ndim == 0:
                v = v.item()
            setattr(self, n, v)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"


def as_sequences(X, y=None, *, n_features: int | None = None, n_targets: int | None = None,
                 where: str = "fit"):
    """Normalise ``X`` (and ``y``) to lists of 2-D float arrays (one per utterance).

    ``X`` is a (T, F) array or a list of (T_i, F) arrays; ``y`` likewise (T, K).
    """
    def _list(a, name, width):
        seq = [a] if isinstance(a, np.ndarray) else list(a)
        out = []
        for i, s in enumerate(seq):
            s = np.asarray(s, dtype=np.float64)
            if s.ndim == 1 and name == "y":
                s = s[:, None]
            if s.ndim != 2 or (width is not None and s.shape[1] != width):
                exp = f"(T, {width})" if width is not None else "(T, F)"
                raise AvstimError(f"{where}: {name}[{i}] has shape {s.shape}; expected {exp}")
            out.append(s)
        if not out:
            raise AvstimError(f"{where}: {name} is empty; pass at least one utterance")
        return out

    Xs = _list(X, "X", n_features)
    if y is None:
        return Xs
    ys = _list(y, "y", n_targets)
    if len(ys) != len(Xs):
        raise AvstimError(f"{where}: X has {len(Xs)} utterances but y has {len(ys)}; pass matching lists")
    for i, (a, b) in enumerate(zip(Xs, ys)):
        if a.shape[0] != b.shape[0]:
            raise AvstimError(f"{where}: utterance {i}: X has {a.shape[0]} frames but y has {b.shape[0]}")
    return Xs, ys
