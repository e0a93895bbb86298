"""The frame loop: load the scene once, update the face vertices per frame, render.

Per frame: vertices from the face model's basis and mode weights, the head pose applied
(rigid, about the head-frame origin), ``params.update()``, ``mi.render`` with a seed
derived from (stimulus, frame).  No scene reload and no recompilation after frame 1.
"""

from __future__ import annotations

import hashlib
import logging
import time

import numpy as np
from scipy.spatial.transform import Rotation

from render import backend
from render.errors import AvstimError
from scans.facemodel import GRID_TO_MODEL, FaceModel
from scans.mesh import vertex_normals
from scenes import eyes
from scenes import materials as mats
from scenes import presets

log = logging.getLogger(__name__)
_BLINK_CLOSE_CACHE: dict = {}  # FaceRenderer._blink_closure's result per face and rig (content hash)


def frame_seed(stimulus_id: str, frame: int) -> int:
    """Deterministic 32-bit render seed from the stimulus id and frame index."""
    h = hashlib.sha256(f"{stimulus_id}\0{int(frame)}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def pose_matrix(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t 3) in the model frame from a GRID-convention pose (rx, ry, rz deg, tx, ty, tz mm).

    GRID's head frame is the model frame reflected in x (S = diag(-1, 1, 1)), so
    R_model = S R_grid S and t_model = S t_grid.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (6,):
        raise AvstimError(f"head pose has shape {pose.shape}; expected (6,) = rx, ry, rz (deg), tx, ty, tz (mm)")
    R = Rotation.from_euler("xyz", pose[:3], degrees=True).as_matrix()
    S = GRID_TO_MODEL
    return S @ R @ S, S @ pose[3:]


def face_textures(face: FaceModel, base_dir=None) -> tuple[np.ndarray | None, dict]:
    """The face model's optional per-vertex ``uv`` (N, 2) (v = 0 at the image's top row, which
    is also Mitsuba's convention) and textures (kind -> path): ``face.texture`` (the albedo
    image) and/or ``face.textures`` ({'albedo', 'specular', 'normal'}); relative paths are
    resolved against ``base_dir``, the face file's folder."""
    from pathlib import Path

    uv = getattr(face, "uv", None)
    tex = dict(getattr(face, "textures", None) or {})
    if getattr(face, "texture", None) and "albedo" not in tex:  # scans.facemodel's albedo image field
        tex["albedo"] = str(face.texture)
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(face.vertices), 2) or not np.isfinite(uv).all():
            raise AvstimError(f"face model: field 'uv' has shape {uv.shape} (or NaN); expected finite "
                              f"({len(face.vertices)}, 2) texture coordinates")
    for k, v in tex.items():
        if v and base_dir is not None and not Path(v).is_absolute():
            tex[k] = str(Path(base_dir) / v)
    return uv, tex


def face_files(face: FaceModel, face_path) -> list:
    """The files a face model renders from: its ``.npz`` and every texture it names
    (relative paths resolved against the file's folder), for hashing and shipping.  Raises
    :class:`AvstimError` naming the missing texture."""
    from pathlib import Path

    face_path = Path(face_path)
    _, tex = face_textures(face, face_path.parent)
    files = [face_path]
    for kind, p in sorted(tex.items()):
        if not p:
            continue
        if not Path(p).is_file():
            raise AvstimError(f"{face_path}: the face model's {kind} texture {p} is missing; keep it beside the "
                              "face file (texture paths are relative to its folder) or rebuild the face model")
        files.append(Path(p))
    return files


