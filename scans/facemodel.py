"""Face model: template mesh + deformation basis + marker map — what the renderer reads.

Stored as ``.npz`` (no pickle), see ``docs/formats.md``.  Coordinates are mm in a
right-handed model frame: +x toward the subject's **left**, +y up, +z toward the camera
(the head-frame origin is the nose bridge between the eyes).  Recorded marker data in the
GRID convention (+x toward the subject's right) is reflected in x on the way in
(:func:`grid_to_model`).

Deformation (Kuratate et al. 1998): ``vertices = neutral + sum_k w_k * modes[k]`` with
mode weights from marker offsets by a linear (ridge) map
``w = marker_map @ (marker_offsets.ravel()) + marker_map_bias``.  A model may also carry a
marker residual field (``marker_field`` = length, sd, noise in mm; :mod:`scans.markerfield`):
the part of the marker offsets that the modes do not reproduce is then spread over the face,
and a frame's weight vector is the K mode weights followed by that (M, 3) residual.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.atomic import check_format, save_npz
from render.errors import AvstimError

FACE_FORMAT = "avstim-face/1"
# reflection between the GRID head frame (x = subject's right) and the model frame
GRID_TO_MODEL = np.diag([-1.0, 1.0, 1.0])


def grid_to_model(points: np.ndarray) -> np.ndarray:
    """(…, 3) GRID head-frame coordinates -> model frame (reflect x)."""
    return np.asarray(points) @ GRID_TO_MODEL


@dataclass
class FaceModel:
    """A deformable face.

    Attributes
    ----------
    vertices : (N, 3) float   neutral vertex positions, mm
    faces : (F, 3) int        triangles
    face_part : (F,) int      index into ``part_names`` per triangle
    part_names : tuple[str]   e.g. ('skin', 'eyes', 'teeth', 'mouth')
    modes : (K, N, 3) float   deformation modes (mm per unit weight)
    marker_vertex : (M,) int  vertex index of each marker
    marker_names : tuple[str]
    marker_map : (K, 3M) float, marker_map_bias : (K,) float
    weight_limit : (K,) float  |w_k| is clipped to this (the range seen in the postures)
    provenance : dict
    marker_field : (3,) float or None  length, sd, noise (mm) of the marker residual field
        (:mod:`scans.markerfield`); None: the modes alone
    lip_vertex : (8,) int or None  inner-lip vertices in the order of
        :data:`scans.lips.INNER_LIP_NAMES` (optional; older files have none): a track's inner-lip
        points then drive them and the lip-contact constraint keeps the lips from crossing
    eyes : :class:`scans.eyes.EyeRig` or None  eyeball centres/radii and eyelid shapes (``eye_*``
        fields of the file); None: the model's own 'eyes' part is rendered as it is
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    part_names: tuple[str, ...]
    modes: np.ndarray
    marker_vertex: np.ndarray
    marker_names: tuple[str, ...]
    marker_map: np.ndarray
    marker_map_bias: np.ndarray
    weight_limit: np.ndarray
    provenance: dict = field(default_factory=dict)
    uv: np.ndarray | None = None  # optional (N, 2) texture coordinates, v = 0 at the image's top row
    texture: str | None = None  # optional path of the albedo image (sRGB) the uv index into
    face_uv: np.ndarray | None = None  # optional (F, 3, 2) per-corner texture coordinates (UV seams kept), image-top
    marker_field: np.ndarray | None = None  # optional (3,): length, sd, noise mm
    lip_vertex: np.ndarray | None = None  # optional (8,) inner-lip vertices (scans.lips.INNER_LIP_NAMES)
    eyes: object | None = None  # optional scans.eyes.EyeRig
    textures: dict | None = None  # optional {'albedo'|'specular'|'normal': image path} (relative: to the file's folder)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        self.face_part = np.asarray(self.face_part, dtype=np.int64)
        self.modes = np.asarray(self.modes, dtype=np.float64)
        self.marker_vertex = np.asarray(self.marker_vertex, dtype=np.int64)
        self.marker_map = np.asarray(self.marker_map, dtype=np.float64)
        self.marker_map_bias = np.asarray(self.marker_map_bias, dtype=np.float64)
        self.weight_limit = np.asarray(self.weight_limit, dtype=np.float64)
        self.part_names = tuple(map(str, self.part_names))
        self.marker_names = tuple(map(str, self.marker_names))
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64)
        if self.face_uv is not None:
            self.face_uv = np.asarray(self.face_uv, dtype=np.float64)
        if self.marker_field is not None:
            self.marker_field = np.asarray(self.marker_field, dtype=np.float64)
        if self.lip_vertex is not None:
            self.lip_vertex = np.asarray(self.lip_vertex, dtype=np.int64)
        self._gain = None
        self._lip = None
        self._rest_fix = None
        self._lip_tris = None
        self._guard = None
        self.validate()

    def validate(self, where: str = "face model") -> None:
        N = self.vertices.shape[0] if self.vertices.ndim == 2 else -1
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or N < 3:
            raise AvstimError(f"{where}: field 'vertices' has shape {self.vertices.shape}; expected (N, 3)")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise AvstimError(f"{where}: field 'faces' has shape {self.faces.shape}; expected (F, 3) triangles")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= N):
            raise AvstimError(f"{where}: field 'faces' indexes vertex {self.faces.max()} but there are {N} vertices")
        if self.face_part.shape != (self.faces.shape[0],):
            raise AvstimError(f"{where}: field 'face_part' has shape {self.face_part.shape}; "
                              f"expected ({self.faces.shape[0]},)")
        if self.modes.ndim != 3 or self.modes.shape[1:] != (N, 3):
            raise AvstimError(
                f"{where}: field 'modes' has shape {self.modes.shape} but the mesh has {N} vertices; "
                f"expected (K, {N}, 3) — rebuild the face model with 'avstim scans build'")
        K = self.modes.shape[0]
        M = len(self.marker_names)
        if self.marker_vertex.shape != (M,) or (M and self.marker_vertex.max() >= N):
            raise AvstimError(f"{where}: field 'marker_vertex' must be {M} vertex indices < {N}")
        if self.marker_map.shape != (K, 3 * M) or self.marker_map_bias.shape != (K,):
            raise AvstimError(f"{where}: field 'marker_map' has shape {self.marker_map.shape}; expected ({K}, {3 * M})")
        if self.weight_limit.shape != (K,):
            raise AvstimError(f"{where}: field 'weight_limit' has shape {self.weight_limit.shape}; expected ({K},)")
        if self.uv is not None and self.uv.shape != (N, 2):
            raise AvstimError(f"{where}: field 'uv' has shape {self.uv.shape}; expected ({N}, 2)")
        if self.face_uv is not None and (self.face_uv.shape != (self.faces.shape[0], 3, 2)
                                         or not np.isfinite(self.face_uv).all()):
            raise AvstimError(f"{where}: field 'face_uv' has shape {self.face_uv.shape} (or NaN); expected finite "
                              f"({self.faces.shape[0]}, 3, 2) texture coordinates per triangle corner")
        mf = self.marker_field
        if mf is not None:
            if mf.shape != (3,) or not np.isfinite(mf).all() or not (0 < mf[0] <= 1e3) or mf[1] <= 0 or mf[2] <= 0:
                raise AvstimError(f"{where}: field 'marker_field' is {mf.tolist()}; expected [length, sd, noise] mm "
                                  "with 0 < length <= 1000, sd > 0 and noise > 0 (markers are never exact) — rebuild "
                                  "the face model with 'avstim scans build'")
            if M == 0 or self.marker_vertex.min() < 0:
                raise AvstimError(f"{where}: field 'marker_field' needs markers on the mesh; 'marker_vertex' has "
                                  f"{M} entries (min {self.marker_vertex.min() if M else None}) "
                                  "— rebuild the face model")
        lv = self.lip_vertex
        if lv is not None and (lv.shape != (8,) or lv.min() < 0 or lv.max() >= N or len(np.unique(lv)) != 8):
            raise AvstimError(f"{where}: field 'lip_vertex' is {lv.tolist()}; expected 8 distinct vertex indices < {N} "
                              "(the inner lips, scans.lips.INNER_LIP_NAMES) — rebuild the face model or drop the field")
        if self.eyes is not None:
            self.eyes.validate(N, where)
        for name in ("vertices", "modes", "marker_map"):
            if not np.isfinite(getattr(self, name)).all():
                raise AvstimError(f"{where}: field '{name}' holds NaN/inf; rebuild the face model")

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[0])

    def marker_positions(self) -> np.ndarray:
        """(M, 3) neutral marker positions, mm."""
        return self.vertices[self.marker_vertex]

    @property
    def n_weights(self) -> int:
        """Length of a frame's weight vector: K, plus 3M residual values with a marker field,
        plus 24 inner-lip residual values with ``lip_vertex``."""
        return self._n_base_weights + (24 if self.lip_vertex is not None else 0)

    @property
    def _n_base_weights(self) -> int:
        return self.n_modes + (3 * len(self.marker_names) if self.marker_field is not None else 0)

    def weights_from_marker_offsets(self, offsets: np.ndarray, lip_offsets: np.ndarray | None = None) -> np.ndarray:
        """Weights (T, n_weights) from marker offsets (T, M, 3) mm in the model frame: the K mode
        weights, then (with a marker field) the (M, 3) residual the modes leave, flattened, then
        (with ``lip_vertex``) the (8, 3) inner-lip residual: how far the lip vertices must move
        beyond the modes to reach ``lip_offsets`` (T, 8, 3) mm (the track's inner-lip offsets
        from its rest, scaled, in the order of :data:`scans.lips.INNER_LIP_NAMES`) from the
        neutral with its lips closed (:meth:`lip_rest_fix`).  Without ``lip_offsets`` (a track
        without inner lips) the inner-lip part is left out (:meth:`deform` accepts both)."""
        offsets = np.asarray(offsets, dtype=np.float64)
        M = len(self.marker_names)
        if offsets.ndim != 3 or offsets.shape[1:] != (M, 3):
            raise AvstimError(f"marker offsets have shape {offsets.shape}; expected (T, {M}, 3)")
        w = offsets.reshape(len(offsets), -1) @ self.marker_map.T + self.marker_map_bias
        w = np.clip(w, -self.weight_limit, self.weight_limit)
        w = self._with_marker_field(w, offsets)
        if self.lip_vertex is None:
            return w
        T = len(w)
        if lip_offsets is None:  # a track without inner lips: the weights of a model without them
            return w
        lo = np.asarray(lip_offsets, np.float64)
        if lo.shape != (T, 8, 3):
            raise AvstimError(f"inner-lip offsets have shape {lo.shape}; expected ({T}, 8, 3)")
        lv = self.lip_vertex
        moved = np.tensordot(w[:, :self.n_modes], self.modes[:, lv], axes=1)  # (T, 8, 3)
        if self.marker_field is not None:
            moved = moved + np.einsum("lm,tmc->tlc", self.field_gain()[lv], w[:, self.n_modes:].reshape(T, M, 3))
        resid = self.lip_rest_fix()[None] + lo - moved
        # a glitch cannot pull the lips arbitrarily far: at most the mouth's width
        limit = float(np.linalg.norm(self.vertices[lv[6]] - self.vertices[lv[7]]))
        norm = np.linalg.norm(resid, axis=2, keepdims=True)
        resid = resid * np.minimum(1.0, limit / np.maximum(norm, 1e-12))
        return np.concatenate([w, resid.reshape(T, -1)], axis=1)

    def _with_marker_field(self, w: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        if self.marker_field is None:
            return w
        resid = offsets - np.tensordot(w, self.modes[:, self.marker_vertex], axes=1)
        # as the mode weights are clipped to the postures' range, a residual is clipped to the
        # largest motion the postures give any marker: a marker glitch cannot pull the mesh
        # arbitrarily far, a posture beyond the scanned ones still can be followed
        limit = self.residual_limit()
        norm = np.linalg.norm(resid, axis=2, keepdims=True)
        resid = resid * np.minimum(1.0, limit / np.maximum(norm, 1e-12))
        return np.concatenate([w, resid.reshape(len(w), -1)], axis=1)

    def _lip_sections(self):
        """(upper tris, lower tris, x of the three section planes: midline, left, right), once."""
        if getattr(self, "_lip_tris", None) is None:
            from scans.lips import lip_triangles

            up, low = lip_triangles(self)
            x = self.vertices[self.lip_vertex, 0]
            cx = float(x.mean())
            self._lip_tris = (up, low, (cx, 0.5 * (x[1] + x[4]), 0.5 * (x[2] + x[5])))
        return self._lip_tris

    def lip_gaps(self, v: np.ndarray, *, cut=None) -> np.ndarray:
        """(3,) signed vertical lip gaps (mm) of vertices (N, 3) in the sections x = const through
        the midline, left and right inner-lip pairs, at equal depth (:func:`scans.lips.midline_gap`
        with ``visible=False``: negative = interpenetration, +inf = the lips share no depth).
        ``cut``: :meth:`_section_tris` of vertices with the same x (the same gaps, less work)."""
        from scans.lips import LIP_PAIRS, midline_gap

        _, _, xs = self._lip_sections()
        lv = self.lip_vertex
        cut = self._section_tris(v) if cut is None else cut
        return np.array([midline_gap(v, up, low, x, lv[[u, lo]], pair=(0, 1), visible=False)
                         for x, (u, lo), (up, low) in zip(xs, LIP_PAIRS, cut)])

    def _section_tris(self, v: np.ndarray) -> list:
        """Per section plane of :meth:`_lip_sections`: (upper, lower) lip triangles that the plane
        x = const can cut at vertices v (N, 3) (:func:`scans.lips._section`'s own test, rows in
        order): they depend on x alone, which :meth:`_close_gaps` does not move."""
        up, low, xs = self._lip_sections()

        def crossing(tris, x0):
            x = v[tris, 0] - x0
            return tris[(x.min(1) <= 0) & (x.max(1) >= 0)]

        return [(crossing(up, x0), crossing(low, x0)) for x0 in xs]

    def _close_gaps(self, v: np.ndarray, target, *, only_below: bool, iters: int = 4):
        """Move the three upper/lower inner-lip pairs vertically (half each, spread by
        :meth:`lip_gain`) until the section gaps of :meth:`lip_gaps` reach ``target`` (3,) mm
        (only where they are below it with ``only_below``).  Returns (vertices, (8,) y shift)."""
        from scans.lips import LIP_PAIRS

        G = self.lip_gain()
        shift = np.zeros(8)
        target = np.broadcast_to(np.asarray(target, float), (3,))
        cut = self._section_tris(v)  # vertical moves below keep every vertex's x
        for _ in range(iters):
            g = self.lip_gaps(v, cut=cut)
            need = np.where(np.isfinite(g), target - g, 0.0)
            if only_below:
                need = np.where(need > 1e-3, need, 0.0)
            if np.abs(need).max() <= 1e-3:
                break
            step = np.zeros(8)
            for (u, lo), n in zip(LIP_PAIRS, need):
                step[u], step[lo] = 0.5 * n, -0.5 * n
            v = v.copy()
            v[:, 1] += G @ step
            shift += step
        return v, shift

    def lip_rest_fix(self) -> np.ndarray:
        """(8, 3) mm that close the neutral's inner lips: the three upper/lower pairs of
        :data:`scans.lips.LIP_PAIRS` moved toward each other (vertically, half each) until the
        neutral's lip gaps (:meth:`lip_gaps`) are :data:`scans.lips.REST_GAP_MM`, so that a track
        at its (lips-closed) rest shows touching lips on a face whose neutral lips are a little
        apart (computed once per lip field, :meth:`lip_gain`)."""
        from scans.lips import REST_GAP_MM

        fix = np.zeros((8, 3))
        if self.lip_vertex is None:
            return fix
        self.lip_gain()
        key = self._lip[0]
        if getattr(self, "_rest_fix", None) is None or self._rest_fix[0] != key:
            _, shift = self._close_gaps(self.vertices, REST_GAP_MM, only_below=False)
            fix[:, 1] = shift
            self._rest_fix = (key, fix)
        return self._rest_fix[1].copy()

    def lip_gain(self) -> np.ndarray | None:
        """(N, 8) gain of the inner-lip field (:func:`scans.lips.lip_gain`, length 0.3 x the
        inner mouth width), computed once per model; None without ``lip_vertex``.  With a marker
        field it is held at 0 at the marker vertices: the field has put them on the track's
        markers, the inner-lip correction after it must not drag them off."""
        if self.lip_vertex is None:
            return None
        fixed = self.marker_vertex if self.marker_field is not None else None
        key = (self.lip_vertex.tobytes(), None if fixed is None else np.asarray(fixed).tobytes(), id(self.vertices),
               id(self.faces))
        if self._lip is None or self._lip[0] != key:
            from scans.lips import lip_gain

            lv = self.lip_vertex
            length = 0.3 * float(np.linalg.norm(self.vertices[lv[6]] - self.vertices[lv[7]]))
            self._lip = (key, lip_gain(self.vertices, self.faces, self.face_part, self.part_names, lv,
                                       length_mm=max(length, 1.0), fixed=fixed))
        return self._lip[1]

    def lip_contact(self, v: np.ndarray) -> np.ndarray:
        """Vertices (N, 3) with the lip-contact constraint applied: where the lips pass through
        each other (a section gap of :meth:`lip_gaps` below :data:`scans.lips.MIN_GAP_MM`), the
        upper and lower inner-lip pair of that section are moved apart vertically, half each,
        spread over their lips by :meth:`lip_gain`, until they touch.  Unchanged without
        ``lip_vertex``."""
        from scans.lips import MIN_GAP_MM

        if self.lip_vertex is None:
            return v
        return self._close_gaps(v, MIN_GAP_MM, only_below=True)[0]

    def residual_limit(self) -> float:
        """Length (mm) a marker residual is clipped to: the largest :meth:`marker_motion`."""
        return float(self.marker_motion().max()) if len(self.marker_names) else 0.0

    def field_gain(self) -> np.ndarray | None:
        """(N, M) gain of the marker residual field (computed once per model), None without one."""
        if self.marker_field is None:
            return None
        # rebuilt when the field, the markers or the mesh arrays are replaced
        key = (np.asarray(self.marker_field, np.float64).tobytes(), np.asarray(self.marker_vertex).tobytes(),
               id(self.vertices), id(self.faces))
        if self._gain is None or self._gain[0] != key:
            from scans.markerfield import marker_gain

            length, sd, noise = np.asarray(self.marker_field, np.float64)
            self._gain = (key, marker_gain(self.vertices, self.faces, self.marker_vertex, length_mm=length,
                                           sd_mm=sd, noise_mm=noise))
        return self._gain[1]

    def marker_motion(self) -> np.ndarray:
        """(M,) how far each marker moves over the model's range, mm: the RMS over modes of its
        displacement at each mode's weight limit (0 for a marker no posture moves)."""
        d = self.weight_limit[:, None, None] * self.modes[:, self.marker_vertex]
        return np.sqrt((d ** 2).sum(axis=(0, 2)))

    def marker_pose(self, points: np.ndarray, *, motion_scale_mm: float = 1.0):
        """Rigid transform (:class:`scans.align.Similarity`, scale 1) taking marker positions
        (M, 3) mm measured in another frame (a scan's, a tracker's) onto this model's neutral
        markers, each marker weighted by 1 / (1 + (motion / motion_scale_mm)^2) of
        :meth:`marker_motion`: the markers the postures do not move (forehead, nose bridge, eye
        corners) decide the head pose, those that move with the mouth and jaw barely count.
        Offsets ``T.apply(points) - marker_positions()`` then feed :meth:`weights_from_marker_offsets`.

        On scan-sim (posture left out of the model, its noisy landmarks; sim01 / sim02 / sim03)
        the marker map's mean error over the face falls from 1.87 / 1.89 / 2.10 mm with a robust
        unweighted fit (moving lip and jaw landmarks rejected as outliers only when they moved
        far) to 1.56 / 1.60 / 1.69 mm (motion_scale_mm 3: 1.58 / 1.60 / 1.70).  Built from sim01's
        true postures instead: 1.61 (robust) -> 1.05 mm, against 0.86 mm with the true head pose.
        """
        from scans.align import procrustes

        P = np.asarray(points, np.float64)
        M = len(self.marker_names)
        if P.shape != (M, 3) or not np.isfinite(P).all():
            raise AvstimError(f"marker_pose: points have shape {P.shape}{'' if np.isfinite(P).all() else ' with NaN'}; "
                              f"expected ({M}, 3) finite positions in the order of marker_names")
        w = 1.0 / (1.0 + (self.marker_motion() / float(motion_scale_mm)) ** 2)
        return procrustes(P, self.marker_positions(), weights=w, scale=False)

    def deform(self, weights: np.ndarray) -> np.ndarray:
        """Vertices (N, 3) for mode weights (K,), or (n_weights,) with the marker and inner-lip
        residuals (the inner-lip part may be left out); the lip-contact constraint
        (:meth:`lip_contact`) and the teeth guard (:meth:`teeth_guard`) are applied last."""
        weights = np.asarray(weights, dtype=np.float64)
        K = self.n_modes
        nb = self._n_base_weights
        if weights.shape not in ((K,), (nb,), (self.n_weights,)):
            raise AvstimError(f"mode weights have shape {weights.shape}; expected ({K},)"
                              + (f" or ({self.n_weights},) with the marker residual" if self.n_weights != K else "")
                              + " — weights come from the face model that renders them "
                              "(FaceModel.weights_from_marker_offsets); were these made for another face model?")
        v = self.vertices + np.tensordot(weights[:K], self.modes, axes=1)
        if self.marker_field is not None and len(weights) >= nb > K:
            v = v + self.field_gain() @ weights[K:nb].reshape(-1, 3)
        if self.lip_vertex is not None and len(weights) == self.n_weights:
            lip = weights[nb:].reshape(8, 3)
            if lip.any():
                v = v + self.lip_gain() @ lip
        return self.teeth_guard().apply(self.lip_contact(v))

    def teeth_guard(self):
        """The :class:`scans.lips.TeethGuard` of this model (built once): keeps the lips out of
        the upper teeth; a no-op without ``teeth`` or ``lip_vertex``."""
        if getattr(self, "_guard", None) is None or self._guard[0] != id(self.vertices):
            from scans.lips import TeethGuard

            self._guard = (id(self.vertices), TeethGuard(self))
        return self._guard[1]

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, *, modes_dtype=np.float32) -> Path:
        """Write the model (.npz); ``modes_dtype`` np.float16 halves the modes (0.01 mm at 10 mm offsets)."""
        extra = {}
        if self.uv is not None:
            extra["uv"] = self.uv.astype(np.float32)
        if self.texture is not None:
            extra["texture"] = np.array(str(self.texture))
        if self.face_uv is not None:
            extra["face_uv"] = self.face_uv.astype(np.float32)
        if self.marker_field is not None:
            extra["marker_field"] = self.marker_field
        if self.lip_vertex is not None:
            extra["lip_vertex"] = self.lip_vertex.astype(np.int32)
        if self.eyes is not None:
            extra.update(self.eyes.to_npz())
        if self.textures:
            extra["textures"] = np.array(json.dumps({str(k): str(v) for k, v in self.textures.items()}))
        return save_npz(path, dict(
            extra, format=np.array(FACE_FORMAT), vertices=self.vertices.astype(np.float32),
            faces=self.faces.astype(np.int32), face_part=self.face_part.astype(np.int8),
            part_names=np.array(self.part_names), modes=self.modes.astype(modes_dtype),
            marker_vertex=self.marker_vertex.astype(np.int32), marker_names=np.array(self.marker_names),
            marker_map=self.marker_map, marker_map_bias=self.marker_map_bias,
            weight_limit=self.weight_limit, provenance=np.array(json.dumps(self.provenance))), compressed=True)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FaceModel":
        path = Path(path)
        if not path.is_file():
            raise AvstimError(f"{path}: face model file not found; build one with 'avstim scans build' "
                              "or leave out --face to use the default face")
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except Exception as exc:  # noqa: BLE001
            raise AvstimError(f"{path}: not a readable face model .npz ({exc.__class__.__name__}); "
                              "build one with 'avstim scans build'") from None
        check_format(path, d, FACE_FORMAT, kind="face model", make="rebuild the face with 'avstim scans build'")
        fields = ("vertices", "faces", "face_part", "part_names", "modes", "marker_vertex", "marker_names",
                  "marker_map", "marker_map_bias", "weight_limit")
        for key in fields:
            if key not in d:
                raise AvstimError(f"{path}: face model is missing field '{key}'; rebuild it with 'avstim scans build'")
        textures = None
        if "textures" in d:
            try:
                textures = dict(json.loads(str(d["textures"])))
            except (ValueError, TypeError):
                raise AvstimError(f"{path}: field 'textures' is not a JSON object "
                                  '{"albedo": PATH, "specular": PATH, "normal": PATH}; '
                                  'rebuild the face model') from None
        from scans.eyes import EyeRig

        try:
            return cls(**{k: d[k] for k in fields}, provenance=json.loads(str(d.get("provenance", "{}"))),
                       uv=d.get("uv"), texture=str(d["texture"]) if "texture" in d else None,
                       face_uv=d.get("face_uv"), marker_field=d.get("marker_field"),
                       lip_vertex=d.get("lip_vertex"), eyes=EyeRig.from_npz(d, str(path)),
                       textures=textures)
        except AvstimError as exc:
            raise AvstimError(str(exc).replace("face model:", f"{path}:", 1)) from None
