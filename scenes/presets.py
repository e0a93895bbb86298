"""Scene presets as plain, JSON-able dicts, turned into ``mi.load_dict`` input by
:func:`mitsuba_dict` (like Mitsuba's ``cornell_box()``): tests and jobs can tweak any
field before loading.

Units: millimetres.  The head's model frame (origin at the nose bridge, +y up, +z toward
the camera) is placed at the world origin.  Emitter radiance is relative: frames are
exposed so that a Lambertian white card at the face (see :func:`reference_white`)
reaches the display's white.

Presets
-------
``perception``: frontal, even lighting (two large soft boxes at +-35 deg plus a top
fill), plain mid-grey background, the face filling the frame — the usual framing of
audiovisual speech studies.
``studio``: key + fill + rim area lights of physical size, neutral backdrop, looser
head-and-shoulders framing.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from render.errors import AvstimError

SENSOR_WIDTH_MM = 36.0  # full-frame sensor; focal lengths are full-frame equivalents


def _light(name, position, size_mm, radiance, target=(0.0, -40.0, 0.0)):
    return {"name": name, "position": list(position), "target": list(target),
            "size_mm": list(size_mm), "radiance": list(radiance)}


_BASE = {
    "width": 320, "height": 240, "spp": 12, "fps": 25.0,
    # Sampler and emitter-sampling defaults from benchmarks/render_vs_cycles.py (head scene,
    # 160x120, RMSE vs a 1024-spp reference, llvm_ad_rgb, 2026-12-14): at 16 spp RMSE was
    # independent 0.052, stratified 0.022, ldsampler 0.019, multijitter 0.017 (0.016 with the
    # ambient's sampling weight at 0.1); CPU time to reach the independent sampler's 64-spp
    # error: multijitter 0.18-0.19x, stratified 0.28x.  multijitter also takes any spp
    # (stratified/ldsampler round to squares / powers of 2).  16 spp multijitter has lower
    # error than 64 spp independent, hence spp 16 (raw).  Denoised, 12 since 2026-12-23 (with
    # max_depth 4, OIDN 'fast' and 2-spp guides (1 before the last change of 2026-12-23),
    # nearest-texel skin maps where minified (texture_filter below): the demo 1.33-1.48x the time
    # of the demo before the hero face over 17 rounds, benchmarks/demo_time.py and README; quality from
    # benchmarks/temporal_noise.py, docs/denoising.md: FLIP vs 1024 spp 0.0307 against 0.0262 for
    # 16 spp / depth 5 / 'high' / 4-spp guides and 0.0361 for raw 16-spp frames).  Against Blender
    # Cycles 3.4.1 (Debian, CPU,
    # same mesh/camera/lights, 2026-12-16, same benchmark, error relative to each renderer's
    # own 1024-spp reference): CPU time to reach Cycles' 64-spp RMSE was 0.43x Cycles' for
    # multijitter with the ambient weight 0.1 (the default), 0.55x with weight 1, 0.46x
    # stratified, 6.2x independent.
    # max_depth 4 (5 until 2026-12-23): the camera ray and three bounces, what an iris behind the
    # dielectric cornea needs (camera -> cornea -> iris -> cornea -> light); the 5th segment bought
    # nothing measurable (benchmarks/temporal_noise.py, hero face, 12 spp + OIDN fast, 2026-12-23,
    # docs/denoising.md: FLIP vs 1024 spp 0.0303 against 0.0302, close-ups within 0.001) for 4 % of
    # the CPU time
    "max_depth": 4, "sampler": "multijitter",
    # path depth at which Russian roulette starts ending paths of low throughput (Mitsuba's
    # 'rr_depth', its default 5: off at max_depth 4).  Lower values end most paths through the
    # eye's cornea at the dark iris (rr_depth 2: the iris close-up's FLIP 0.0853 against 0.0704,
    # blotches the denoiser cannot remove), so roulette is not used to save time here
    "rr_depth": 5,
    "camera": {"distance_mm": 700.0, "focal_mm": 85.0, "target": [0.0, -38.0, 0.0], "height_mm": 0.0},
    "background": {"reflectance": [0.18, 0.18, 0.18], "distance_mm": 450.0, "size_mm": 4000.0},
    "environment": 0.02,  # dim uniform ambient (room bounce), relative radiance
    # share of next-event (emitter) samples spent on the dim ambient, relative to the area lights
    # (Mitsuba's emitter 'sampling_weight'); see benchmarks/render_vs_cycles.py
    "environment_sampling_weight": 0.1,
    # denoiser (render.denoise): 'oidn' (Intel Open Image Denoise, albedo + normal guides) or
    # 'off' (raw path-traced frames).  benchmarks/temporal_noise.py (still face, 320x240, 24
    # frames, 2026-12-19; docs/denoising.md): 16 spp + oidn with a seed per frame: temporal SD
    # 0.73 code values on the face, 0.25 on the backdrop (raw 16 spp: 5.53, 2.45), FLIP vs a
    # 1024-spp reference 0.0214 (raw 0.0357), 1.37x raw 16 spp's CPU time
    "denoise": "oidn",
    # OIDN's network size ('high' | 'balanced' | 'fast'; see spp above for what 'fast' costs)
    "denoise_quality": "fast",
    # 'fixed': every frame is path traced with the same sample seed (FIXED_SEED), so the error
    # left after denoising is the same from frame to frame (no flicker; Blender Cycles'
    # default, its seed is not animated); 'frame': a new seed per frame (the stimulus rule
    # render.frames.frame_seed), independent noise in every frame
    "sample_seed": "fixed",
    # skin-map lookups (render.texfilter): 'auto' takes the nearest texel where the frame minifies
    # a map MINIFIED_TEXELS x or more (the pixel's samples already average over its texels;
    # 0.91x the path-tracing time at the demo's size), bilinear elsewhere; or 'bilinear' / 'nearest'
    "texture_filter": "auto",
}
SAMPLE_SEEDS = ("fixed", "frame")
FIXED_SEED = 0

PRESETS = {
    "perception": {
        **_BASE,
        "camera": {"distance_mm": 620.0, "focal_mm": 100.0, "target": [0.0, -38.0, 0.0], "height_mm": 0.0},
        "lights": [
            _light("left", (-420.0, 60.0, 600.0), (500.0, 500.0), (1.0, 1.0, 1.0)),
            _light("right", (420.0, 60.0, 600.0), (500.0, 500.0), (1.0, 1.0, 1.0)),
            _light("top", (0.0, 650.0, 300.0), (500.0, 300.0), (0.5, 0.5, 0.5)),
        ],
    },
    "studio": {
        **_BASE,
        "camera": {"distance_mm": 1100.0, "focal_mm": 85.0, "target": [0.0, -70.0, 0.0], "height_mm": 0.0},
        "lights": [
            _light("key", (-600.0, 350.0, 700.0), (600.0, 600.0), (1.6, 1.55, 1.5)),
            _light("fill", (700.0, 0.0, 800.0), (900.0, 900.0), (0.35, 0.36, 0.38)),
            _light("rim", (250.0, 450.0, -600.0), (300.0, 600.0), (1.2, 1.2, 1.25)),
        ],
        "background": {"reflectance": [0.25, 0.25, 0.25], "distance_mm": 700.0, "size_mm": 5000.0},
    },
}


def get(name: str, **overrides) -> dict:
    """A deep copy of preset ``name`` with top-level ``overrides`` applied and checked."""
    if name not in PRESETS:
        raise AvstimError(f"scene preset {name!r} is not known; valid names: {', '.join(sorted(PRESETS))}")
    spec = copy.deepcopy(PRESETS[name])
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in spec:
            raise AvstimError(f"scene preset {name!r} has no field {key!r}; valid fields: {', '.join(sorted(spec))}")
        spec[key] = value
    spec["name"] = name
    validate(spec)
    return spec


def validate(spec: dict) -> None:
    for key in ("width", "height", "spp", "max_depth", "rr_depth"):
        v = spec.get(key, 1 if key in ("max_depth", "rr_depth") else None)
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise AvstimError(f"scene field '{key}' is {v!r}; it must be a positive integer")
    if not (isinstance(spec.get("fps"), (int, float)) and spec["fps"] > 0):
        raise AvstimError(f"scene field 'fps' is {spec.get('fps')!r}; it must be a positive number")
    if spec["sampler"] not in ("independent", "stratified", "multijitter", "ldsampler"):
        raise AvstimError(f"scene field 'sampler' is {spec['sampler']!r}; use stratified, multijitter, "
                          "ldsampler or independent")
    check_denoise(denoise_method(spec))
    if denoise_quality(spec) not in DENOISE_QUALITIES:
        raise AvstimError(f"scene field 'denoise_quality' is {spec['denoise_quality']!r}; use one of "
                          f"{', '.join(DENOISE_QUALITIES)} (OIDN's network: 'high' the largest, 'fast' the smallest)")
    texture_filter(spec)
    if sample_seed_mode(spec) not in SAMPLE_SEEDS:
        raise AvstimError(f"scene field 'sample_seed' is {spec['sample_seed']!r}; use 'fixed' (the same sample "
                          "seed every frame: no flicker) or 'frame' (a new seed per frame)")


TEXTURE_FILTERS = ("auto", "bilinear", "nearest")
MINIFIED_TEXELS = 2.0  # texels per pixel (along a side) from which 'auto' takes the nearest texel


def texture_filter(spec: dict) -> str:
    """The spec's ``texture_filter`` (checked); a spec without the field was rendered 'bilinear'."""
    value = spec.get("texture_filter", "bilinear")
    if value not in TEXTURE_FILTERS:
        raise AvstimError(f"scene field 'texture_filter' is {value!r}; use one of {', '.join(TEXTURE_FILTERS)} "
                          f"('auto': the nearest texel where the frame minifies a skin map {MINIFIED_TEXELS:g}x "
                          "or more, else bilinear)")
    return value


