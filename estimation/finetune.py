"""Fine-tuning of a stored face network from its weights (:func:`fine_tune`), used by
``avstim estimate adapt`` (:mod:`estimation.adapt`: a new talker) and by ``avstim estimate train``
(:mod:`estimation.train`: the own-voice tuning after the voice copies).  Its own module so that
neither of those imports the other.
"""

from __future__ import annotations

import copy
import logging

import numpy as np

from render.errors import AvstimError

from .mlp import context_index, forward, objective

log = logging.getLogger(__name__)

ADAPT_PARAMS = {"learning_rate": 3e-4, "max_epochs": 15, "patience": 4, "pull": 1e-2, "val_fraction": 0.2,
                "batch_size": 128}
_W = ("W0_", "b0_", "W1_", "b1_", "W2_", "b2_")


def fine_tune(est, X, y, *, learning_rate: float = 3e-4, max_epochs: int = 15, patience: int = 4, pull: float = 1e-2,
              val_fraction: float = 0.2, batch_size: int = 128, seed: int = 0):
    """A copy of the fitted :class:`estimation.mlp.ContextMLP` ``est`` fine-tuned on X (list of (T_i, F), the
    estimator's input kind) -> y (list of (T_i, K), NaN rows skipped); see the module docstring."""
    from .base import as_sequences

    Xs, ys = as_sequences(X, y, where="fine_tune")
    F, K = est.W0_.shape[1], est.W2_.shape[-1]
    for i, (x, t) in enumerate(zip(Xs, ys)):
        if x.shape[1] != F or t.shape[1] != K:
            raise AvstimError(f"fine_tune: utterance {i} has {x.shape[1]} inputs / {t.shape[1]} targets; the stored "
                              f"model takes {F} / gives {K}")
    rng = np.random.default_rng(seed)
    n = len(Xs)
    n_val = 0 if n < 4 else max(1, int(round(n * val_fraction)))
    perm = rng.permutation(n)
    va, tr = sorted(perm[:n_val]), sorted(perm[n_val:])
    offs = np.asarray(est.offsets_)

    def rows(ids):
        Z = est._standardise([Xs[i] for i in ids])
        idx = context_index([Xs[i].shape[0] for i in ids], offs)
        Y = np.concatenate([ys[i] for i in ids])
        ok = np.all(np.isfinite(Y), axis=1)
        return Z, idx[ok], Y[ok].astype(np.float32)

    Ztr, Itr, Ytr = rows(tr)
    if Itr.shape[0] < 10:
        raise AvstimError(f"fine_tune: {Itr.shape[0]} training frames with finite targets; pass more utterances")
    val = rows(va) if n_val else None
    var = np.float32(max(float(Ytr.var(axis=0).sum()), 1e-12))
    out = copy.deepcopy(est)
    best_epochs = []
    for s in range(est.W0_.shape[0]):
        start = [np.asarray(getattr(est, nm)[s], np.float32) for nm in _W]
        params, epoch = _adam(start, Ztr, Itr, Ytr, var, val, learning_rate, max_epochs, patience, pull, batch_size,
                              np.random.default_rng(seed + 1 + s))
        for nm, p in zip(_W, params):
            getattr(out, nm)[s] = p
        best_epochs.append(epoch)
    out.adapt_epochs_ = best_epochs
    log.info("fine_tune: %d training / %d validation utterances, best epochs %s (0 = stored weights)", len(tr),
             n_val, best_epochs)
    return out


def _val_error(params, val, var) -> float:
    Z, idx, Y = val
    pred = np.concatenate([forward(Z, idx[s: s + 4096], *params)[-1] for s in range(0, idx.shape[0], 4096)])
    return float(((pred - Y) ** 2).mean(axis=0).sum() / var)


def _adam(start, Z, idx, Y, var, val, lr, max_epochs, patience, pull, bs, rng):
    """Adam from ``start`` with the pull towards it; returns (best params, best epoch (0: start))."""
    params = [p.copy() for p in start]
    m = [np.zeros_like(p) for p in params]
    v = [np.zeros_like(p) for p in params]
    f32, step = np.float32, 0
    best = (_val_error(params, val, var) if val else np.inf, [p.copy() for p in params], 0)
    for epoch in range(1, int(max_epochs) + 1):
        order = rng.permutation(idx.shape[0])
        for s in range(0, order.size, bs):
            rws = order[s: s + bs]
            _, grads = objective(params, Z, idx[rws], Y[rws], var, f32(0.0))
            step += 1
            a = lr * np.sqrt(1 - 0.999 ** step) / (1 - 0.9 ** step)
            for j, g in enumerate(grads):
                if j % 2 == 0:  # weights: pulled towards the stored ones
                    g = g + f32(pull) * (params[j] - start[j])
                m[j] = 0.9 * m[j] + 0.1 * g
                v[j] = 0.999 * v[j] + 0.001 * g * g
                params[j] -= f32(a) * m[j] / (np.sqrt(v[j]) + f32(1e-8))
        if not val:
            best = (np.inf, [p.copy() for p in params], epoch)
            continue
        err = _val_error(params, val, var)
        if err < best[0]:
            best = (err, [p.copy() for p in params], epoch)
        elif epoch - best[2] >= patience:
            break
    return best[1], best[2]
