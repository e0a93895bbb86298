"""Face track: the seam between ``estimation`` and ``render``.

A face track is what the renderer needs to animate a face model for one stimulus:
per-frame face principal components, per-frame 6-DOF head poses, the frame rate, and
the face PCA model (mean + basis over the *speaker's* marker layout) the components
refer to.  It is stored as an ``.npz`` file (no pickled objects); see
``docs/formats.md``.

Conventions (those of ``../shared/data/grid_s1``):

* markers: (M, 3) mm in the head frame, +x subject's right, +y up, +z toward camera;
* head pose: rx, ry, rz (deg, ``Rotation.from_euler('xyz', ...)``), tx, ty, tz (mm),
  relative to the reference pose; rotation centre is the head-frame origin.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.atomic import check_format, load_npz, save_npz
from render.errors import AvstimError

from .cliargs import fps_fraction, fps_text

TRACK_FORMAT = "avstim-track/1"
HEAD_POSE_NAMES = ("rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm")
EYE_STATE_NAMES = ("blink_l", "blink_r", "gaze_yaw_deg", "gaze_pitch_deg")  # = estimation.eyes.EYE_STATE_NAMES


@dataclass
class FaceTrack:
    """Per-frame face components + head poses.

    Attributes
    ----------
    fps : float
        Frame rate; frame ``i`` shows time ``i / fps``.
    face_pcs : (T, K) float
        Face principal components per frame.
    head_pose : (T, 6) float
        rx, ry, rz (deg), tx, ty, tz (mm) per frame.
    pca_mean : (M, 3) float
        Mean marker positions (mm) of the PCA model.
    pca_basis : (K, M, 3) float
        PCA basis: markers = pca_mean + sum_k face_pcs[:, k] * pca_basis[k].
    marker_names : (M,) str
    source : str
        Free-text provenance (method names, input file).
    rest : (M, 3) float or None
        The speaker's lips-closed posture in the PCA's frame (from the models' training
        data, :func:`estimation.train.rest_shape`); retargeting measures marker offsets
        from it.  None: offsets are taken from ``pca_mean``.
    eye_state : (T, 4) float or None
        :data:`EYE_STATE_NAMES` per frame (:mod:`estimation.eyes`); its model, seed and events
        are in ``meta["eyes"]``.  None: eyes open, looking ahead (:meth:`eyes`).
    """

    fps: float
    face_pcs: np.ndarray
    head_pose: np.ndarray
    pca_mean: np.ndarray
    pca_basis: np.ndarray
    marker_names: tuple[str, ...]
    source: str = ""
    meta: dict = field(default_factory=dict)
    rest: np.ndarray | None = None
    eye_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.face_pcs = np.asarray(self.face_pcs, dtype=np.float64)
        self.head_pose = np.asarray(self.head_pose, dtype=np.float64)
        self.pca_mean = np.asarray(self.pca_mean, dtype=np.float64)
        self.pca_basis = np.asarray(self.pca_basis, dtype=np.float64)
        self.marker_names = tuple(str(n) for n in self.marker_names)
        if self.rest is not None:
            self.rest = np.asarray(self.rest, dtype=np.float64)
        if self.eye_state is not None:
            self.eye_state = np.asarray(self.eye_state, dtype=np.float64)
        self.validate()

    @property
    def n_frames(self) -> int:
        return int(self.face_pcs.shape[0])

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    def validate(self, where: str = "face track") -> None:
        """Check shapes and finiteness; raise :class:`AvstimError` naming the field."""
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise AvstimError(f"{where}: field 'fps' is {self.fps!r}; it must be a positive number")
        if self.face_pcs.ndim != 2 or self.face_pcs.shape[0] < 1:
            raise AvstimError(f"{where}: field 'face_pcs' has shape {self.face_pcs.shape}; expected (T, K) with T >= 1")
        T, K = self.face_pcs.shape
        if self.head_pose.shape != (T, 6):
            raise AvstimError(f"{where}: field 'head_pose' has shape {self.head_pose.shape}; "
                              f"expected ({T}, 6) to match face_pcs")
        if self.pca_mean.ndim != 2 or self.pca_mean.shape[1] != 3:
            raise AvstimError(f"{where}: field 'pca_mean' has shape {self.pca_mean.shape}; expected (M, 3)")
        M = self.pca_mean.shape[0]
        if self.pca_basis.shape != (K, M, 3):
            raise AvstimError(f"{where}: field 'pca_basis' has shape {self.pca_basis.shape}; expected ({K}, {M}, 3)")
        if len(self.marker_names) != M:
            raise AvstimError(f"{where}: field 'marker_names' has {len(self.marker_names)} names; expected {M}")
        if self.rest is not None and self.rest.shape != (M, 3):
            raise AvstimError(f"{where}: field 'rest' has shape {self.rest.shape}; expected ({M}, 3) like pca_mean")
        for name in ("face_pcs", "head_pose", "pca_mean", "pca_basis") + (("rest",) if self.rest is not None else ()):
            a = getattr(self, name)
            bad = ~np.isfinite(a)
            if bad.any():
                rows = np.unique(np.nonzero(bad)[0])
                raise AvstimError(
                    f"{where}: field '{name}' holds NaN/inf (first bad row {rows[0]}, {len(rows)} rows); "
                    "interpolate or drop those frames before rendering")
        if self.eye_state is not None:
            from estimation.eyes import check_eye_state

            check_eye_state(self.eye_state, T, where=f"{where}: field 'eye_state'")

    def eyes(self) -> np.ndarray:
        """(T, 4) eye state: ``eye_state``, or zeros (eyes open, looking ahead) for a track without it."""
        return self.eye_state if self.eye_state is not None else np.zeros((self.n_frames, 4))

    @property
    def reference(self) -> np.ndarray:
        """(M, 3) the shape retargeting measures offsets from: ``rest``, else ``pca_mean``."""
        return self.rest if self.rest is not None else self.pca_mean

    def markers(self) -> np.ndarray:
        """Marker positions (T, M, 3) mm reconstructed from the components."""
        return self.pca_mean[None] + np.einsum("tk,kmc->tmc", self.face_pcs, self.pca_basis)

    def resampled(self, fps: float, n_frames: int | None = None) -> "FaceTrack":
        """This track at another frame rate (:func:`resample_frames`: PCHIP on the face PCs, head pose
        and eye state, exact at the instants both rates share); ``n_frames`` default: the same
        duration.  The same track when ``fps`` is its own rate and ``n_frames`` its length."""
        n = int(round(self.n_frames * float(fps) / self.fps)) if n_frames is None else int(n_frames)
        if fps_fraction(fps) == fps_fraction(self.fps) and n == self.n_frames:
            return self
        eyes = None
        if self.eye_state is not None:
            eyes = resample_frames(self.eye_state, self.fps, fps, n)
            eyes[:, :2] = np.clip(eyes[:, :2], 0.0, 1.0)
        return FaceTrack(fps=float(fps), face_pcs=resample_frames(self.face_pcs, self.fps, fps, n),
                         head_pose=resample_frames(self.head_pose, self.fps, fps, n), pca_mean=self.pca_mean,
                         pca_basis=self.pca_basis, marker_names=self.marker_names,
                         source=f"{self.source}; resampled from {fps_text(self.fps)} to {fps_text(fps)} fps (pchip)",
                         meta=dict(self.meta), rest=self.rest, eye_state=eyes)

    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (temp file + rename) to ``path`` (.npz)."""
        return save_npz(path, {
            "format": np.array(TRACK_FORMAT), "fps": np.float64(self.fps), "fps_rational": np.array(fps_text(self.fps)),
            "face_pcs": self.face_pcs,
            "head_pose": self.head_pose, "head_pose_names": np.array(HEAD_POSE_NAMES), "pca_mean": self.pca_mean,
            "pca_basis": self.pca_basis, "marker_names": np.array(self.marker_names), "source": np.array(self.source)}
            | ({"rest": self.rest} if self.rest is not None else {})
            | ({"eye_state": self.eye_state, "eye_state_names": np.array(EYE_STATE_NAMES),
                "eye_state_meta": np.array(json.dumps(self.meta.get("eyes", {}), sort_keys=True))}
               if self.eye_state is not None else {})
            | ({"voice_meta": np.array(json.dumps(self.meta["voice"], sort_keys=True))}
               if self.meta.get("voice") else {}))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FaceTrack":
        """Read a track file; bad content raises :class:`AvstimError` naming file and field.

        ``format`` must be :data:`TRACK_FORMAT` (a file without the field is an older one and
        is read as it); any other value, another version or a foreign file, is refused."""
        path = Path(path)
        data = load_npz(path, what=".npz track file", fix="make one with 'avstim estimate run'")
        check_format(path, data, TRACK_FORMAT, kind="face track", make="remake the track with 'avstim estimate run'")
        required = ("fps", "face_pcs", "head_pose", "pca_mean", "pca_basis", "marker_names")
        for key in required:
            if key not in data:
                raise AvstimError(f"{path}: track is missing field '{key}'; make it with 'avstim estimate run'")
        eyes, eye_meta = data.get("eye_state"), {}
        if eyes is not None:
            names = (tuple(str(n) for n in data["eye_state_names"].tolist()) if "eye_state_names" in data
                     else EYE_STATE_NAMES)
            if names != EYE_STATE_NAMES:
                raise AvstimError(f"{path}: field 'eye_state_names' is {list(names)}; expected {list(EYE_STATE_NAMES)} "
                                  "(remake the track with 'avstim estimate run')")
            try:
                eye_meta = json.loads(str(data.get("eye_state_meta", "{}")))
            except ValueError:
                raise AvstimError(f"{path}: field 'eye_state_meta' is not JSON; remake the track with "
                                  "'avstim estimate run'") from None
        try:
            return cls(
                fps=_stored_fps(path, data),
                face_pcs=data["face_pcs"],
                head_pose=data["head_pose"],
                pca_mean=data["pca_mean"],
                pca_basis=data["pca_basis"],
                marker_names=tuple(data["marker_names"].tolist()),
                source=str(data.get("source", "")),
                rest=data.get("rest"),
                eye_state=eyes,
                meta=({"eyes": eye_meta} if eyes is not None else {}) | _voice_meta(path, data),
            )
        except AvstimError as exc:
            raise AvstimError(str(exc).replace("face track:", f"{path}:", 1)) from None