DENOISE_METHODS = ("oidn", "off")  # render.denoise implements them
DENOISE_QUALITIES = ("high", "balanced", "fast")  # OIDN's filter quality levels
DEFAULT_DENOISE = "oidn"


def check_denoise(method, where: str = "scene field 'denoise'") -> str:
    """``method`` if it is one of :data:`DENOISE_METHODS`, else :class:`AvstimError` naming ``where``."""
    if method not in DENOISE_METHODS:
        raise AvstimError(f"{where} is {method!r}; use one of {', '.join(DENOISE_METHODS)} "
                          f"({DEFAULT_DENOISE!r}: the default denoiser, 'off': raw path-traced frames)")
    return method


def denoise_method(spec: dict) -> str:
    """The spec's ``denoise`` method; a spec without the field (written before it existed)
    was rendered raw: 'off'."""
    return spec.get("denoise", "off")


def denoise_quality(spec: dict) -> str:
    """The spec's OIDN quality; a spec without the field was denoised at 'high'."""
    return spec.get("denoise_quality", "high")


def sample_seed_mode(spec: dict) -> str:
    """The spec's ``sample_seed`` mode; a spec without the field used a seed per frame: 'frame'."""
    return spec.get("sample_seed", "frame")


def rr_depth(spec: dict) -> int:
    """The spec's Russian-roulette depth; a spec without the field used Mitsuba's default, 5."""
    return int(spec.get("rr_depth", 5))


