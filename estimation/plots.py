"""Figures of measured vs estimated components over time (like the paper's Figs. 2-3).

Needs matplotlib (optional: ``pip install matplotlib``, the ``plots`` extra); without
it :func:`require_matplotlib` raises :class:`AvstimError` naming the fix.  Per utterance
two PNGs are written: ``<id>_face.png`` (audio log RMS, then the first three face PCs,
measured in black and every face method's estimate, with r per panel) and
``<id>_head.png`` (F0, then the six head-pose components, measured vs each head
method).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from render.atomic import atomic_path
from render.errors import AvstimError

POSE_LABELS = ("rx (deg)", "ry (deg)", "rz (deg)", "tx (mm)", "ty (mm)", "tz (mm)")


def have_matplotlib() -> bool:
    """Whether a real matplotlib is importable.  colour-science puts a ``MagicMock`` in
    ``sys.modules["matplotlib"]`` when matplotlib is missing, so a bare ``import`` succeeds
    after ``import colour``; a real package has a ``__file__``."""
    try:
        import matplotlib
    except ImportError:
        return False
    return getattr(matplotlib, "__file__", None) is not None


def require_matplotlib():
    """The pyplot module with the non-interactive Agg backend, or AvstimError."""
    try:
        if not have_matplotlib():
            raise ImportError("matplotlib")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise AvstimError("--plots needs matplotlib, which is not installed; install it with "
                          "'pip install matplotlib' (or the avstim 'plots' extra), or drop --plots") from None
    return plt


def _r(a, b) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 2:
        return float("nan")
    a, b = a[ok] - a[ok].mean(), b[ok] - b[ok].mean()
    den = np.sqrt((a @ a) * (b @ b))
    return float(a @ b / den) if den > 0 else float("nan")


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    return path


def plot_utterance(out_dir, u, measured_pcs: np.ndarray, pred: dict, *, fps: float,
                   n_pcs: int = 3) -> list[Path]:
    """Write ``<id>_face.png`` and ``<id>_head.png`` for utterance ``u`` into ``out_dir``.

    u : :class:`estimation.train.Utterance`; measured_pcs : (T, K) (NaN = invalid);
    pred : ``{"face": {method: (T, K)}, "head": {method: (T, 6)}}``.
    """
    plt = require_matplotlib()
    out_dir = Path(out_dir)
    T = measured_pcs.shape[0]
    t = np.arange(T) / fps
    v = u.valid
    paths = []
    n = min(n_pcs, measured_pcs.shape[1])
    fig, axes = plt.subplots(n + 1, 1, figsize=(8, 1.8 * (n + 1)), sharex=True)
    axes[0].plot(t, u.features[:, -1], color="0.3")
    axes[0].set_ylabel("log RMS")
    axes[0].set_title(f"{u.id}: face components, measured (black) vs estimated")
    for k in range(n):
        ax = axes[k + 1]
        meas = np.where(v, measured_pcs[:, k], np.nan)
        ax.plot(t, meas - np.nanmean(meas), color="k", lw=2, label="measured")
        txt = []
        for m, p in pred["face"].items():
            est = np.where(v, p[:, k], np.nan)
            ax.plot(t, est - np.nanmean(est), lw=1, label=m)
            txt.append(f"{m} r={_r(meas, est):.2f}")
        ax.set_ylabel(f"PC{k + 1} (mm)")
        ax.text(0.01, 0.95, "  ".join(txt), transform=ax.transAxes, fontsize=7, va="top")
    axes[0].legend(*axes[1].get_legend_handles_labels(), fontsize=7, loc="upper right", ncol=3)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / f"{u.id}_face.png"))
    plt.close(fig)

    fig, axes = plt.subplots(7, 1, figsize=(8, 12), sharex=True)
    f0 = np.where(u.f0 > 0, u.f0, np.nan)
    axes[0].plot(t, f0, "k.", ms=3)
    axes[0].set_ylabel("F0 (Hz)")
    axes[0].set_title(f"{u.id}: head pose, measured (black) vs estimated from F0 + RMS")
    for k in range(6):
        ax = axes[k + 1]
        meas = np.where(v, u.head_pose[:, k], np.nan)
        ax.plot(t, meas - np.nanmean(meas), color="k", lw=2, label="measured")
        txt = []
        for m, p in pred["head"].items():
            est = np.where(v, p[:, k], np.nan)
            ax.plot(t, est - np.nanmean(est), lw=1, label=m)
            txt.append(f"{m} r={_r(meas, est):.2f}")
        ax.set_ylabel(POSE_LABELS[k])
        ax.text(0.01, 0.95, "  ".join(txt), transform=ax.transAxes, fontsize=7, va="top")
    axes[0].legend(*axes[1].get_legend_handles_labels(), fontsize=7, loc="upper right", ncol=2)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / f"{u.id}_head.png"))
    plt.close(fig)
    return paths