def _stored_fps(path: Path, data) -> float:
    """A track file's rate: its exact ``fps_rational`` (``"30000/1001"``) where it has one, else ``fps``."""
    if "fps_rational" not in data:
        return float(data["fps"])
    from .cliargs import parse_fps

    try:
        return float(parse_fps(str(data["fps_rational"]), f"{path}: field 'fps_rational'", warn=False))
    except AvstimError as exc:
        raise AvstimError(f"{exc}; remake the track with 'avstim estimate run'") from None


def resample_frames(a: np.ndarray, fps_in: float, fps_out: float, n_out: int) -> np.ndarray:
    """(T, C) rows at ``fps_in`` (row ``k`` at ``k / fps_in`` s) -> (n_out, C) rows at ``fps_out``.

    Piecewise cubic Hermite interpolation (PCHIP, :class:`scipy.interpolate.PchipInterpolator`) of
    each column: it passes through every input row, does not overshoot (a run of equal rows, e.g.
    lips held closed, stays exactly equal; a value in [0, 1] stays in it), and is C1.  Output rows at
    an instant the input has (``i / fps_out == k / fps_in``, decided on the exact rates of
    :func:`estimation.cliargs.fps_fraction`) are that input row, bit for bit; instants after the last
    input row hold it (at most one input frame at the end of an audio file).
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 1:
        raise AvstimError(f"resample_frames: rows have shape {a.shape}; expected (T, C) with T >= 1")
    if n_out < 1:
        raise AvstimError(f"resample_frames: n_out={n_out}; pass a positive frame count")
    r = fps_fraction(fps_in) / fps_fraction(fps_out)  # input frames per output frame
    num = np.arange(n_out, dtype=np.int64) * r.numerator
    k, rem = num // r.denominator, num % r.denominator
    T = a.shape[0]
    out = np.empty((n_out, a.shape[1]))
    exact = (rem == 0) & (k < T)
    out[exact] = a[k[exact]]
    past = k >= T - 1
    out[past & ~exact] = a[-1]
    inner = ~exact & ~past
    if inner.any():
        from scipy.interpolate import PchipInterpolator

        u = k[inner] + rem[inner] / r.denominator
        out[inner] = PchipInterpolator(np.arange(T, dtype=np.float64), a, axis=0, extrapolate=False)(u)
    return out


def _voice_meta(path: Path, data: dict) -> dict:
    """``{"voice": ...}`` from a track file's ``voice_meta`` (JSON, :func:`estimation.voice.voice_report`), or {}."""
    if "voice_meta" not in data:
        return {}
    try:
        return {"voice": json.loads(str(data["voice_meta"]))}
    except ValueError:
        raise AvstimError(f"{path}: field 'voice_meta' is not JSON; remake the track with "
                          "'avstim estimate run'") from None