def fov_deg(spec: dict) -> float:
    """Horizontal field of view from the focal length on a 36 mm sensor."""
    return math.degrees(2.0 * math.atan(SENSOR_WIDTH_MM / (2.0 * spec["camera"]["focal_mm"])))


def camera_origin(spec: dict) -> np.ndarray:
    cam = spec["camera"]
    t = np.asarray(cam["target"], float)
    return np.array([t[0], t[1] + cam.get("height_mm", 0.0), t[2] + cam["distance_mm"]])


def camera_basis(spec: dict):
    """(origin, forward, left, up, tan(fov_x / 2)) of the perspective camera of a scene spec
    (Mitsuba's ``look_at`` with up +y: image x runs along -left, image y along -up)."""
    cam = spec["camera"]
    o = camera_origin(spec)
    fwd = np.asarray(cam["target"], float) - o
    fwd /= np.linalg.norm(fwd)
    left = np.cross([0.0, 1.0, 0.0], fwd)
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    return o, fwd, left, up, float(np.tan(np.radians(fov_deg(spec)) / 2.0))


def camera_projector(spec: dict):
    """A function (P, 3) world mm -> (P, 2) pixel coordinates (x right, y down, pixel centres at
    +0.5) and depth (P,), for the perspective camera of a scene spec."""
    o, fwd, left, up, tan = camera_basis(spec)
    W, H = int(spec["width"]), int(spec["height"])

    def project(P):
        d = np.asarray(P, float) - o
        z = d @ fwd
        x = (d @ left) / (z * tan)
        y = (d @ up) / (z * tan)
        return np.stack([W / 2.0 * (1.0 - x), H / 2.0 - y * W / 2.0], axis=-1), z

    return project


