"""The paper's F0 - head-motion analysis (Kuratate et al., section 3).

"F0 and the rigid body components of the head motion were correlated sample by sample
for each sentence ... Correlations were r = 0.83 on average, though the correlations
for pitch rotation and lateral translation were consistently higher."

:func:`f0_head_correlation` does this per sentence on the frames that are voiced (F0 > 0)
and valid: Pearson r of F0 with each of the 6 pose components, and the multiple
correlation R of F0 with all six together (least squares of F0 on the pose + intercept;
the paper does not say which it averaged, so both are given).  With few voiced frames
per sentence R is biased upward, so the adjusted value
``R_adj^2 = 1 - (1 - R^2) (n - 1) / (n - p - 1)`` (p = 6) is reported as well.
"""

from __future__ import annotations

import numpy as np

from render.errors import AvstimError

POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


def _r(a, b) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = np.sqrt((a @ a) * (b @ b))
    return float(a @ b / den) if den > 0 else float("nan")


def sentence_f0_head_correlation(f0: np.ndarray, pose: np.ndarray, valid: np.ndarray | None = None, *,
                                 min_frames: int = 10) -> dict | None:
    """One sentence: f0 (T,) Hz (0 = unvoiced), pose (T, 6), valid (T,) bool.

    Returns ``{"n_frames", "r": [6], "multiple_r", "multiple_r_adj"}`` or None when fewer
    than ``min_frames`` frames are voiced and valid.
    """
    f0 = np.asarray(f0, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    T = f0.shape[0]
    if f0.ndim != 1 or pose.shape != (T, 6):
        raise AvstimError(f"f0_head_correlation: f0 has shape {f0.shape}, pose {pose.shape}; expected (T,) and (T, 6)")
    v = np.ones(T, bool) if valid is None else np.asarray(valid, bool)
    if v.shape != (T,):
        raise AvstimError(f"f0_head_correlation: valid has shape {v.shape}; expected ({T},)")
    sel = v & (f0 > 0) & np.all(np.isfinite(pose), axis=1) & np.isfinite(f0)
    n = int(sel.sum())
    if n < max(min_frames, 8):
        return None
    y, P = f0[sel], pose[sel]
    r = [_r(y, P[:, k]) for k in range(6)]
    D = np.hstack([P - P.mean(axis=0), np.ones((n, 1))])
    coef, *_ = np.linalg.lstsq(D, y, rcond=None)
    fit = D @ coef
    ss_res, ss_tot = float(np.sum((y - fit) ** 2)), float(np.sum((y - y.mean()) ** 2))
    r2 = 1 - ss_res / ss_tot if ss_tot > 0 else float("nan")
    r2_adj = 1 - (1 - r2) * (n - 1) / (n - 6 - 1)
    return {"n_frames": n, "r": r, "multiple_r": float(np.sqrt(max(r2, 0.0))),
            "multiple_r_adj": float(np.sqrt(max(r2_adj, 0.0)))}


def f0_head_correlation(sentences, *, min_frames: int = 10) -> dict:
    """Per-sentence F0-head correlations summarised over sentences.

    sentences : iterable of (f0 (T,), pose (T, 6), valid (T,) or None)

    Returns ``{"n_sentences", "components", "mean_r" [6], "median_r" [6], "mean_abs_r" [6],
    "sd_r" [6], "multiple_r_mean", "multiple_r_median", "multiple_r_adj_mean",
    "per_sentence": [...]}``; sentences with fewer than ``min_frames`` voiced valid
    frames are skipped.
    """
    per = []
    for f0, pose, valid in sentences:
        s = sentence_f0_head_correlation(f0, pose, valid, min_frames=min_frames)
        if s is not None:
            per.append(s)
    out = {"n_sentences": len(per), "components": list(POSE_NAMES)}
    if not per:
        nan6 = [float("nan")] * 6
        return {**out, "mean_r": nan6, "median_r": nan6, "mean_abs_r": nan6, "sd_r": nan6,
                "multiple_r_mean": float("nan"), "multiple_r_median": float("nan"),
                "multiple_r_adj_mean": float("nan"), "per_sentence": []}
    R = np.array([s["r"] for s in per])
    mr = np.array([s["multiple_r"] for s in per])
    return {**out,
            "mean_r": np.nanmean(R, axis=0).tolist(), "median_r": np.nanmedian(R, axis=0).tolist(),
            "mean_abs_r": np.nanmean(np.abs(R), axis=0).tolist(), "sd_r": np.nanstd(R, axis=0).tolist(),
            "multiple_r_mean": float(mr.mean()), "multiple_r_median": float(np.median(mr)),
            "multiple_r_adj_mean": float(np.mean([s["multiple_r_adj"] for s in per])),
            "per_sentence": per}
