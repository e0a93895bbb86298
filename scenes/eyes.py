"""Eyeballs for rendering: geometry, procedural iris/sclera textures, materials, posing.

Each eye is three meshes in an *eye frame* (origin at the eyeball centre, looking along
+z, mm), placed per frame by the head pose and the eye's own rotation:

* **sclera**: the globe, a sphere of the face model's eye radius, open at the limbus;
* **iris**: a flat disc across the globe 3.0 mm behind the corneal apex (the anterior
  chamber depth of the adult eye, ~3 mm), textured with the iris (radial fibres,
  collarette, a dark limbal ring; colour a parameter) and the pupil;
* **cornea**: a smooth ``dielectric`` cap (IOR 1.376) of radius of curvature 7.8 mm
  meeting the globe at the limbus (radius 6.0 mm), so the iris is seen refracted through it
  and the key light leaves a sharp, wet highlight on it.  The aqueous humour (n = 1.336)
  is not a separate medium: the one interface carries the cornea's index.

Anatomical values (adult human eye): corneal radius of curvature 7.8 mm, corneal refractive
index 1.376, horizontal visible iris diameter ~11.8 mm, anterior chamber depth ~3 mm
(Atchison & Smith, *Optics of the Human Eye*, 2000, ch. 2; Le Grand's schematic eye).

Gaze (``eye_state[2:4]`` = yaw, pitch deg) uses the head pose's convention: the rotation
``Rotation.from_euler("xyz", [pitch, yaw, 0])`` in the GRID head frame, reflected into the
model frame as :func:`render.frames.pose_matrix` does (positive pitch turns the gaze down,
positive yaw toward the subject's right, like positive head rx / ry).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.spatial.transform import Rotation

from render.errors import AvstimError

CORNEA_IOR = 1.376
CORNEA_RADIUS_MM = 7.8
LIMBUS_RADIUS_MM = 6.0
IRIS_RADIUS_MM = 5.9
CHAMBER_DEPTH_MM = 3.0
PUPIL_RADIUS_MM = 1.8  # a pupil of 3.6 mm: photopic viewing of a lit room
# linear-RGB iris base colours (stroma albedo, roughly: the melanin density sets the hue)
IRIS_COLORS = {
    "brown": (0.16, 0.075, 0.03),
    "hazel": (0.22, 0.14, 0.05),
    "green": (0.13, 0.17, 0.07),
    "blue": (0.10, 0.16, 0.25),
    "grey": (0.15, 0.16, 0.17),
}
DEFAULT_IRIS = "brown"
SCLERA_RGB = (0.62, 0.58, 0.53)  # limbus side; toward the periphery it turns slightly pink
SCLERA_EDGE_RGB = (0.60, 0.46, 0.42)
SCLERA_ROUGHNESS = 0.2
# a closed blink carries the lid past the template's closed shape (a factor on its closing arc,
# blink_travel), so that the upper and lower lid margins overlap instead of meeting edge to edge
# (a crack a view can see the eyeball through).  How far is the face's own: the renderer takes the
# least factor from BLINK_OVERCLOSE up to BLINK_OVERCLOSE_MAX (in BLINK_OVERCLOSE_STEP) at which the
# closed lids cover the eyeball's front (COVER_CONE_DEG) from every view of VIEW_YAWS_DEG x
# VIEW_PITCHES_DEG (all but COVER_TOLERANCE of the rays), plus one step
# (render.frames.FaceRenderer._blink_closure).  A face whose template blink closes (MakeHuman) stays
# near the least (1.10); one whose carried-over blink stops short of the lower lid (the hero face,
# ~1 mm) is carried further (1.22).
BLINK_OVERCLOSE = 1.08
BLINK_OVERCLOSE_MAX = 1.5
BLINK_OVERCLOSE_STEP = 0.02
VIEW_YAWS_DEG = (-60.0, -45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0, 60.0)
VIEW_PITCHES_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)
COVER_CONE_DEG = 60.0  # the eyeball's front that closed lids must cover: within this angle of its axis
# rays (of an eye's) that may still leave between closed lids: a grazing ray or two through a canthus
# (MakeHuman's medial canthus at 45 deg lets one out until an over-closure of 1.18, which already
# pushes its upper lid margin out through the lower lid, a visible fold)
COVER_TOLERANCE = 1e-4
LID_MARGIN_MM = 0.25  # clearance kept between a lid vertex and the eyeball surface
STATE_NAMES = ("blink_l", "blink_r", "gaze_yaw_deg", "gaze_pitch_deg")
S_GRID = np.diag([-1.0, 1.0, 1.0])  # the GRID <-> model reflection (scans.facemodel.GRID_TO_MODEL)


def iris_rgb(color) -> tuple[float, float, float]:
    """A named iris colour (:data:`IRIS_COLORS`) or a linear RGB triple in [0, 1]."""
    if isinstance(color, str):
        if color not in IRIS_COLORS:
            raise AvstimError(f"iris colour {color!r} is not known; use one of {', '.join(IRIS_COLORS)} "
                              "or a linear RGB triple")
        return IRIS_COLORS[color]
    rgb = np.asarray(color, dtype=np.float64)
    if rgb.shape != (3,) or not np.isfinite(rgb).all() or rgb.min() < 0 or rgb.max() > 1:
        raise AvstimError(f"iris colour {np.asarray(color).tolist()!r}: expected a name "
                          f"({', '.join(IRIS_COLORS)}) or a linear RGB triple in [0, 1]")
    return tuple(float(x) for x in rgb)


@functools.lru_cache(maxsize=None)
def dimensions(radius: float) -> dict:
    """Eye-frame dimensions (mm) for a globe of ``radius``: limbus radius and height, cornea
    centre and radius, apex, iris plane and the iris disc radius (to the globe's wall)."""
    r = float(radius)
    if not (5.0 <= r <= 30.0):
        raise AvstimError(f"eye radius {r:.3g} mm is out of range (5..30 mm; a human eye is ~12 mm)")
    rl = min(LIMBUS_RADIUS_MM, 0.55 * r)
    zl = math.sqrt(r * r - rl * rl)
    rc = max(CORNEA_RADIUS_MM * rl / LIMBUS_RADIUS_MM, rl * 1.05)
    zc = zl - math.sqrt(rc * rc - rl * rl)
    apex = zc + rc
    zi = apex - CHAMBER_DEPTH_MM * rl / LIMBUS_RADIUS_MM
    zi = min(zi, zl - 0.2)
    wall = math.sqrt(max(r * r - zi * zi, rl * rl))
    return {"radius": r, "limbus_r": rl, "limbus_z": zl, "cornea_r": rc, "cornea_z": zc, "apex": apex,
            "iris_z": zi, "iris_wall_r": wall, "iris_r": IRIS_RADIUS_MM * rl / LIMBUS_RADIUS_MM,
            "pupil_r": PUPIL_RADIUS_MM * rl / LIMBUS_RADIUS_MM}


def _grid_tris(n_rings: int, n_seg: int, offset: int = 0) -> np.ndarray:
    """Triangles of a ring grid (n_rings rings of n_seg vertices, ring i then i+1)."""
    i, j = np.meshgrid(np.arange(n_rings - 1), np.arange(n_seg), indexing="ij")
    a = i * n_seg + j
    b = i * n_seg + (j + 1) % n_seg
    c = (i + 1) * n_seg + j
    d = (i + 1) * n_seg + (j + 1) % n_seg
    t = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return (t + offset).astype(np.int64)


@functools.lru_cache(maxsize=None)
def eyeball(radius: float, n_seg: int = 64) -> dict:
    """The three meshes of one eye in the eye frame: {part: (vertices (n, 3), normals (n, 3),
    triangles (f, 3), uv (n, 2))} for part in ('sclera', 'iris', 'cornea').  Normals point
    out of the eye (the cornea's outward, so the dielectric's outside is the air); the sclera
    and cornea share the limbus ring's positions (no crack).  Read-only arrays (cached)."""
    d = dimensions(radius)
    r, rl, zl = d["radius"], d["limbus_r"], d["limbus_z"]
    phi = 2 * np.pi * np.arange(n_seg) / n_seg
    cos_p, sin_p = np.cos(phi), np.sin(phi)

    def rings(rad, z):  # (R,) ring radii and heights -> (R * n_seg, 3)
        return np.stack([np.outer(rad, cos_p), np.outer(rad, sin_p), np.outer(z, np.ones(n_seg))], -1).reshape(-1, 3)

    out = {}
    # sclera: polar angle from the limbus to the back pole (denser toward the front)
    th_l = math.atan2(rl, zl)
    th = th_l + (math.pi - 1e-3 - th_l) * np.linspace(0, 1, 40) ** 1.3
    # behind 110 deg from the front the globe is inside the orbit (never seen, and the lids' cone
    # check stops at COVER_CONE_DEG): 4 rings to the back pole instead of 15 (fewer triangles
    # for the per-frame BVH rebuild; the visible rings are unchanged)
    front = th[th < math.radians(110.0)]
    th = np.r_[front, np.linspace(front[-1], math.pi - 1e-3, 5)[1:]]
    V = rings(r * np.sin(th), r * np.cos(th))
    N = V / np.linalg.norm(V, axis=1, keepdims=True)
    T = _grid_tris(len(th), n_seg)
    uv = np.c_[np.tile(np.arange(n_seg) / n_seg, len(th)), np.repeat((th - th_l) / (math.pi - th_l), n_seg)]
    out["sclera"] = (V, N, T, uv)
    # cornea: cap of the cornea sphere from the apex to the limbus (ring 0 is a tiny ring at the apex)
    rc, zc = d["cornea_r"], d["cornea_z"]
    al = math.atan2(rl, zl - zc)
    a = np.r_[1e-3, al * np.linspace(0, 1, 16)[1:]]
    Vc = rings(rc * np.sin(a), zc + rc * np.cos(a))
    Vc[-n_seg:] = V[:n_seg]  # the limbus ring: the sclera's first ring exactly
    Nc = (Vc - [0, 0, zc]) / rc
    Tc = _grid_tris(len(a), n_seg)
    apex = np.array([[0.0, 0.0, d["apex"]]])
    fan = np.stack([np.zeros(n_seg, np.int64), 1 + np.arange(n_seg), 1 + (np.arange(n_seg) + 1) % n_seg], -1)
    Vc = np.r_[apex, Vc]
    Nc = np.r_[[[0.0, 0.0, 1.0]], Nc]
    Tc = np.r_[fan, Tc + 1]
    uvc = np.c_[np.r_[0.0, np.tile(np.arange(n_seg) / n_seg, len(a))], np.r_[0.0, np.repeat(a / al, n_seg)]]
    out["cornea"] = (Vc, Nc, Tc, uvc)
    # iris: flat disc (to the globe's wall, so no gap at its rim), planar uv over [-wall, wall]^2
    wall, zi = d["iris_wall_r"], d["iris_z"]
    # a flat disc with planar uv and one normal: 3 rings shade exactly as 23 did (positions, uv and
    # normal are linear over each triangle either way), with a ninth of the triangles (320, was 2880)
    rad = wall * np.linspace(0, 1, 4)[1:]
    Vi = np.r_[[[0.0, 0.0, zi]], rings(rad, np.full(len(rad), zi))]
    Ni = np.tile([0.0, 0.0, 1.0], (len(Vi), 1))
    fan = np.stack([np.zeros(n_seg, np.int64), 1 + np.arange(n_seg), 1 + (np.arange(n_seg) + 1) % n_seg], -1)
    Ti = np.r_[fan, _grid_tris(len(rad), n_seg, 1)]
    uvi = np.c_[0.5 + Vi[:, 0] / (2 * wall), 0.5 - Vi[:, 1] / (2 * wall)]
    out["iris"] = (Vi, Ni, Ti, uvi)
    for part in out.values():
        for arr in part:
            arr.setflags(write=False)
    return out


def surface_distance(dirs: np.ndarray, gaze: np.ndarray, radius: float) -> np.ndarray:
    """(n,) distance from the eye centre to the eyeball's outer surface (globe or cornea)
    along unit directions ``dirs`` (n, 3), for the eye looking along unit ``gaze`` (3,)."""
    d = dimensions(radius)
    cz = np.asarray(gaze, np.float64) * d["cornea_z"]
    b = dirs @ cz
    disc = b * b - cz @ cz + d["cornea_r"] ** 2
    t = b + np.sqrt(np.maximum(disc, 0.0))
    return np.maximum(d["radius"], np.where(disc > 0, t, 0.0))


def arc_blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """(n, 3) points a fraction ``w`` of the way from ``a`` to ``b`` (n, 3), offsets from an eye
    centre, along arcs about it (direction slerped, distance interpolated): a lid closing by a
    linear blend would cut through the eyeball on its way (the chord dips inside the sphere);
    along the arc it stays outside whenever both ends are."""
    ra, rb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    da, db = a / np.maximum(ra, 1e-9)[:, None], b / np.maximum(rb, 1e-9)[:, None]
    th = np.arccos(np.clip((da * db).sum(1), -1.0, 1.0))
    small = th < 1e-4
    st = np.where(small, 1.0, np.sin(th))
    fa = np.where(small, 1 - w, np.sin((1 - w) * th) / st)
    fb = np.where(small, w, np.sin(w * th) / st)
    d = fa[:, None] * da + fb[:, None] * db
    d /= np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
    return d * ((1 - w) * ra + w * rb)[:, None]


def blink_travel(w, overclose: float):
    """Fraction of the template's closing arc a blink weight ``w`` (0 open .. 1 closed) carries
    the lid: ``w + (overclose - 1) w^2``, the template's own shape for small blinks, growing to
    ``overclose`` at closure (monotonic for overclose >= 1)."""
    w = np.asarray(w, np.float64)
    return w + (float(overclose) - 1.0) * w * w


def view_directions(yaws_deg=VIEW_YAWS_DEG, pitches_deg=VIEW_PITCHES_DEG) -> np.ndarray:
    """(n, 3) unit directions toward cameras about a face looking along model +z: the head-pose
    convention's yaw and pitch (:func:`gaze_rotation`) of the +z axis."""
    return np.array([gaze_rotation(y, p)[:, 2] for y in yaws_deg for p in pitches_deg])


def gaze_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """3x3 model-frame eye rotation for a gaze (yaw, pitch) deg in the head pose's convention."""
    R = Rotation.from_euler("xyz", [float(pitch_deg), float(yaw_deg), 0.0], degrees=True).as_matrix()
    return S_GRID @ R @ S_GRID


def check_state(eye_state) -> np.ndarray:
    """``eye_state`` (4,) = blink_l, blink_r (0 open .. 1 closed), gaze_yaw_deg, gaze_pitch_deg;
    None -> eyes open, looking ahead."""
    if eye_state is None:
        return np.zeros(4)
    s = np.asarray(eye_state, dtype=np.float64)
    if s.shape != (4,) or not np.isfinite(s).all():
        raise AvstimError(f"eye state has shape {s.shape} (or NaN); expected finite (4,) = {', '.join(STATE_NAMES)}")
    if s[:2].min() < -1e-6 or s[:2].max() > 1 + 1e-6:
        raise AvstimError(f"eye state blinks {s[:2].tolist()} are outside 0 (open) .. 1 (closed)")
    if np.abs(s[2:]).max() > 60:
        raise AvstimError(f"eye state gaze {s[2:].tolist()} deg: beyond the eye's range (|angle| <= 60 deg)")
    s[:2] = np.clip(s[:2], 0.0, 1.0)
    return s


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


@functools.lru_cache(maxsize=16)
def iris_texture(rgb: tuple, radius: float, size: int = 256, seed: int = 7) -> np.ndarray:
    """(size, size, 3) float32 linear albedo of the iris disc (planar uv of :func:`eyeball`'s
    iris): pupil, pupillary zone, collarette, radial stroma fibres and crypts, a dark limbal
    ring, and beyond the limbus (hidden under the sclera) a dark rim.  Deterministic."""
    d = dimensions(radius)
    wall, ri, rp, rl = d["iris_wall_r"], d["iris_r"], d["pupil_r"], d["limbus_r"]
    g = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(g * wall, -g * wall)
    rho, ang = np.hypot(x, y), np.arctan2(y, x)
    rng = np.random.default_rng(seed)
    s = (rho - rp) / max(ri - rp, 1e-6)  # 0 at the pupil edge, 1 at the iris rim
    fib = np.zeros_like(rho)
    for n in (23, 37, 61, 89, 131):  # radial fibres: angular noise, slowly twisting outward
        ph = rng.uniform(0, 2 * np.pi, 3)
        fib += np.cos(n * ang + ph[0] + 0.8 * np.sin(3 * s + ph[1])) * (0.5 + 0.5 * np.cos(2 * ang + ph[2]))
    fib /= 5.0
    crypt = np.zeros_like(rho)
    for _ in range(28):  # dark stromal crypts near the collarette
        a0, s0 = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 0.75)
        da = np.angle(np.exp(1j * (ang - a0)))
        crypt += np.exp(-((da * (rp + s0 * (ri - rp)) / 0.35) ** 2 + ((s - s0) / 0.08) ** 2))
    base = np.asarray(rgb, np.float64)
    light = np.clip(base * 1.8 + 0.03, 0, 1)  # the collarette/stroma highlights are paler
    collar = np.exp(-((s - 0.32) / 0.07) ** 2)
    inner = base * 0.75
    col = np.where((s < 0.32)[..., None], inner, base)
    col = col * (1 + 0.35 * fib[..., None]) + (light - base) * 0.6 * collar[..., None]
    col = col * (1 - 0.5 * np.clip(crypt, 0, 1)[..., None])
    col = col * (1 - 0.75 * _smoothstep(0.8 * ri, rl, rho))[..., None]  # limbal ring
    rim = np.array([0.02, 0.02, 0.02])
    col = np.where((rho > rl)[..., None], rim, col)
    pupil = _smoothstep(rp - 0.08, rp + 0.08, rho)[..., None]
    col = 0.008 * (1 - pupil) + col * pupil
    return np.clip(col, 0.0, 1.0).astype(np.float32)


