"""Fig. 2-style plots: measured vs estimated face PCs with the reset instants marked.

Needs matplotlib (not a project dependency): :func:`plot_runs` raises
:class:`AvstimError` with the install hint when it is missing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from render.atomic import atomic_path

from ..plots import require_matplotlib  # noqa: F401  (re-exported: estimation.emg.cli uses it)


def plot_runs(runs: dict, out_dir: Path, *, fps: float, n_pcs: int = 3) -> list[Path]:
    """``runs[uid][(method, threshold)] = (measured (T, K), estimate (T, K), resets)`` -> PNGs.

    One figure per utterance and method: rows = the first ``n_pcs`` PCs, columns = the
    thresholds (none, 2, 5, 15 mm order as given); written as ``emg_<uid>_<method>.png``.
    """
    plt = require_matplotlib()
    out_dir.mkdir(parents=True, exist_ok=True)
    order = {"none": -1.0}
    paths = []
    for uid, by in runs.items():
        methods = list(dict.fromkeys(m for m, _ in by))
        for m in methods:
            thrs = sorted((t for mm, t in by if mm == m), key=lambda t: order.get(t, float(t) if t != "none" else -1))
            fig, axes = plt.subplots(n_pcs, len(thrs), figsize=(3.0 * len(thrs), 1.7 * n_pcs), squeeze=False,
                                     sharex=True)
            for j, thr in enumerate(thrs):
                y, yh, rs = by[(m, thr)]
                t = np.arange(y.shape[0]) / fps
                for k in range(n_pcs):
                    ax = axes[k, j]
                    ax.plot(t, y[:, k], "k-", lw=1)
                    ax.plot(t, yh[:, k], "r-", lw=1)
                    for r in rs:
                        ax.axvline(r / fps, color="b", lw=0.6, alpha=0.6)
                    if k == 0:
                        ax.set_title(f"threshold {thr}{'' if thr == 'none' else ' mm'}: {len(rs)} resets", fontsize=8)
                    if j == 0:
                        ax.set_ylabel(f"PC{k + 1} (mm)", fontsize=8)
            for ax in axes[-1]:
                ax.set_xlabel("time (s)", fontsize=8)
            fig.suptitle(f"{uid}, {m}: measured (black), estimated (red), resets (blue)", fontsize=9)
            fig.tight_layout()
            path = out_dir / f"emg_{uid}_{m}.png"
            try:
                with atomic_path(path) as tmp:
                    fig.savefig(tmp, dpi=90, format="png")
            finally:
                plt.close(fig)
            paths.append(path)
    return paths
