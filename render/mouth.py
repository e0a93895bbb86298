"""Per-frame mouth descriptors from the posed mesh and the scene's camera (issue 15, item 5).

:class:`MouthMeter` measures one frame's posed vertices (N, 3) (world mm, as
:meth:`render.frames.FaceRenderer.posed_vertices` gives them) and returns the
:data:`COLUMNS`, stimulus covariates for a perception study:

``inner_aperture_mm``
    the vertical gap between the upper and lower lip surfaces in the midline section of the
    mouth (the plane x = 0 of the head frame): per depth z across the lips, the lowest point
    of the upper lip's section minus the highest point of the lower lip's; the smallest over
    the depths where both lips are cut.  Signed: negative = the lips pass through each other.
``mouth_width_mm``
    distance of the inner lip corners (head frame, mm).
``mouth_area_px``
    image area (pixels of the scene's film) of the opening between the lips as the camera
    sees it: the pixels between the lips' projections (a pixel below the upper lip's and
    above the lower lip's, between the inner corners) that neither lip covers; the lip
    triangles are rasterised in numpy at pixel centres within the mouth's bounding box.
``teeth_area_px``
    the pixels of that opening that the projected teeth cover (the tongue is not treated as
    occluding them).
``lip_contact``
    ``inner_aperture_mm <= CONTACT_MM`` (0.5 mm).

The head frame is recovered per frame by a rigid Procrustes fit of the skin vertices that no
mode moves (skull), so head pose does not enter the descriptors.  Which skin triangles belong
to the upper and to the lower lip is decided on the neutral by the face's jaw-opening mode
(:func:`scans.lips.lower_side`).  A face model without inner-lip vertices (``lip_vertex``,
older files) or without a skin part gives a warning once and ``None`` for every column;
without a ``teeth`` part, ``teeth_area_px`` is ``None``.

Cost, measured at 320x240: about 24 ms a frame on the packaged hero face (its lip rasters
are larger) and about 5 ms on the MakeHuman face, against 0.6-0.9 s for ``mi.render``.
"""

from __future__ import annotations

import logging

import numpy as np

from scenes.presets import camera_projector

from render.errors import AvstimError

log = logging.getLogger(__name__)

COLUMNS = ("inner_aperture_mm", "mouth_width_mm", "mouth_area_px", "teeth_area_px", "lip_contact")
CONTACT_MM = 0.5


