"""Texture lookups of the skin maps: bilinear, or the nearest texel where the frame minifies them.

A path tracer averages its samples over each pixel's footprint, so where one pixel covers
several texels the pixel is already a box filter of the texture: bilinear interpolation
between neighbouring texels smooths at a scale the pixel does not resolve, at four texel
fetches per lookup instead of one.  Measured (2026-12-23, default face, ``perception``
preset 320x240, 12 spp, llvm_ad_rgb, interleaved runs): nearest-texel lookups of the three
skin maps took 0.91x the path-tracing CPU time of bilinear ones, the frame's mean within
0.1 %; quality against the bilinear 1024-spp reference in docs/denoising.md.

The scene field ``texture_filter`` chooses (:data:`scenes.presets.TEXTURE_FILTERS`):

``auto`` (the presets' default)
    per map, ``nearest`` when the frame minifies it at least :data:`MINIFIED_TEXELS` times in
    at least 90 % of the pixels that see the skin (the 10th percentile of texels per pixel
    along a side), else ``bilinear``; measured on the face at rest in the scene's camera;
``bilinear`` / ``nearest``
    that lookup for every map.

A spec without the field (written before it existed) was rendered ``bilinear``.
"""

from __future__ import annotations

import numpy as np

from render.errors import AvstimError

from scenes.presets import MINIFIED_TEXELS, camera_basis, camera_projector, texture_filter

QUANTILE = 0.1  # of the pixels that see the skin (the summary calls it p10)


def texels_per_pixel(vertices: np.ndarray, tris: np.ndarray, corner_uv: np.ndarray, size: tuple[int, int],
                     spec: dict, *, quantile: float = QUANTILE) -> float | None:
    """The ``quantile``, over the frame's pixels that see the textured triangles, of texels per
    pixel along a side (the square root of the ratio of the hit triangle's texture area to its
    projected area).

    vertices : (N, 3) float  world mm (the face at rest: head at the origin)
    tris : (F, 3) int        the textured triangles
    corner_uv : (F, 3, 2)    their corners' texture coordinates (u right, v down, in [0, 1])
    size : (width, height)   of the texture, texels
    spec : a scene spec (camera, width, height)

    Which triangle a pixel sees comes from a ray through its centre (Mitsuba, the triangles
    alone), so hidden and back-facing skin does not count.  Returns None when no pixel sees
    a textured triangle."""
    from render import backend

    V = np.asarray(vertices, np.float64)
    tris = np.asarray(tris)
    uv = np.asarray(corner_uv, np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or tris.ndim != 2 or tris.shape[1] != 3 or uv.shape != (len(tris), 3, 2):
        raise AvstimError(f"texels_per_pixel: vertices {V.shape}, tris {tris.shape}, corner_uv {uv.shape}; "
                          "expected (N, 3), (F, 3) and (F, 3, 2)")
    if len(tris) == 0:
        return None
    mi = backend.mitsuba("rgb")
    mesh = mi.Mesh("textured", len(V), len(tris))
    mp = mi.traverse(mesh)
    mp["vertex_positions"] = mi.Float(V.ravel().astype(np.float32))
    mp["faces"] = mi.UInt32(tris.ravel().astype(np.uint32))
    mp.update()
    scene = mi.load_dict({"type": "scene", "textured": mesh})
    W, H = int(spec["width"]), int(spec["height"])
    o, fwd, left, up, tan = camera_basis(spec)
    step = max(1, int(np.ceil(max(W, H) / 320)))  # every step-th pixel centre: enough for a quantile
    px, py = np.meshgrid(np.arange(0, W, step) + 0.5, np.arange(0, H, step) + 0.5)
    x, y = 1.0 - 2.0 * px.ravel() / W, (H / 2.0 - py.ravel()) * 2.0 / W
    d = fwd[None] + tan * (x[:, None] * left[None] + y[:, None] * up[None])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.full(len(d), c, np.float32)) for c in o]),
                   mi.Vector3f(*[mi.Float(d[:, k].astype(np.float32)) for k in range(3)]))
    si = scene.ray_intersect(ray)
    hit = np.array(si.is_valid(), dtype=bool)
    prim = np.array(si.prim_index, dtype=np.int64)[hit]
    if len(prim) == 0:
        return None

    def area(q):
        return 0.5 * np.abs((q[:, 1, 0] - q[:, 0, 0]) * (q[:, 2, 1] - q[:, 0, 1])
                            - (q[:, 2, 0] - q[:, 0, 0]) * (q[:, 1, 1] - q[:, 0, 1]))

    seen = np.unique(prim)
    p, _ = camera_projector(spec)(V[tris[seen]].reshape(-1, 3))
    a_px = area(p.reshape(-1, 3, 2))
    a_tx = area(uv[seen] * np.asarray(size, np.float64))
    ratio = np.full(len(tris), np.nan)
    ratio[seen] = np.sqrt(a_tx / np.maximum(a_px, 1e-12))
    return float(np.quantile(ratio[prim], quantile))


def choose(spec: dict, vertices, tris, corner_uv, textures: dict) -> tuple[dict, dict]:
    """({map kind: 'bilinear' | 'nearest'}, summary for the sidecar) for the skin ``textures``
    (kind -> path) of a face whose textured (skin) triangles are ``tris`` (F, 3) with
    ``corner_uv`` (F, 3, 2), under the spec's ``texture_filter``."""
    from render.imageio import image_size

    mode = texture_filter(spec)
    textures = {k: v for k, v in textures.items() if v}
    if mode != "auto":
        return dict.fromkeys(textures, mode), {"mode": mode, "maps": dict.fromkeys(textures, mode)}
    out, density = {}, {}
    unit = texels_per_pixel(vertices, tris, corner_uv, (1, 1), spec)  # per unit of texture area
    for kind, path in sorted(textures.items()):
        w, h = image_size(path, what=f"{kind} texture")
        t = None if unit is None else unit * float(np.sqrt(w * h))
        density[kind] = None if t is None else round(t, 3)
        out[kind] = "nearest" if t is not None and t >= MINIFIED_TEXELS else "bilinear"
    return out, {"mode": "auto", "maps": dict(out), "texels_per_pixel_p10": density,
                 "rule": f"nearest where the 10th percentile of texels per pixel >= {MINIFIED_TEXELS:g}"}