def sclera_texture(size: int = 64) -> np.ndarray:
    """(size, 4, 3) float32 linear albedo along the sclera's polar uv (v = 0 at the limbus):
    white near the cornea, pinker toward the fornix where the conjunctival vessels are."""
    v = (np.arange(size) + 0.5) / size
    t = _smoothstep(0.05, 0.45, v)[:, None]
    col = (1 - t) * np.asarray(SCLERA_RGB) + t * np.asarray(SCLERA_EDGE_RGB)
    return np.repeat(col[:, None, :], 4, axis=1).astype(np.float32)


def materials(rgb, radius: float, *, mi) -> dict:
    """``mi.load_dict`` inputs {part: dict} for the sclera, iris and cornea (textures built in memory)."""
    tex = lambda a: {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(a)), "raw": True,  # noqa: E731
                     "filter_type": "bilinear", "wrap_mode": "clamp"}
    return {
        "sclera": {"type": "principled", "base_color": tex(sclera_texture()), "roughness": SCLERA_ROUGHNESS,
                   "specular": 0.5},
        "iris": {"type": "diffuse", "reflectance": tex(iris_texture(tuple(rgb), float(radius)))},
        "cornea": {"type": "dielectric", "int_ior": CORNEA_IOR, "ext_ior": 1.0},
    }


def posed_eyes(centers: np.ndarray, radii: np.ndarray, R_head: np.ndarray, t_head: np.ndarray,
               R_eye: np.ndarray, n_seg: int = 64) -> dict:
    """World positions and normals of both eyes: {part: (positions (2n, 3), normals (2n, 3))},
    left eye's vertices first.  centers (2, 3) model-frame mm, radii (2,), head pose (R, t),
    R_eye (3, 3) model-frame eye rotation (the same for both eyes)."""
    out = {}
    for part in ("sclera", "iris", "cornea"):
        P, N = [], []
        for e in range(2):
            V, Nl, _, _ = eyeball(float(radii[e]), n_seg)[part]
            R = R_head @ R_eye
            P.append(V @ R.T + (R_head @ centers[e] + t_head))
            N.append(Nl @ R.T)
        out[part] = (np.concatenate(P), np.concatenate(N))
    return out