def _rigid(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (3, 3), t (3,) with dst ~ src @ R.T + t (Kabsch, unweighted)."""
    ms, md = src.mean(0), dst.mean(0)
    H = (src - ms).T @ (dst - md)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, md - ms @ R.T


def raster(tris: np.ndarray, x0: int, y0: int, w: int, h: int, where: np.ndarray | None = None) -> np.ndarray:
    """(h, w) bool coverage of the pixel centres (x0 + i + 0.5, y0 + j + 0.5) by 2-D triangles
    tris (T, 3, 2) in pixel coordinates: each triangle tests the pixels of its own bounding box
    (vectorised over all of them); ``where`` (h, w) bool: only these pixels are tested (the others
    stay False)."""
    mask = np.zeros((h, w), bool)
    tris = np.asarray(tris, np.float64)
    if len(tris) == 0 or w <= 0 or h <= 0:
        return mask
    lo = np.floor(tris.min(1) - 0.5).astype(np.int64)
    hi = np.ceil(tris.max(1) - 0.5).astype(np.int64)
    np.maximum(lo, [x0, y0], out=lo)
    np.minimum(hi, [x0 + w - 1, y0 + h - 1], out=hi)
    n = hi - lo + 1
    keep = (n > 0).all(1)
    tris, lo, n = tris[keep], lo[keep], n[keep]
    cnt = n[:, 0] * n[:, 1]
    total = int(cnt.sum())
    if total == 0:
        return mask
    # barycentric coordinates as affine functions of the pixel centre q, per triangle:
    # l = A qx + B qy + C (degenerate triangles: NaN, never inside); half the work per pixel of
    # evaluating them from the corners (the mouth table's cost per frame)
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    inv = np.where(np.abs(den) > 1e-12, 1.0 / np.where(den == 0, 1.0, den), np.nan)
    A1, B1 = (b[:, 1] - c[:, 1]) * inv, (c[:, 0] - b[:, 0]) * inv
    A2, B2 = (c[:, 1] - a[:, 1]) * inv, (a[:, 0] - c[:, 0]) * inv
    C1, C2 = -(A1 * c[:, 0] + B1 * c[:, 1]), -(A2 * c[:, 0] + B2 * c[:, 1])
    tid = np.repeat(np.arange(len(tris)), cnt)
    k = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    nx = n[tid, 0]
    px = lo[tid, 0] + k % nx
    py = lo[tid, 1] + k // nx
    if where is not None:
        sel = where[py - y0, px - x0]
        tid, px, py = tid[sel], px[sel], py[sel]
    qx, qy = px + 0.5, py + 0.5
    l1 = A1[tid] * qx + B1[tid] * qy + C1[tid]
    l2 = A2[tid] * qx + B2[tid] * qy + C2[tid]
    inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
    mask[py[inside] - y0, px[inside] - x0] = True
    return mask


class MouthMeter:
    """Mouth descriptors of one face model in one scene.

    Parameters
    ----------
    face : scans.facemodel.FaceModel
    scene_spec : dict  a spec from :func:`scenes.presets.get` (camera, width, height)
    """

    COLUMNS = COLUMNS

    def __init__(self, face, scene_spec: dict):
        from scans.lips import _outer

        self.face = face
        self.spec = dict(scene_spec)
        self.project = camera_projector(self.spec)
        self.W, self.H = int(self.spec["width"]), int(self.spec["height"])
        parts = list(face.part_names)
        self.why = None
        if getattr(face, "lip_vertex", None) is None:
            self.why = "it has no inner-lip vertices (field 'lip_vertex'; rebuild it with 'avstim scans build')"
        elif "skin" not in parts:
            self.why = "it has no 'skin' part"
        elif _outer(face.marker_names, face.marker_vertex) is None:
            self.why = "it has no outer lip markers (ul_mid, ll_mid, lc_left, lc_right)"
        if self.why is not None:
            log.warning("mouth descriptors: the face model (%s) gives none: %s; the columns %s are left empty",
                        face.provenance.get("source", "face model"), self.why, ", ".join(COLUMNS))
            return
        from scans.lips import lip_triangles

        V = face.vertices
        lv = face.lip_vertex
        centre = V[lv].mean(0)
        self.upper_tris, self.lower_tris = lip_triangles(face)
        skin_tris = face.faces[face.face_part == parts.index("skin")]
        self.teeth_tris = face.faces[face.face_part == parts.index("teeth")] if "teeth" in parts else None
        if self.teeth_tris is not None and len(self.teeth_tris) == 0:
            self.teeth_tris = None
        if self.teeth_tris is None:
            log.warning("mouth descriptors: the face model has no 'teeth' part; teeth_area_px is left empty")
        # skull: skin vertices that no mode moves by 0.05 mm and the lip field does not reach, away
        # from the eyes (the renderer poses the lids: a blink must not tilt the fitted head frame)
        motion = np.sqrt(((face.weight_limit[:, None, None] * face.modes) ** 2).sum(axis=(0, 2)))
        skin_v = np.unique(skin_tris)
        rig = getattr(face, "eyes", None)
        if rig is not None:
            skin_v = skin_v[~rig.lid_mask(V)[skin_v]]
        g = face.lip_gain()
        skin_v = skin_v[np.abs(g[skin_v]).max(1) < 1e-3]
        still = skin_v[motion[skin_v] < 0.05]
        if len(still) < 10:  # every vertex moves a little (a scanned face): the least-moving ones
            log.info("mouth descriptors: no skin vertex stays within 0.05 mm over the modes; the head frame is "
                     "fitted to the 200 least-moving ones (up to %.2f mm)", float(np.sort(motion[skin_v])[:200][-1]))
            still = skin_v[np.argsort(motion[skin_v])[:200]]
        self.still = still[np.linspace(0, len(still) - 1, min(400, len(still))).astype(int)]
        # the image areas project only the vertices they use: the lip points, the lips' and the teeth's
        # triangles, renumbered into that subset (_img_*)
        parts_tris = [self.upper_tris, self.lower_tris] + ([self.teeth_tris] if self.teeth_tris is not None else [])
        self._img_v = np.unique(np.concatenate([lv] + [t.ravel() for t in parts_tris]))
        local = np.full(len(V), -1, np.int64)
        local[self._img_v] = np.arange(len(self._img_v))
        self._img_lv = local[lv]
        self._img_upper, self._img_lower = local[self.upper_tris], local[self.lower_tris]
        self._img_teeth = local[self.teeth_tris] if self.teeth_tris is not None else None
        self.cx = float(centre[0])

    @property
    def available(self) -> bool:
        return self.why is None

    def head_frame(self, vertices: np.ndarray) -> np.ndarray:
        """(N, 3) posed vertices moved back into the model frame by the skull's rigid fit."""
        R, t = _rigid(vertices[self.still], self.face.vertices[self.still])
        return vertices @ R.T + t

    def aperture(self, Vh: np.ndarray) -> float:
        """Signed midline lip gap (mm) of head-frame vertices (N, 3) (see the module docstring)."""
        from scans.lips import midline_gap

        return midline_gap(Vh, self.upper_tris, self.lower_tris, self.cx, self.face.lip_vertex)

    def image_areas(self, vertices: np.ndarray) -> tuple[int, int | None]:
        """(mouth_area_px, teeth_area_px) of posed world vertices (N, 3)."""
        p2, _ = self.project(vertices[self._img_v])
        lip = p2[self._img_lv]
        wpx = np.linalg.norm(lip[6] - lip[7])
        x0, x1 = lip[[6, 7], 0].min(), lip[[6, 7], 0].max()
        y0, y1 = lip[:, 1].min() - 0.6 * wpx, lip[:, 1].max() + 0.6 * wpx
        cols = np.arange(max(int(np.floor(x0)), 0), min(int(np.ceil(x1)) + 1, self.W))
        rows = np.arange(max(int(np.floor(y0)), 0), min(int(np.ceil(y1)) + 1, self.H))
        if len(cols) == 0 or len(rows) == 0:
            return 0, (0 if self.teeth_tris is not None else None)
        gx, gy = np.meshgrid(cols + 0.5, rows + 0.5)
        box = (int(cols[0]), int(rows[0]), len(cols), len(rows))
        U = raster(p2[self._img_upper], *box)
        L = raster(p2[self._img_lower], *box)
        below_u = np.maximum.accumulate(U, axis=0)  # an upper-lip pixel at or above
        above_l = np.maximum.accumulate(L[::-1], axis=0)[::-1]  # a lower-lip pixel at or below
        inside = (gx >= x0) & (gx <= x1)
        opening = below_u & above_l & ~U & ~L & inside
        area = int(opening.sum())
        if self.teeth_tris is None:
            return area, None
        if area == 0:  # lips closed: no teeth can show (and no need to raster them)
            return 0, 0
        # the teeth only within the opening's own bounding box (the lips' box is ~3x taller)
        r_in, c_in = np.nonzero(opening)
        r0, r1, c0, c1 = r_in.min(), r_in.max() + 1, c_in.min(), c_in.max() + 1
        sub = opening[r0:r1, c0:c1]
        teeth = raster(p2[self._img_teeth], box[0] + int(c0), box[1] + int(r0), int(c1 - c0), int(r1 - r0), where=sub)
        return area, int((teeth & sub).sum())

    def measure(self, vertices: np.ndarray) -> dict:
        """Descriptors of one frame: posed vertices (N, 3) world mm -> {column: value}
        (``None`` for every column when the face model cannot give them)."""
        V = np.asarray(vertices, np.float64)
        if V.shape != self.face.vertices.shape:
            raise AvstimError(f"MouthMeter.measure: vertices have shape {V.shape}; expected "
                              f"{self.face.vertices.shape} (the face model's posed vertices)")
        if self.why is not None:
            return dict.fromkeys(COLUMNS)
        if not np.isfinite(V).all():
            raise AvstimError("MouthMeter.measure: the posed vertices hold NaN/inf")
        Vh = self.head_frame(V)
        ap = self.aperture(Vh)
        lv = self.face.lip_vertex
        area, teeth = self.image_areas(V)
        return {"inner_aperture_mm": round(ap, 4),
                "mouth_width_mm": round(float(np.linalg.norm(Vh[lv[6]] - Vh[lv[7]])), 4),
                "mouth_area_px": area, "teeth_area_px": teeth, "lip_contact": bool(ap <= CONTACT_MM)}


def grid_track(npz_path, pca, rest=None, *, fps: float = 25.0):
    """A :class:`estimation.track.FaceTrack` from a GRID motion file's ``markers`` and
    ``inner_lips`` (T, 18 + 8, 3) projected on a face PCA fitted on both (``pca.mean_``
    (26, 3)), NaN frames interpolated, its head pose kept; as the farm's ``motion =
    "measured"`` projects a recording.  Returns (track, measured markers (T, 26, 3))."""
    from estimation.track import FaceTrack

    with np.load(npz_path, allow_pickle=False) as z:
        if "inner_lips" not in z.files:
            raise AvstimError(f"{npz_path}: no field 'inner_lips'; use a GRID motion file with inner lips")
        m = np.concatenate([z["markers"], z["inner_lips"]], axis=1).astype(np.float64)
        names = tuple(str(n) for n in z["marker_names"]) + tuple(str(n) for n in z["inner_lip_names"])
        pose = np.asarray(z["head_pose"], np.float64)
    T = len(m)
    X, P = m.reshape(T, -1), pose.copy()
    ok = np.isfinite(X).all(1) & np.isfinite(P).all(1)
    if not ok.any():
        raise AvstimError(f"{npz_path}: no valid frame")
    idx = np.arange(T)
    for A in (X, P):
        for j in range(A.shape[1]):
            A[:, j] = np.interp(idx, idx[ok], A[ok, j])
    m = X.reshape(m.shape)
    track = FaceTrack(fps=fps, face_pcs=pca.transform(m), head_pose=P, pca_mean=pca.mean_,
                      pca_basis=pca.components_, marker_names=names, source=f"measured: {npz_path}", rest=rest)
    return track, m


def fit_grid_pca(npz_paths, *, n_components: int = 12):
    """(FacePCA over markers + inner lips (26 markers), lips-closed rest (26, 3), names) from
    GRID motion files, centred per utterance as the shipped PCA (:mod:`estimation.train`);
    the rest is the mean of the frames with the smallest inner-lip midline gap."""
    from estimation.pca import FacePCA
    from estimation.train import rest_shape

    ms, vs, names = [], [], None
    for f in npz_paths:
        with np.load(f, allow_pickle=False) as z:
            ms.append(np.concatenate([z["markers"], z["inner_lips"]], axis=1).astype(np.float64))
            vs.append(np.asarray(z["valid"], bool) & np.isfinite(ms[-1].reshape(len(ms[-1]), -1)).all(1))
            names = [str(n) for n in z["marker_names"]] + [str(n) for n in z["inner_lip_names"]]
    gm = np.concatenate([m[v] for m, v in zip(ms, vs)]).mean(0)
    cm = np.concatenate([m[v] - m[v].mean(0) + gm for m, v in zip(ms, vs) if v.any()])
    pca = FacePCA(n_components=n_components).fit(cm)
    rest = rest_shape(ms, vs, names, pca.mean_, lips=("ul_inner_mid", "ll_inner_mid"))
    return pca, rest, tuple(names)


def table_name(stem: str) -> str:
    """File name of a stimulus's mouth-descriptor table: ``<stem>_mouth.csv``."""
    return f"{stem}_mouth.csv"


class MouthTable:
    """The per-frame mouth descriptors of one stimulus, written as ``<stem>_mouth.csv``
    (:class:`render.frameout.FrameTable`: ``frame, time_s`` + :data:`COLUMNS`).

    Call it as the ``measure`` hook of :func:`render.frameout.run_frames` (``(i, vertices)``,
    vertices (N, 3) or (N + E, 3) with eyeballs: the face's first N rows are measured), or
    :meth:`measure_track` from weights and poses without a renderer (the farm's mux task: the
    descriptors depend on the posed mesh only, so they need no frames).
    """

    def __init__(self, face, scene_spec: dict, *, fps: float):
        from render.frameout import FrameTable

        self.face = face
        self.meter = MouthMeter(face, scene_spec)
        self.table = FrameTable(COLUMNS, fps=fps)
        self._n = len(face.vertices)

    def __call__(self, i: int, vertices: np.ndarray) -> None:
        self.table.add(i, self.meter.measure(np.asarray(vertices)[: self._n]))

    def measure_track(self, weights: np.ndarray, poses: np.ndarray) -> None:
        """Rows for frames 0..T-1 from weights (T, n_weights) and head poses (T, 6)."""
        from render.frames import pose_matrix

        weights, poses = np.asarray(weights, np.float64), np.asarray(poses, np.float64)
        if weights.ndim != 2 or poses.shape != (len(weights), 6):
            raise AvstimError(f"MouthTable.measure_track: weights {weights.shape} and poses {poses.shape}; "
                              "expected (T, n_weights) and (T, 6)")
        for i, (w, p) in enumerate(zip(weights, poses)):
            R, t = pose_matrix(p)
            self(i, self.face.deform(w) @ R.T + t)

    def write(self, path, n_frames: int) -> dict:
        """Write atomically; ``{"rows", "columns"}`` for the sidecar's ``tables``."""
        return self.table.write(path, n_frames)
