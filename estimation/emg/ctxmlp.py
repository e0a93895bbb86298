"""Beyond the paper: face PCs from a non-causal window of multi-scale EMG envelopes.

Method ``"emg-ctx-mlp"``.  Two parts:

1. **Feed-forward window model** ``z_n = g(EMG window around frame n)``: the
   time-delay network of :class:`estimation.mlp.ContextMLP` (the acoustic
   ``context-mlp`` machinery, reused unchanged) over +-``n_context`` frames of
   per-frame EMG features.  The features (:data:`WINDOW_PREPROCESS`, see
   :func:`estimation.emg.preprocess.emg_features`) are log envelopes at four
   smoothing scales (4, 8, 16, 32 Hz low-pass) sampled at four points per frame
   (-15, -5, +5, +15 ms), each minus its mean over the take (per-channel gain
   normalisation).  Targets: every PC *and* its frame-to-frame change, each divided by
   its training SD (equal weight per PC; the changes are an auxiliary output that is
   not used in estimation).  ``n_seeds`` members averaged.  Augmentation: every
   training utterance is also used time-warped by each factor of ``time_warps``
   (features and PCs resampled together by linear interpolation; a factor s > 1
   slows the utterance down), i.e. the same speech produced slightly slower or faster.
2. **Recurrence with the measured state** (paper §2.1 resets): the estimate is the
   window estimate plus a decaying carry-over of the last state's deviation from it,

       y_n = z_n + a * (y_{n-1} - z_{n-1})          (per PC, 0 <= a < 1)

   i.e. an AR(1) model of the window model's error.  ``a`` (``carry_``) is the lag-1
   regression coefficient of the training residuals y - z.  Started from measured
   frames 0 and 1 (or after a reset, which sets y_{n-1} to the measured value), the
   measured offset is carried forward and decays; without resets and from any start
   the output converges to z, so it stays bounded by the window network's (tanh)
   output range plus the start offset.

Deterministic for a given ``seed`` and thread count.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

from ..mlp import ContextMLP
from .recurrent import RecurrentFaceModel

log = logging.getLogger(__name__)

#: per-frame EMG features of the window model (keyword arguments of ``emg_features``)
WINDOW_PREPROCESS = {"band": [20.0, 450.0], "mains": [50.0, 60.0], "envelope_hz": [4.0, 8.0, 16.0, 32.0],
                     "offsets_ms": [-15.0, -5.0, 5.0, 15.0], "compress": "log", "level": "take"}

_MLP_PARAMS = ("n_context", "n_proj", "n_hidden", "learning_rate", "batch_size", "max_epochs", "patience",
               "weight_decay", "val_fraction", "lr_decay", "n_seeds", "seed")
_MLP_STATE = ContextMLP._state_names


def time_warp(x: np.ndarray, s: float) -> np.ndarray:
    """(T, D) frames -> (floor((T-1) s) + 1, D): the sequence slowed down by ``s`` (linear
    interpolation at frame positions n / s; NaN spreads to the neighbouring samples)."""
    T = x.shape[0]
    tq = np.arange(int(np.floor((T - 1) * float(s) + 1e-9)) + 1) / float(s)
    i = np.arange(T)
    return np.stack([np.interp(tq, i, x[:, k]) for k in range(x.shape[1])], axis=1)


def _delta(y: np.ndarray) -> np.ndarray:
    """(T, K) -> (T, K) frame-to-frame change, NaN at frame 0."""
    d = np.full_like(y, np.nan)
    d[1:] = y[1:] - y[:-1]
    return d


class EMGContextMLP(RecurrentFaceModel):
    """Window network + AR(1) error carry-over (see module docstring).

    Parameters
    ----------
    n_context, n_proj, n_hidden, learning_rate, batch_size, max_epochs, patience,
    weight_decay, val_fraction, lr_decay, n_seeds, seed :
        those of :class:`estimation.mlp.ContextMLP` (the window network).
    velocity_target : also train on the frame-to-frame PC changes (auxiliary outputs).
    time_warps : time-warp factors of the augmented copies of the training utterances (() = none).
    max_carry : upper bound of the fitted carry-over coefficients.
    """

    _state_names = tuple(f"mlp_{n}" for n in _MLP_STATE) + ("t_scale_", "carry_", "n_features_in_", "n_targets_")

    def __init__(self, *, n_context: int = 8, n_proj: int = 24, n_hidden: int = 128, learning_rate: float = 1e-3,
                 batch_size: int = 256, max_epochs: int = 40, patience: int = 6, weight_decay: float = 1e-3,
                 val_fraction: float = 0.1, lr_decay: float = 1.0, n_seeds: int = 3, seed: int = 0,
                 velocity_target: bool = True, time_warps: tuple = (0.9, 1 / 0.9), max_carry: float = 0.95):
        self.n_context = n_context
        self.n_proj = n_proj
        self.n_hidden = n_hidden
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.patience = patience
        self.weight_decay = weight_decay
        self.val_fraction = val_fraction
        self.lr_decay = lr_decay
        self.n_seeds = n_seeds
        self.seed = seed
        self.velocity_target = velocity_target
        self.time_warps = time_warps
        self.max_carry = max_carry

    # -- window network ---------------------------------------------------------------
    def _network(self) -> ContextMLP:
        net = getattr(self, "_net", None)
        if net is None or getattr(self, "_net_of", None) is not self.mlp_W0_:
            net = ContextMLP(**{k: getattr(self, k) for k in _MLP_PARAMS})
            net.set_state({n: getattr(self, f"mlp_{n}") for n in _MLP_STATE})
            self._net, self._net_of = net, self.mlp_W0_
        return net

    def window_estimate(self, E) -> np.ndarray:
        """Feed-forward estimate z (T, K) from EMG window features E (T, F)."""
        self._check_fitted()
        return self._window(self._check_E(E, "window_estimate"))

    def _window(self, E):
        K = int(self.n_targets_)
        return self._network().predict(E)[:, :K] * self.t_scale_[:K]

    # -- recurrence -------------------------------------------------------------------
    def _inputs(self, E):
        z = self._window(E)
        return np.hstack([z, np.vstack([z[:1], z[:-1]])])  # [z_n, z_{n-1}]

    def _step(self, y1, y2, u):
        K = int(self.n_targets_)
        return u[:, :K] + self.carry_ * (y1 - u[:, K:])

    # -- training ---------------------------------------------------------------------
    def fit(self, E, Y) -> "EMGContextMLP":
        """E: (T, F) EMG window features or a list; Y: (T, K) face PCs (NaN = missing) or a list."""
        Es, Ys = self._sequences(E, Y, "fit")
        K = Ys[0].shape[1]
        warps = [float(w) for w in self.time_warps]
        if any(not (0.5 <= w <= 2.0) for w in warps):
            raise AvstimError(f"EMGContextMLP: time_warps={self.time_warps!r}; use factors between 0.5 and 2")
        targets = lambda ys: [np.hstack([y, _delta(y)]) if self.velocity_target else y for y in ys]  # noqa: E731
        T = targets(Ys)
        sd = np.nanstd(np.concatenate(T), axis=0)
        self.t_scale_ = np.where(sd > 1e-12, sd, 1.0)
        Ea, Ta = list(Es), list(T)
        for w in warps:
            Ea += [time_warp(e, w) for e in Es]
            Ta += targets([time_warp(y, w) for y in Ys])
        net = ContextMLP(**{k: getattr(self, k) for k in _MLP_PARAMS}).fit(Ea, [t / self.t_scale_ for t in Ta])
        for n, v in net.state().items():
            setattr(self, f"mlp_{n}", v)
        self.n_features_in_ = Es[0].shape[1]
        self.n_targets_ = K
        self._net, self._net_of = net, self.mlp_W0_
        # AR(1) coefficient of the window model's training error, per PC
        num, den = np.zeros(K), np.zeros(K)
        for e, y in zip(Es, Ys):
            r = y - self._window(e)
            ok = np.isfinite(r[1:]) & np.isfinite(r[:-1])
            num += np.where(ok, r[1:] * r[:-1], 0).sum(axis=0)
            den += np.where(ok, r[:-1] ** 2, 0).sum(axis=0)
        self.carry_ = np.clip(num / np.maximum(den, 1e-12), 0.0, float(self.max_carry))
        log.info("EMGContextMLP: %d utterances (+ %d time-warped copies), carry-over %s", len(Es),
                 len(Ea) - len(Es), np.round(self.carry_, 3).tolist())
        return self
