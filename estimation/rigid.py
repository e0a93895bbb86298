"""6-DOF rigid head pose from raw head markers (Kabsch).

When a recording gives head markers (e.g. OPTOTRAK markers on a head band or on the
forehead / nose bridge) instead of poses, each frame's rigid motion relative to a
reference marker configuration is the least-squares rotation + translation
(Kabsch 1976, "A solution for the best rotation to relate two sets of vectors",
Acta Cryst. A32; solved here by ``scipy.spatial.transform.Rotation.align_vectors``)::

    p_frame ~ R @ p_ref + t

returned in the GRID convention of :mod:`estimation.track`: ``rx, ry, rz`` (deg) with
``R = Rotation.from_euler('xyz', [rx, ry, rz], degrees=True)`` (rotation about the
head-frame origin) and ``tx, ty, tz`` (mm) = ``t``, the displacement of the reference
origin.  Frames with fewer than 3 finite markers get NaN (masked downstream).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from render.errors import AvstimError


def rigid_pose(markers: np.ndarray, reference: np.ndarray | None = None, *,
               weights: np.ndarray | None = None) -> np.ndarray:
    """Per-frame rigid pose of head markers.

    Parameters
    ----------
    markers : (T, M, 3) mm, head markers per frame (NaN = missing), M >= 3
    reference : (M, 3) mm reference configuration; default: the first frame whose
        markers are all finite (so its pose is zero)
    weights : (M,) non-negative marker weights (default 1)

    Returns
    -------
    pose : (T, 6) rx, ry, rz (deg), tx, ty, tz (mm); NaN rows where < 3 markers are finite.
    """
    X = np.asarray(markers, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3 or X.shape[1] < 3:
        raise AvstimError(f"rigid_pose: markers have shape {X.shape}; expected (T, M, 3) with M >= 3 head markers")
    T, M, _ = X.shape
    ok = np.all(np.isfinite(X), axis=2)  # (T, M)
    if reference is None:
        full = np.nonzero(ok.all(axis=1))[0]
        if full.size == 0:
            raise AvstimError("rigid_pose: no frame has all head markers finite; pass reference= explicitly")
        reference = X[full[0]]
    ref = np.asarray(reference, dtype=np.float64)
    if ref.shape != (M, 3) or not np.all(np.isfinite(ref)):
        raise AvstimError(f"rigid_pose: reference has shape {ref.shape}; expected finite ({M}, 3)")
    w = np.ones(M) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (M,) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise AvstimError(f"rigid_pose: weights have shape {w.shape}; expected ({M},) finite, >= 0")
    out = np.full((T, 6), np.nan)
    for i in range(T):
        sel = ok[i] & (w > 0)
        if sel.sum() < 3:
            continue
        wi = w[sel] / w[sel].sum()
        P, Q = X[i, sel], ref[sel]
        pc, qc = wi @ P, wi @ Q
        rot, _ = Rotation.align_vectors(P - pc, Q - qc, weights=wi)
        out[i, :3] = rot.as_euler("xyz", degrees=True)
        out[i, 3:] = pc - rot.apply(qc)
    return out