def face_materials(face: FaceModel, *, materials: dict | None = None, base_dir=None,
                   spec: dict | None = None) -> tuple[dict, dict]:
    """(material dict per part for ``mi.load_dict``, summary for the sidecar) of a face model
    with the per-job options ``materials`` ({"skin": "surface" | "subsurface", "iris": name | rgb});
    a missing texture or a bad iris colour fails here, before anything is loaded.  With the scene
    ``spec``, the skin maps' lookups follow its ``texture_filter`` (:func:`render.texfilter.choose`,
    measured on the face at rest; summary key ``texture_filter``)."""
    opts = dict(materials or {})
    skin_mode = opts.pop("skin", "surface")
    iris = opts.pop("iris", None)
    if opts:
        raise AvstimError(f"material options {sorted(opts)} are not known; valid: skin, iris")
    if iris is not None:
        eyes.iris_rgb(iris)  # a bad colour fails before anything is loaded
    uv, textures = face_textures(face, base_dir)
    has_uv = uv is not None or getattr(face, "face_uv", None) is not None
    part_bsdfs = {part: mats.for_part(part, mode=skin_mode, textures=textures, has_uv=has_uv)
                  if part == "skin" else mats.for_part(part) for part in face.part_names}
    summary = {"skin": skin_mode, "skin_source": "textures" if textures.get("albedo") else
               f"measured reflectance {mats.SKIN_SPECTRUM[1]!r} ({mats.SKIN_SPECTRUM[0]})", "textures": textures,
               "parts": {p: d["type"] for p, d in part_bsdfs.items()}}
    if spec is not None:  # after the checks above: the textures exist
        filters, summary["texture_filter"] = _skin_texture_filters(face, spec, uv, textures, skin_mode)
        if any(f != "bilinear" for f in filters.values()):
            part_bsdfs["skin"] = mats.for_part("skin", mode=skin_mode, textures=textures, has_uv=has_uv,
                                               filters=filters)
    return part_bsdfs, summary


def _skin_texture_filters(face: FaceModel, spec: dict, uv, textures: dict, skin_mode: str) -> tuple[dict, dict]:
    """({kind: 'bilinear' | 'nearest'}, summary) of the skin maps ``textures`` (kind -> resolved
    path) of ``face`` under the spec's ``texture_filter`` (:func:`render.texfilter.choose`)."""
    from render import texfilter

    tex = {k: v for k, v in textures.items() if v}
    parts = list(face.part_names)
    corner = getattr(face, "face_uv", None)
    if not tex or skin_mode != "surface" or "skin" not in parts or (corner is None and uv is None):
        return {}, {"mode": presets.texture_filter(spec), "maps": {}}
    sel = face.face_part == parts.index("skin")
    tris = face.faces[sel]
    corner = corner[sel] if corner is not None else uv[tris]
    return texfilter.choose(spec, face.vertices, tris, corner, tex)


def frame_seed_rule(spec: dict, per_frame: str, **ids) -> dict:
    """The sidecar's ``seeds``: the sample seed of each frame as ``spec`` renders it, ``per_frame``
    (the caller's per-frame rule, with ``ids``) or the one fixed seed (``sample_seed = "fixed"``)."""
    if presets.sample_seed_mode(spec) == "fixed":
        return {"rule": f"fixed: scenes.presets.FIXED_SEED = {presets.FIXED_SEED} for every frame", **ids}
    return {"rule": per_frame, **ids}


def denoise_summary(spec: dict, denoiser=None) -> dict:
    """What a sidecar's ``inputs.denoise`` records of frames rendered with ``spec`` (as rendered:
    its ``spp``): the denoiser (method, library and binding versions, filter, guides, guide pass)
    or ``"off"``, the spp and the sample-seed rule.  ``denoiser``: the one in use (else made
    here).  Thread counts are left out (the sidecar's ``threads`` has them)."""
    from render import denoise

    mode = presets.sample_seed_mode(spec)
    seed = f"fixed: {presets.FIXED_SEED} for every frame" if mode == "fixed" else "frame: the caller's per-frame seed"
    spp = int(spec["spp"])
    method = presets.denoise_method(spec)
    if method == "off":
        return {"denoiser": "off", "spp": spp, "sample_seed": seed}
    d = denoiser if denoiser is not None else denoise.make(method, threads=1, quality=presets.denoise_quality(spec))
    out = {k: v for k, v in d.summary().items() if k != "threads"}
    return dict(out, spp=spp, guide_spp=min(denoise.GUIDE_SPP, spp), guide_integrator=f"aov {denoise.AOV_SPEC}",
                sample_seed=seed)


