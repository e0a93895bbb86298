"""Retargeting of marker motion between marker layouts / faces.

Marker motion is carried as offsets from each face's own neutral (so identity never
leaks from one face into the other), rotated by the rigid alignment of the two neutral
marker sets (Procrustes on the markers both layouts share) and scaled by relative face
size (RMS distance of the shared neutral markers from their centroid), as in expression
cloning's offset transfer (Noh & Neumann 2001, "Expression cloning", SIGGRAPH: motion
vectors rotated and scaled into the target's local frame; here one global frame).
Destination markers with no namesake in the source layout get the offsets of the
nearest source markers (inverse-distance weights on the aligned neutrals).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from render.errors import AvstimError
from scans.align import procrustes


def face_size(points: np.ndarray) -> float:
    """RMS distance of (M, 3) points from their centroid, mm."""
    p = np.asarray(points, np.float64)
    return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))


def retarget_offsets(src_offsets, src_neutral, src_names, dst_neutral, dst_names, *, name_map=None, k: int = 3):
    """Marker offsets (T, M_src, 3) of a source speaker -> (T, M_dst, 3) offsets for a
    destination face whose neutral markers are dst_neutral (M_dst, 3).  Both in the same
    axis convention (convert GRID data with scans.facemodel.grid_to_model first).

    name_map : optional {dst_name: src_name} for layouts that name markers differently.
    """
    O = np.asarray(src_offsets, np.float64)
    S = np.asarray(src_neutral, np.float64)
    Dn = np.asarray(dst_neutral, np.float64)
    src_names, dst_names = list(src_names), list(dst_names)
    if O.ndim != 3 or O.shape[1:] != (len(src_names), 3) or S.shape != (len(src_names), 3):
        raise AvstimError(f"retarget: source offsets {O.shape} / neutral {S.shape}; expected (T, {len(src_names)}, 3)"
                          f" / ({len(src_names)}, 3)")
    if Dn.shape != (len(dst_names), 3):
        raise AvstimError(f"retarget: destination neutral {Dn.shape}; expected ({len(dst_names)}, 3)")
    name_map = dict(name_map or {})
    src_of = {d: name_map.get(d, d) for d in dst_names}
    shared = [d for d in dst_names if src_of[d] in src_names]
    if len(shared) < 3:
        raise AvstimError(f"retarget: the layouts share {len(shared)} marker names ({shared}); at least 3 are "
                          "needed to align them — pass name_map={dst_name: src_name}")
    si = np.array([src_names.index(src_of[d]) for d in shared])
    di = np.array([dst_names.index(d) for d in shared])
    T = procrustes(S[si], Dn[di], scale=False)
    scale = face_size(Dn[di]) / max(face_size(S[si]), 1e-9)
    moved = scale * O @ T.R.T  # (T, M_src, 3) in the destination frame
    out = np.zeros((len(O), len(dst_names), 3))
    out[:, di] = moved[:, si]
    rest = np.setdiff1d(np.arange(len(dst_names)), di)
    if len(rest):
        Sa = T.apply(S)
        d, nn = cKDTree(Sa).query(Dn[rest], k=min(k, len(S)))
        d, nn = np.atleast_2d(d), np.atleast_2d(nn)
        w = 1.0 / np.maximum(d, 1e-6) ** 2
        w /= w.sum(1, keepdims=True)
        out[:, rest] = np.einsum("rk,trkc->trc", w, moved[:, nn])
    return out


def retarget_to_face(src_markers, src_neutral, src_names, face, *, name_map=None) -> np.ndarray:
    """(T, K) mode weights of FaceModel ``face`` from source marker positions (T, M_src, 3)."""
    P = np.asarray(src_markers, np.float64)
    off = retarget_offsets(P - np.asarray(src_neutral, np.float64)[None], src_neutral, src_names,
                           face.marker_positions(), face.marker_names, name_map=name_map)
    return face.weights_from_marker_offsets(off)
