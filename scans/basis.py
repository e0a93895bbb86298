"""Deformation basis from a set of postures (Kuratate et al. 1998) and a marker map.

Kuratate, Yehia & Vatikiotis-Bateson (1998), "Kinematics-based synthesis of realistic
talking faces", AVSP'98: a generic mesh fitted to scans of several postures; PCA of the
postures gives the deformation modes; a linear map takes measured marker positions to
mode weights.

Here the postures are offsets from the neutral in the template's topology (registered
scans, or expression targets such as the MakeHuman Face Units).  Modes are the principal
directions of the offsets about the neutral (no mean removal: weight 0 = neutral), K
chosen by explained variance.  The marker map is a ridge regression from marker offsets
to mode weights, fitted on random sparse blends of the postures.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError
from scans.facemodel import FaceModel

log = logging.getLogger(__name__)


def deformation_modes(offsets: np.ndarray, *, variance: float = 0.99, max_modes: int = 32):
    """PCA of posture offsets.

    offsets : (P, N, 3) float  -> modes (K, N, 3), singular values (K,), explained ratio (K,)
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    if offsets.ndim != 3 or offsets.shape[2] != 3 or offsets.shape[0] < 1:
        raise AvstimError(f"posture offsets have shape {offsets.shape}; expected (P, N, 3) with P >= 1")
    X = offsets.reshape(len(offsets), -1)
    _, sv, vt = np.linalg.svd(X, full_matrices=False)
    ratio = sv ** 2 / max((sv ** 2).sum(), 1e-30)
    K = int(min(max_modes, np.searchsorted(np.cumsum(ratio), variance) + 1, len(sv)))
    return vt[:K].reshape(K, -1, 3), sv[:K], ratio[:K]


def build_face_model(template, marker_vertex: dict[str, int], postures: dict[str, np.ndarray], *,
                     variance: float = 0.99, alpha: float = 1e-2, n_samples: int = 4000,
                     min_marker_mm: float = 1.0, seed: int = 0, provenance: dict | None = None) -> FaceModel:
    """Face model from a template, named marker vertices and posture offsets (N, 3) mm.

    Postures that move no marker by ``min_marker_mm`` (eyes, brows, tongue) are left out:
    markers cannot drive them.
    """
    names = list(marker_vertex)
    mv = np.array([marker_vertex[n] for n in names])
    keep = {k: v for k, v in postures.items() if np.linalg.norm(v[mv], axis=1).max() >= min_marker_mm}
    if not keep:
        raise AvstimError("no posture moves any marker by >= 1 mm; check the landmark file's vertex indices")
    P = np.stack(list(keep.values()))
    modes, sv, ratio = deformation_modes(P, variance=variance)
    K = len(modes)
    # random sparse blends of the postures (each active with prob. 0.2, weight in [0, 1])
    rng = np.random.default_rng(seed)
    W = rng.uniform(0, 1, (n_samples, len(P))) * (rng.uniform(0, 1, (n_samples, len(P))) < 0.2)
    W[: len(P)] = np.eye(len(P))
    flatP = P.reshape(len(P), -1)
    mode_w = (W @ flatP) @ modes.reshape(K, -1).T  # (S, K)
    markers = (W @ P[:, mv].reshape(len(P), -1))  # (S, 3M)
    Xc = markers - markers.mean(0)
    Yc = mode_w - mode_w.mean(0)
    scale = alpha * np.trace(Xc.T @ Xc) / Xc.shape[1]
    A = np.linalg.solve(Xc.T @ Xc + scale * np.eye(Xc.shape[1]), Xc.T @ Yc).T  # (K, 3M)
    b = mode_w.mean(0) - A @ markers.mean(0)
    resid = np.sqrt(((markers @ A.T + b - mode_w) ** 2).mean())
    log.info("face model: %d postures -> %d modes (%.1f%% variance), marker-map rms residual %.3g",
             len(P), K, 100 * ratio.sum(), resid)
    limit = 1.2 * np.abs(mode_w).max(0)
    prov = dict(provenance or {})
    prov.update({"postures": list(keep), "n_modes": K, "explained_variance": float(ratio.sum()),
                 "marker_map_alpha": alpha, "marker_map_rms": float(resid)})
    return FaceModel(vertices=template.vertices, faces=template.faces, face_part=template.face_part,
                     part_names=template.part_names, modes=modes, marker_vertex=mv, marker_names=names,
                     marker_map=A, marker_map_bias=b, weight_limit=limit, provenance=prov)
