"""Head-motion estimators: F0 (+ log RMS) -> head pose (6).

Kuratate et al. (section 3) report high correlations between F0 and rigid head motion.
Inputs per frame (:func:`head_features`, (T, 3)): ``log(F0 / 100 Hz)`` for voiced
frames and 0 for unvoiced ones, a voicing flag (1/0), and the log RMS energy.
Targets: ``head_pose`` (rx, ry, rz deg, tx, ty, tz mm) with each utterance's own
mean pose removed (within-utterance motion; between-session offsets dominate the raw
values), so predictions are motion about the reference pose.

Methods (``make_head_estimator``):

* ``"context-mlp"`` (default): a small multi-output time-delay network over +-25
  frames (:class:`HeadContextMLP`, nonlinear, temporal context);
* ``"context-ridge"``: ridge over +-10 frames of context (:class:`HeadContextRidge`);
* ``"linear"``: frame-by-frame least squares (no context), the paper's analysis.
"""

from __future__ import annotations

import numpy as np

from render.errors import AvstimError

from .context import DEFAULT_ALPHAS, ContextRidge
from .mlp import ContextMLP

DEFAULT_HEAD_METHOD = "context-mlp"
HEAD_METHODS = ("context-mlp", "context-ridge", "linear")
HEAD_FEATURE_NAMES = ("log_f0_rel100", "voiced", "log_rms")


def head_features(f0: np.ndarray, log_rms: np.ndarray) -> np.ndarray:
    """(T,) F0 Hz (0 = unvoiced) and (T,) log RMS -> (T, 3) head-model inputs."""
    f0 = np.asarray(f0, dtype=np.float64)
    log_rms = np.asarray(log_rms, dtype=np.float64)
    if f0.ndim != 1 or log_rms.shape != f0.shape:
        raise AvstimError(f"head_features: f0 has shape {f0.shape}, log_rms {log_rms.shape}; expected matching (T,)")
    voiced = f0 > 0
    lf = np.zeros_like(f0)
    lf[voiced] = np.log(f0[voiced] / 100.0)
    return np.column_stack([lf, voiced.astype(np.float64), log_rms])


class HeadContextRidge(ContextRidge):
    """ContextRidge on (T, 3) head features -> (T, 6) pose; default +-10 frames."""

    def __init__(self, *, n_context: int = 10, alphas: tuple = DEFAULT_ALPHAS, val_fraction: float = 0.2):
        super().__init__(n_context=n_context, alphas=alphas, val_fraction=val_fraction)


class HeadLinear(ContextRidge):
    """Frame-by-frame least squares (tiny ridge) on (T, 3) head features -> (T, 6)."""

    def __init__(self, *, n_context: int = 0, alphas: tuple = (1e-6,), val_fraction: float = 0.2):
        super().__init__(n_context=n_context, alphas=alphas, val_fraction=val_fraction)


class HeadContextMLP(ContextMLP):
    """ContextMLP sized for (T, 3) head features -> (T, 6) pose; +-25 frames (1 s at 25 fps)."""

    def __init__(self, *, n_context: int = 25, n_proj: int = 8, n_hidden: int = 32,
                 learning_rate: float = 1e-3, batch_size: int = 256, max_epochs: int = 30,
                 patience: int = 5, weight_decay: float = 1e-3, val_fraction: float = 0.1,
                 lr_decay: float = 1.0, n_seeds: int = 3, seed: int = 0):
        super().__init__(n_context=n_context, n_proj=n_proj, n_hidden=n_hidden, learning_rate=learning_rate,
                         batch_size=batch_size, max_epochs=max_epochs, patience=patience,
                         weight_decay=weight_decay, val_fraction=val_fraction, lr_decay=lr_decay,
                         n_seeds=n_seeds, seed=seed)


def make_head_estimator(method: str | None = None, **kw):
    """Unfitted head estimator for ``method`` (default :data:`DEFAULT_HEAD_METHOD`)."""
    method = DEFAULT_HEAD_METHOD if method is None else method
    reg = {"context-mlp": HeadContextMLP, "context-ridge": HeadContextRidge, "linear": HeadLinear}
    if method not in reg:
        raise AvstimError(f"head method '{method}' is unknown; choose one of: {', '.join(reg)}")
    return reg[method](**kw)
