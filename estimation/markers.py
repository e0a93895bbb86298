"""Measured motion -> :class:`~estimation.track.FaceTrack`: the one reader of motion files.

Two kinds of file are motion (:data:`MOTION_FILE`, :func:`motion_file_kind`):

* a FaceTrack ``.npz`` (``avstim estimate run``; it has ``pca_basis``);
* a GRID-style recording ``.npz`` (``../shared/data/grid_s1/<id>.npz``: ``markers`` (T, M, 3) mm in
  the head frame, ``head_pose`` (T, 6), ``marker_names``, ``fps``, and where present ``inner_lips``
  (T, 8, 3) with ``inner_lip_names``).  :func:`track_from_recording` makes a track of it: the
  invalid (NaN) frames of each marker coordinate and pose component are interpolated linearly
  between the valid ones (held before the first and after the last), the markers (inner lips
  too, by name) are projected on the shipped face PCA and closure mode with the vertical inner
  gap kept as measured (:func:`estimation.closure.project_markers`), and the head pose is the
  recorded one (relative to the recording's reference pose, as the farm's ``head = "measured"``).

:func:`load_motion` reads either kind and, given an output rate other than the file's, resamples
it (:meth:`FaceTrack.resampled`, PCHIP): ``avstim render --track``, the farm's ``motion =
"measured"`` and ``avstim estimate run --markers`` all go through it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from render.errors import AvstimError

from .cliargs import fps_fraction, fps_text
from .track import FaceTrack

log = logging.getLogger(__name__)

MOTION_FILE = "a FaceTrack .npz (with pca_basis) or a GRID motion .npz (markers, head_pose, marker_names, fps)"
RECORDING_FIELDS = ("markers", "head_pose", "marker_names", "fps")


def motion_file_kind(path) -> str:
    """``"facetrack"`` or ``"grid"`` for a motion file (:data:`MOTION_FILE`); ValueError saying what
    the file is otherwise."""
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise ValueError(f"not a NumPy .npz archive: {exc.__class__.__name__}") from None
    if not hasattr(z, "files"):
        raise ValueError("a single array (.npy)")
    with z:
        files = set(z.files)
    if "pca_basis" in files:
        return "facetrack"
    if set(RECORDING_FIELDS) <= files:
        return "grid"
    raise ValueError(f"it holds {', '.join(sorted(files)) or 'no arrays'}")


def interpolate_gaps(a: np.ndarray, where: str = "the measured track") -> np.ndarray:
    """(T, C) with each column's NaN/inf rows filled linearly from its valid rows (held at the ends)."""
    a = np.array(a, dtype=np.float64)
    if a.ndim != 2:
        raise AvstimError(f"interpolate_gaps: rows have shape {a.shape}; expected (T, C)")
    t = np.arange(len(a))
    for j in range(a.shape[1]):
        ok = np.isfinite(a[:, j])
        if not ok.any():
            raise AvstimError(f"{where} has no valid frame; pick another utterance")
        if not ok.all():
            a[:, j] = np.interp(t, t[ok], a[ok, j])
    return a


def _read_recording(path: Path) -> tuple[np.ndarray, tuple, np.ndarray, float]:
    """markers (T, M [+ 8], 3), their names, head pose (T, 6), fps of a GRID-style recording."""
    with np.load(path, allow_pickle=False) as z:
        markers = np.asarray(z["markers"], dtype=np.float64)
        pose = np.asarray(z["head_pose"], dtype=np.float64)
        names = tuple(str(n) for n in z["marker_names"].tolist())
        rate = float(z["fps"])
        if "inner_lips" in z.files and "inner_lip_names" in z.files:  # markers + inner lips, by name
            markers = np.concatenate([markers, np.asarray(z["inner_lips"], dtype=np.float64)], axis=1)
            names = names + tuple(str(n) for n in z["inner_lip_names"].tolist())
    if markers.ndim != 3 or markers.shape[1:] != (len(names), 3) or markers.shape[0] < 1:
        raise AvstimError(f"{path}: field 'markers' has shape {markers.shape}; expected (T, {len(names)}, 3) to match "
                          "'marker_names' (and 'inner_lips' / 'inner_lip_names')")
    if pose.shape != (markers.shape[0], 6):
        raise AvstimError(f"{path}: field 'head_pose' has shape {pose.shape}; expected ({markers.shape[0]}, 6)")
    if not (np.isfinite(rate) and rate > 0):
        raise AvstimError(f"{path}: field 'fps' is {rate!r}; store the motion's frame rate in Hz")
    return markers, names, pose, rate


def track_from_recording(path, *, models_dir=None) -> FaceTrack:
    """A FaceTrack at the recording's own rate from a GRID-style recording ``.npz`` (module docstring)."""
    from .closure import project_markers, track_basis
    from .models import load_closure_model, load_pca, pca_rest

    path = Path(path)
    markers, names, pose, rate = _read_recording(path)
    T = markers.shape[0]
    n_bad = int(np.count_nonzero(~np.isfinite(markers).all(axis=(1, 2))))
    markers = interpolate_gaps(markers.reshape(T, -1), f"{path}: field 'markers'").reshape(markers.shape)
    pose = interpolate_gaps(pose, f"{path}: field 'head_pose'")
    if n_bad:
        log.info("%s: %d of %d frames without valid markers interpolated", path, n_bad, T)
    pca = load_pca(models_dir=models_dir)
    closure = load_closure_model(models_dir=models_dir, pca=pca)
    mean, basis = track_basis(pca, closure)
    return FaceTrack(fps=rate, face_pcs=project_markers(pca, markers, names, closure), head_pose=pose,
                     pca_mean=mean, pca_basis=basis, marker_names=tuple(pca.meta.get("marker_names", names)),
                     source=f"measured: {path}", rest=pca_rest(pca))


def load_motion(path, *, fps: float | None = None, where: str | None = None) -> FaceTrack:
    """The FaceTrack of a motion file (:data:`MOTION_FILE`), resampled to ``fps`` when that is given
    and not the file's rate (with a log line saying so).  ``where`` names the file in errors
    (default: its path)."""
    path = Path(path)
    try:
        kind = motion_file_kind(path)
    except ValueError as exc:
        raise AvstimError(f"{path}: {where or 'the motion file'} is not a track file ({exc}); pass {MOTION_FILE}, "
                          "e.g. a ../shared/data/grid_s1/<id>.npz") from None
    track = FaceTrack.load(path) if kind == "facetrack" else track_from_recording(path)
    if fps is not None and fps_fraction(fps) != fps_fraction(track.fps):
        log.info("%s: motion at %s fps resampled to %s fps (pchip, docs/formats.md 'Frame rates')", path,
                    fps_text(track.fps), fps_text(fps))
        track = track.resampled(fps)
    return track