def split_uv_seams(tris: np.ndarray, corner_uv: np.ndarray):
    """Mesh vertices for per-corner texture coordinates.

    tris : (F, 3) int vertex indices; corner_uv : (F, 3, 2) float per-corner UVs.
    Returns (vidx (V',) original vertex of each mesh vertex, local_tris (F, 3) into it,
    uv (V', 2)): one mesh vertex per distinct (vertex, uv) pair, ordered by vertex and
    then uv, so a model without seams gets exactly ``np.unique(tris)``'s vertices.
    """
    tris = np.asarray(tris, dtype=np.int64)
    corner_uv = np.asarray(corner_uv, dtype=np.float64)
    if corner_uv.shape != tris.shape + (2,):
        raise AvstimError(f"face model: field 'face_uv' has shape {corner_uv.shape}; expected {tris.shape + (2,)}")
    key = np.c_[tris.reshape(-1, 1).astype(np.float64), corner_uv.reshape(-1, 2)]
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return uniq[:, 0].astype(np.int64), inv.reshape(tris.shape), uniq[:, 1:]


class FaceRenderer:
    """Renders a face model in a scene preset; the scene is loaded once.

    Parameters
    ----------
    face : FaceModel   (optional ``uv`` (N, 2) or ``face_uv`` (F, 3, 2) per-corner UVs, and
                       ``textures``, are used when present)
    scene : dict       a spec from :func:`scenes.presets.get`
    materials : dict   per-job options: ``{"skin": "surface" | "subsurface", "iris": name | rgb}``
                       (iris: a :data:`scenes.eyes.IRIS_COLORS` name or linear RGB; default the
                       face's own, for faces with an eye rig)
    base_dir : folder that relative texture paths are resolved against

    A face with an eye rig (``face.eyes``, :mod:`scans.eyes`) renders its eyes as posed
    eyeballs (:mod:`scenes.eyes`) and its lids from the frame's eye state (see
    :meth:`posed_vertices`); its own 'eyes' part is then not rendered.
    """

    def __init__(self, face: FaceModel, scene: dict, *, materials: dict | None = None, base_dir=None):
        presets.validate(scene)
        self._eye_rig = getattr(face, "eyes", None)
        iris = (materials or {}).get("iris")
        self.face = face
        self.spec = dict(scene)  # what is rendered (spp as the sampler renders it); the caller's dict stays
        uv, _ = face_textures(face, base_dir)
        corner_uv = getattr(face, "face_uv", None)
        # material dicts first: a missing texture fails before anything is loaded
        part_bsdfs, self.material_summary = face_materials(face, materials=materials, base_dir=base_dir,
                                                           spec=self.spec)
        skin_mode = self.material_summary["skin"]
        if self._eye_rig is not None:
            self.material_summary["parts"]["eyes"] = (f"eyeballs: principled sclera, textured diffuse iris, "
                                                      f"dielectric cornea (IOR {eyes.CORNEA_IOR})")
        self.info = backend.init("rgb")
        mi = backend.mitsuba("rgb")
        self._mi = mi
        # split the model into one mesh per part (own BSDF each)
        self._parts = []
        shapes = {}
        for pid, part in enumerate(face.part_names):
            sel = face.face_part == pid
            tris = face.faces[sel]
            if len(tris) == 0 or (part == "eyes" and self._eye_rig is not None):
                continue
            seam_tris = None
            if corner_uv is not None:  # per-corner UVs: one mesh vertex per (vertex, uv) pair
                vidx, local_tris, part_uv = split_uv_seams(tris, corner_uv[sel])
                if len(vidx) > len(np.unique(tris)):
                    seam_tris = tris  # normals then come from the unsplit part (no shading crease at seams)
            else:
                vidx = np.unique(tris)
                local = np.full(len(face.vertices), -1, dtype=np.int64)
                local[vidx] = np.arange(len(vidx))
                local_tris = local[tris]
                part_uv = uv[vidx] if uv is not None else None
            props = mi.Properties()
            try:
                props["bsdf"] = mi.load_dict(part_bsdfs[part])
            except RuntimeError as exc:
                raise AvstimError(f"face model part {part!r}: Mitsuba cannot load its material "
                                  f"({str(exc).splitlines()[-1][:200]})") from None
            if part == "skin" and skin_mode == "subsurface":
                props["interior"] = mi.load_dict(mats.skin_medium())
            has_uv = part_uv is not None
            mesh = mi.Mesh(f"face_{part}", len(vidx), len(tris), props=props,
                           has_vertex_normals=True, has_vertex_texcoords=has_uv)
            mp = mi.traverse(mesh)
            mp["vertex_positions"] = mi.Float(face.vertices[vidx].ravel().astype(np.float32))
            mp["faces"] = mi.UInt32(local_tris.ravel().astype(np.uint32))
            if has_uv:
                mp["vertex_texcoords"] = mi.Float(part_uv.ravel().astype(np.float32))
            if seam_tris is not None:
                mp["vertex_normals"] = mi.Float(vertex_normals(face.vertices, seam_tris)[vidx].ravel()
                                                .astype(np.float32))
            mp.update()
            shapes[f"face_{part}"] = mesh
            self._parts.append((f"face_{part}", vidx, seam_tris))
        if self._eye_rig is not None:
            shapes.update(self._eye_shapes(iris))
        d = presets.mitsuba_dict(scene, shapes, mi=mi)
        d["integrator"] = mats.integrator_for(skin_mode, scene["max_depth"], presets.rr_depth(scene))
        self.scene = presets.load_scene(d, mi=mi)
        self.params = mi.traverse(self.scene)
        self._keys = [f"{name}.vertex_positions" for name, _, _ in self._parts]
        # the sampler rounds some counts up to its grid (multijitter a x b, stratified a^2,
        # ldsampler 2^k): self.spec records what is rendered (for sidecars and hashes)
        self.spp = int(self.scene.sensors()[0].sampler().sample_count())
        if self.spp != int(scene["spp"]):
            log.warning("spp %d: the %s sampler renders %d samples per pixel (its sample grid); recording %d",
                        int(scene["spp"]), scene["sampler"], self.spp, self.spp)
            self.spec["spp"] = self.spp
        self._init_denoiser()

    def _init_denoiser(self) -> None:
        """The spec's ``denoise`` method (render.denoise): a guide pass (Mitsuba's ``aov``
        integrator: albedo + shading normal, :data:`render.denoise.GUIDE_SPP` spp) and the
        denoiser; ``denoise_summary`` is what a sidecar records (:func:`denoise_summary`)."""
        from render import denoise

        self.denoise = presets.denoise_method(self.spec)
        self.sample_seed = presets.sample_seed_mode(self.spec)
        self._denoiser = denoise.make(self.denoise, quality=presets.denoise_quality(self.spec))  # None for 'off'
        self._guides = None
        self.last_raw = None  # the frame before denoising, of the last render_current
        # wall seconds spent in the guide pass and the denoiser, summed over render_current calls
        # (inside the frame loop's 'mi_render' phase; render.frameout.run_frames reports them)
        self.phase_seconds = {"guide_pass": 0.0, "denoise": 0.0}
        self.denoise_summary = denoise_summary(self.spec, self._denoiser)
        if self._denoiser is not None:
            # a separate guide pass: the aov integrator wrapped around the path tracer made the
            # whole render ~2x slower here (benchmarks/temporal_noise.py); alone it is ~5 % of a frame
            self._guides = self._mi.load_dict({"type": "aov", "aovs": denoise.AOV_SPEC}, parallel=False)

    def _guide_spp(self) -> int:
        from render.denoise import GUIDE_SPP

        return min(GUIDE_SPP, self.spp)

    def posed_vertices(self, weights: np.ndarray, pose: np.ndarray | None = None,
                       eye_state: np.ndarray | None = None) -> np.ndarray:
        """World vertices for weights (K,) or (n_weights,) (:meth:`FaceModel.deform`), a head pose
        (6,) and an eye state (4,) = blink_l, blink_r (0 open .. 1 closed), gaze_yaw_deg,
        gaze_pitch_deg (:mod:`scenes.eyes`; None = open, looking ahead).

        Returns (N, 3) for a face without an eye rig (the eye state is then only checked);
        with one, (N + E, 3): the face's N vertices (lids posed, kept clear of the eyeballs)
        followed by the E = :attr:`n_eye_vertices` eyeball vertices, for :meth:`set_vertices`."""
        v = self.face.deform(weights)
        R, t = pose_matrix(pose) if pose is not None else (np.eye(3), np.zeros(3))
        if self._eye_rig is None:
            eyes.check_state(eye_state)
            return v if pose is None else v @ R.T + t
        return self._posed_with_eyes(v, R, t, eyes.check_state(eye_state))

    def set_vertices(self, vertices: np.ndarray) -> None:
        """Upload posed vertices: (N, 3), or (N + E, 3) from :meth:`posed_vertices` with an eye rig
        ((N, 3) then shows the eyeballs open and looking ahead, unposed)."""
        mi = self._mi
        vertices = self._set_eye_vertices(vertices)
        for key, (name, vidx, seam_tris) in zip(self._keys, self._parts):
            self.params[key] = mi.Float(vertices[vidx].ravel().astype(np.float32))
            if seam_tris is not None:
                self.params[f"{name}.vertex_normals"] = mi.Float(
                    vertex_normals(vertices, seam_tris)[vidx].ravel().astype(np.float32))
        self.params.update()

    def render(self, vertices: np.ndarray, seed: int) -> np.ndarray:
        """Linear RGB (H, W, 3) float32 for the given world vertices (N, 3)."""
        self.set_vertices(vertices)
        return self.render_current(seed)

    def render_current(self, seed: int) -> np.ndarray:
        """``mi.render`` of the scene as it stands (vertices already set) -> (H, W, 3) float32,
        denoised unless the spec's ``denoise`` is 'off' (the raw frame: :attr:`last_raw`).
        ``seed`` is used when the spec's ``sample_seed`` is 'frame'; with 'fixed' every frame
        is sampled with ``scenes.presets.FIXED_SEED``."""
        import drjit as dr

        if self.sample_seed == "fixed":
            seed = presets.FIXED_SEED
        color = np.array(self._mi.render(self.scene, spp=self.spp, seed=int(seed)), dtype=np.float32)
        self.last_raw = color
        if self._denoiser is None:
            dr.eval()
            return color
        t0 = time.perf_counter()
        g = np.array(self._mi.render(self.scene, integrator=self._guides, spp=self._guide_spp(), seed=int(seed)),
                     dtype=np.float32)  # (H, W, 6): albedo, shading normal
        dr.eval()
        t1 = time.perf_counter()
        out = self._denoiser(color, g[..., :3], g[..., 3:6])
        self.phase_seconds["guide_pass"] += t1 - t0
        self.phase_seconds["denoise"] += time.perf_counter() - t1
        return out


    # ------------------------------------------------------------------ eyes (face.eyes, scans.eyes)
    EYE_PARTS = ("sclera", "iris", "cornea")
    EYE_CONE_DEG = 80.0  # lid vertices kept clear of the eyeball: within this angle of its rest axis

    @property
    def n_eye_vertices(self) -> int:
        """E: the eyeball vertices :meth:`posed_vertices` appends (0 without an eye rig)."""
        return sum(len(a) for arrs in getattr(self, "_eye_local", {}).values() for a in arrs)

    def _eye_shapes(self, iris) -> dict:
        """The eyeball meshes (both eyes per part, left first) and the lid vertices to keep clear."""
        mi, rig, face = self._mi, self._eye_rig, self.face
        rgb = eyes.iris_rgb(iris if iris is not None else rig.iris_rgb)
        self.material_summary["iris_rgb"] = list(rgb)
        self._eye_local, self._eye_normals, out = {}, {}, {}
        r_mean = float(np.mean(rig.radius))
        bsdfs = eyes.materials(rgb, r_mean, mi=mi)
        for part in self.EYE_PARTS:
            meshes = [eyes.eyeball(float(r))[part] for r in rig.radius]
            V = np.concatenate([m[0] for m in meshes])
            T = np.concatenate([meshes[0][2], meshes[1][2] + len(meshes[0][0])])
            uv = np.concatenate([m[3] for m in meshes])
            props = mi.Properties()
            props["bsdf"] = mi.load_dict(bsdfs[part])
            mesh = mi.Mesh(f"eye_{part}", len(V), len(T), props=props, has_vertex_normals=True,
                           has_vertex_texcoords=True)
            mp = mi.traverse(mesh)
            mp["faces"] = mi.UInt32(T.ravel().astype(np.uint32))
            mp["vertex_texcoords"] = mi.Float(uv.ravel().astype(np.float32))
            self._eye_local[part] = [m[0] for m in meshes]
            self._eye_normals[part] = [m[1] for m in meshes]
            P, N = eyes.posed_eyes(rig.center, rig.radius, np.eye(3), np.zeros(3), np.eye(3))[part]
            mp["vertex_positions"] = mi.Float(P.ravel().astype(np.float32))
            mp["vertex_normals"] = mi.Float(N.ravel().astype(np.float32))
            mp.update()
            out[f"eye_{part}"] = mesh
        # lid (skin) vertices near the front of each eye in the neutral face: kept outside the eyeball
        skin = np.unique(face.faces[face.face_part == face.part_names.index("skin")]) \
            if "skin" in face.part_names else np.zeros(0, np.int64)
        cos_cone = np.cos(np.radians(self.EYE_CONE_DEG))
        # clearance per vertex: the margin plus the sag of its longest edge over the cornea's curve
        tri = face.faces[face.face_part == face.part_names.index("skin")] if len(skin) else np.zeros((0, 3), int)
        edge = np.zeros(len(face.vertices))
        for a, b in ((0, 1), (1, 2), (2, 0)):
            ln = np.linalg.norm(face.vertices[tri[:, a]] - face.vertices[tri[:, b]], axis=1)
            np.maximum.at(edge, tri[:, a], ln)
            np.maximum.at(edge, tri[:, b], ln)
        nrm = vertex_normals(face.vertices, tri)
        self._lid_idx, self._lid_margin = [], []
        for e in range(2):
            d = face.vertices[skin] - rig.center[e]
            rho = np.linalg.norm(d, axis=1)
            near = rig.lid_mask(face.vertices, e)[skin]
            # only the lid's outer surface (normal away from the eye): the tucked-in inner surface
            # stays where the template has it (pushing it out would fold it through the outer one)
            outer = (nrm[skin] * d).sum(1) > 0
            idx = skin[near & outer & (d[:, 2] > cos_cone * rho) & (rho > 1e-6)]
            self._lid_idx.append(idx)
            self._lid_margin.append(eyes.LID_MARGIN_MM + edge[idx] ** 2 / (8 * eyes.CORNEA_RADIUS_MM))
        self._blink_close = self._blink_closure(tri)
        return out

    def _blink_closure(self, skin_tris: np.ndarray) -> np.ndarray:
        """(2,) per eye, the factor on the template's closing arc that a closed blink carries the
        lid (:func:`scenes.eyes.blink_travel`): the least from :data:`scenes.eyes.BLINK_OVERCLOSE`
        at which no ray from the front of the eyeball (within :data:`scenes.eyes.COVER_CONE_DEG`
        of its axis) toward a camera of :func:`scenes.eyes.view_directions` leaves between the
        closed lids (Mitsuba ray casts against the skin; all but :data:`scenes.eyes.COVER_TOLERANCE`
        of them), plus one step.

        A template's closed shape, carried onto a fitted face, may stop short of the lower lid:
        the hero face's upper lid margin stops ~1 mm above and in front of the lower lid's, and
        the eyeball (larger in front than the template's, which sat behind that crack) is seen
        through it.  Falls back to the factor that lets the fewest rays out (logged)."""
        mi, rig, face = self._mi, self._eye_rig, self.face
        steps = np.arange(eyes.BLINK_OVERCLOSE, eyes.BLINK_OVERCLOSE_MAX + 1e-9, eyes.BLINK_OVERCLOSE_STEP)
        self._blink_close = np.full(2, steps[0])
        h = hashlib.sha256(repr((steps.tolist(), eyes.COVER_CONE_DEG, eyes.COVER_TOLERANCE, eyes.VIEW_YAWS_DEG,
                                 eyes.VIEW_PITCHES_DEG, eyes.LID_MARGIN_MM, self.EYE_CONE_DEG,
                                 rig.shape_names)).encode())
        for a in (face.vertices, skin_tris, rig.center, rig.radius, rig.shape_vertex, rig.shapes):
            h.update(np.ascontiguousarray(a).tobytes())
        key = h.hexdigest()
        if key in _BLINK_CLOSE_CACHE:  # the same face and rig in this process: ~0.1-1 s of ray casts saved
            return _BLINK_CLOSE_CACHE[key].copy()
        # the whole skin: a ray that meets the nose after passing the lids is not seen by that camera;
        # the triangles a blink moves in a mesh of their own (the rest is not rebuilt per step)
        moving = np.zeros(len(face.vertices), bool)
        moving[rig.shape_vertex] = True
        for idx in self._lid_idx:
            moving[idx] = True
        meshes = {}
        for name, sel in (("still", ~moving[skin_tris].any(1)), ("lids", moving[skin_tris].any(1))):
            tris = skin_tris[sel]
            if len(tris) == 0:
                continue
            vidx = np.unique(tris)
            local = np.full(len(face.vertices), -1, np.int64)
            local[vidx] = np.arange(len(vidx))
            mesh = mi.Mesh(name, len(vidx), len(tris), props=mi.Properties(), has_vertex_normals=False)
            mp = mi.traverse(mesh)
            mp["faces"] = mi.UInt32(local[tris].ravel().astype(np.uint32))
            mp["vertex_positions"] = mi.Float(face.vertices[vidx].ravel().astype(np.float32))
            mp.update()
            meshes[name] = mesh
            if name == "lids":
                lid_vidx = vidx
        if "lids" not in meshes:
            return self._blink_close
        scene = mi.load_dict({"type": "scene", **meshes})
        sp = mi.traverse(scene)
        pos_key = [k for k in sp.keys() if k.startswith("lids") and k.endswith("vertex_positions")][0]
        # rays: front eyeball points (rest gaze) x camera directions leaving the eyeball's surface
        views = eyes.view_directions()
        cos_cone = np.cos(np.radians(eyes.COVER_CONE_DEG))
        org, D, eye_of = [], [], []
        for e in range(2):
            m = eyes.eyeball(float(rig.radius[e]))
            P = np.concatenate([m["sclera"][0], m["cornea"][0]])
            Nn = np.concatenate([m["sclera"][1], m["cornea"][1]])
            keep = P[:, 2] > cos_cone * np.linalg.norm(P, axis=1)
            P, Nn = P[keep] + rig.center[e], Nn[keep]
            out_ = Nn @ views.T > 0.05  # rays into the eyeball are hidden by it
            pi, vi = np.nonzero(out_)
            org.append(P[pi])
            D.append(views[vi])
            eye_of.append(np.full(len(pi), e))
        org, D, eye_of = np.concatenate(org), np.concatenate(D), np.concatenate(eye_of)
        ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.ascontiguousarray(org[:, i], np.float32)) for i in range(3)]),
                       mi.Vector3f(*[mi.Float(np.ascontiguousarray(D[:, i], np.float32)) for i in range(3)]))
        allowed = [eyes.COVER_TOLERANCE * np.sum(eye_of == e) for e in range(2)]
        first = [None, None]  # per eye, the first step whose closed lids let (all but a few) no ray out
        escaped = []
        for f in steps:  # upward from the least: far past closure the lid margins part again
            self._blink_close = np.full(2, f)
            V = self._posed_with_eyes(face.vertices, np.eye(3), np.zeros(3), np.array([1.0, 1.0, 0.0, 0.0]))
            sp[pos_key] = mi.Float(V[lid_vidx].ravel().astype(np.float32))
            sp.update()
            hit = np.array(scene.ray_intersect_preliminary(ray).is_valid(), dtype=bool)
            escaped.append([int(np.sum(~hit & (eye_of == e))) for e in range(2)])
            for e in range(2):
                if first[e] is None and escaped[-1][e] <= allowed[e]:
                    first[e] = len(escaped) - 1
            if None not in first:
                break
        escaped = np.array(escaped)
        close = np.empty(2)
        for e in range(2):
            if first[e] is not None:  # one step more: views between the sampled ones
                close[e] = steps[min(first[e] + 1, len(steps) - 1)]
            else:
                k = int(np.argmin(escaped[:, e]))
                close[e] = steps[k]
                log.warning("eye %d: the closed lids leave %d of %d eyeball rays uncovered even at blink "
                            "over-closure %.2f (the least found); the eyeball may show through closed lids",
                            e, escaped[k, e], int(np.sum(eye_of == e)), steps[k])
        log.debug("blink over-closure per eye %s (uncovered rays per step %s)", close.tolist(), escaped.tolist())
        _BLINK_CLOSE_CACHE[key] = close.copy()
        return close

    def _posed_with_eyes(self, v: np.ndarray, R: np.ndarray, t: np.ndarray, state: np.ndarray) -> np.ndarray:
        rig = self._eye_rig
        v = v.copy()
        w = rig.weights(state)
        sub = v[rig.shape_vertex]
        look = [k for k, n in enumerate(rig.shape_names) if not n.startswith("blink")]
        sub += np.tensordot(w[look], rig.shapes[look], axes=1)
        for k, name in enumerate(rig.shape_names):  # a blink moves the lid along an arc about the eye
            if name.startswith("blink") and w[k] > 0:
                side = 0 if name.endswith("_l") else 1
                c = rig.center[side]
                sub = c + eyes.arc_blend(sub - c, sub - c + rig.shapes[k],
                                         float(eyes.blink_travel(w[k], self._blink_close[side])))
        v[rig.shape_vertex] = sub
        R_eye = eyes.gaze_rotation(state[2], state[3])
        gaze = R_eye[:, 2]
        # the lids' outer surface clear of the whole eyeball (globe and cornea's bulge), not only of
        # the cornea: the rendered eyeball is not the template's (the hero face's lower lid margin and
        # canthi sat up to ~1.4 mm inside its globe, the sclera showing through the closed lids);
        # the tucked-in inner surface is left where it is (see _eye_shapes)
        for e, idx in enumerate(self._lid_idx):
            d = v[idx] - rig.center[e]
            rho = np.linalg.norm(d, axis=1)
            dirs = d / np.maximum(rho, 1e-9)[:, None]
            need = eyes.surface_distance(dirs, gaze, float(rig.radius[e])) + self._lid_margin[e]
            push = rho < need
            v[idx[push]] = rig.center[e] + dirs[push] * need[push, None]
        posed = eyes.posed_eyes(rig.center, rig.radius, R, t, R_eye)
        return np.concatenate([v @ R.T + t] + [posed[p][0] for p in self.EYE_PARTS])

    def _set_eye_vertices(self, vertices: np.ndarray) -> np.ndarray:
        """Upload the eyeball rows of ``vertices`` (normals: each eye's rigid motion, recovered
        from its rows); returns the face's N rows."""
        N = len(self.face.vertices)
        vertices = np.asarray(vertices, dtype=np.float64)
        E = self.n_eye_vertices
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) not in (N, N + E):
            raise AvstimError(f"vertices have shape {vertices.shape}; expected ({N}, 3)"
                              + (f" or ({N + E}, 3) with the eyeballs (FaceRenderer.posed_vertices)" if E else ""))
        if self._eye_rig is None:
            return vertices
        if len(vertices) == N:  # the face alone: eyes open, looking ahead, unposed
            vertices = self._posed_with_eyes(vertices, np.eye(3), np.zeros(3), np.zeros(4))
        mi, k = self._mi, N
        for part in self.EYE_PARTS:
            P_all, N_all = [], []
            for loc, nrm in zip(self._eye_local[part], self._eye_normals[part]):
                P = vertices[k:k + len(loc)]
                k += len(loc)
                # rigid motion local -> world (Kabsch): rotate the analytic normals with it
                lc, pc = loc.mean(0), P.mean(0)
                U, _, Wt = np.linalg.svd((loc - lc).T @ (P - pc))
                D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Wt.T @ U.T))])
                Rw = Wt.T @ D @ U.T
                P_all.append(P)
                N_all.append(nrm @ Rw.T)
            self.params[f"eye_{part}.vertex_positions"] = mi.Float(np.concatenate(P_all).ravel().astype(np.float32))
            self.params[f"eye_{part}.vertex_normals"] = mi.Float(np.concatenate(N_all).ravel().astype(np.float32))
        return vertices[:N]