def _rect_frame(light: dict):
    p = np.asarray(light["position"], float)
    n = np.asarray(light["target"], float) - p
    n /= np.linalg.norm(n)
    up = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
    u = np.cross(up, n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return p, n, u, v


def reference_white(spec: dict, point=(0.0, -38.0, 0.0), normal=None, n=48) -> np.ndarray:
    """RGB radiance of a Lambertian white card at ``point`` facing the camera.

    Direct light only (numerical integration over each rectangular emitter, no
    occlusion) plus the uniform environment: ``L = E / pi``.
    """
    x = np.asarray(point, float)
    nrm = camera_origin(spec) - x if normal is None else np.asarray(normal, float)
    nrm = nrm / np.linalg.norm(nrm)
    total = np.full(3, float(spec.get("environment", 0.0)))  # E/pi of a uniform sky = its radiance
    g = (np.arange(n) + 0.5) / n - 0.5
    for light in spec["lights"]:
        p, ln, u, v = _rect_frame(light)
        w, h = light["size_mm"]
        pts = p + g[:, None, None] * w * u + g[None, :, None] * h * v
        d = pts - x
        r2 = (d ** 2).sum(-1)
        dn = d / np.sqrt(r2)[..., None]
        cos_p = np.clip(dn @ nrm, 0.0, None)
        cos_l = np.clip(-(dn @ ln), 0.0, None)
        E = (cos_p * cos_l / r2).sum() * (w * h) / n ** 2
        total += np.asarray(light["radiance"], float) * E / math.pi
    return total


def load_scene(d: dict, *, mi):
    """``mi.load_dict(d)`` with a reproducible object order.

    Mitsuba's loader instantiates the children given as dicts in parallel, so the order of
    the scene's shapes, and with it of its area emitters, changes from process to process
    (seen: the key and the right light swapped in ~1 of 10 fresh processes).  The emitter
    order decides which light a light-sample picks, so the same seed then gives another
    noise pattern.  Children given as already-built objects keep their order; so every
    top-level child dict is built here, one by one in key order, before the scene."""
    built = {"type": d["type"]}
    for key, value in d.items():
        if key == "type":
            continue
        built[key] = mi.load_dict(value, parallel=False) if isinstance(value, dict) else value
    return mi.load_dict(built, parallel=False)


def mitsuba_dict(spec: dict, shapes: dict, *, mi) -> dict:
    """``mi.load_dict`` input: camera, lights, backdrop + the given shapes (name -> object/dict)."""
    T = mi.ScalarTransform4f
    cam = spec["camera"]
    origin = camera_origin(spec)
    sampler = {"type": spec["sampler"], "sample_count": int(spec["spp"])}
    d = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(spec["max_depth"]), "rr_depth": rr_depth(spec)},
        "sensor": {
            "type": "perspective",
            "fov": fov_deg(spec), "fov_axis": "x",
            "near_clip": 10.0, "far_clip": 20000.0,
            "to_world": T().look_at(origin=origin.tolist(), target=list(cam["target"]), up=[0, 1, 0]),
            "sampler": sampler,
            "film": {"type": "hdrfilm", "width": int(spec["width"]), "height": int(spec["height"]),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        },
        "environment": {"type": "constant", "radiance": {"type": "rgb", "value": [float(spec["environment"])] * 3},
                        "sampling_weight": float(spec.get("environment_sampling_weight", 1.0))},
    }
    for light in spec["lights"]:
        p, _, _, _ = _rect_frame(light)
        w, h = light["size_mm"]
        d["light_" + light["name"]] = {
            "type": "rectangle",
            "to_world": T().look_at(origin=p.tolist(), target=list(light["target"]), up=[0, 1, 0])
            @ T().scale([w / 2.0, h / 2.0, 1.0]),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": list(light["radiance"])}},
        }
    bg = spec["background"]
    s = bg["size_mm"] / 2.0
    d["backdrop"] = {
        "type": "rectangle",
        "to_world": T().translate([0.0, 0.0, -bg["distance_mm"]]) @ T().scale([s, s, 1.0]),
        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(bg["reflectance"])}},
    }
    d.update(shapes)
    return d
