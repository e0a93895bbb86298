"""Skin-map lookups (render.texfilter): texels per pixel against the closed form of a square
facing the camera, the 'auto' rule, the scene field's check, and real renders of the
default face with either lookup."""

import numpy as np
import pytest

from render import backend
from render.errors import AvstimError
from render.texfilter import MINIFIED_TEXELS, choose, texels_per_pixel
from scenes import presets

TARGET = np.array([0.0, -38.0, 0.0])  # the perception preset's camera target (head frame)


def _square(side=100.0, u=(0.0, 1.0), z=0.0, flip=False):
    """Two triangles of a square of ``side`` mm centred on the camera target, facing it,
    with texture coordinates u in ``u`` and v in [0, 1]."""
    h = side / 2.0
    V = TARGET + np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    if flip:
        tris = tris[:, ::-1]
    u0, u1 = u
    uv = {0: (u0, 1.0), 1: (u1, 1.0), 2: (u1, 0.0), 3: (u0, 0.0)}
    return V, tris, np.array([[uv[int(i)] for i in t] for t in tris], float)


def _pixels_per_mm(spec):
    """Closed form at the target plane: (W / 2) / (distance * tan(fov_x / 2))."""
    tan = np.tan(np.radians(presets.fov_deg(spec)) / 2.0)
    return spec["width"] / 2.0 / (spec["camera"]["distance_mm"] * tan)


@pytest.mark.parametrize("flip", [False, True], ids=["outward", "inward"])
def test_texels_per_pixel_of_a_square_facing_the_camera(flip):
    backend.init("rgb")
    spec = presets.get("perception", width=320, height=240)
    V, tris, uv = _square(flip=flip)
    got = texels_per_pixel(V, tris, uv, (1000, 1000), spec)
    want = 1000.0 / (100.0 * _pixels_per_mm(spec))
    assert got == pytest.approx(want, rel=0.005)
    # twice the frame's width: half the texels per pixel
    big = presets.get("perception", width=640, height=480)
    assert texels_per_pixel(V, tris, uv, (1000, 1000), big) == pytest.approx(want / 2.0, rel=0.005)


def test_texels_per_pixel_quantile_and_misses():
    backend.init("rgb")
    spec = presets.get("perception", width=320, height=240)
    # left half of the square maps to u in [0, 0.1], right half to [0.1, 1]: 9x denser on the right
    Vl, tl, ul = _square(side=100.0, u=(0.0, 0.1))
    Vl = Vl - [50.0, 0, 0]
    Vr, tr, ur = _square(side=100.0, u=(0.1, 1.0))
    Vr = Vr + [50.0, 0, 0]
    V = np.concatenate([Vl, Vr])
    tris = np.concatenate([tl, tr + 4])
    uv = np.concatenate([ul, ur])
    ppm = _pixels_per_mm(spec)
    lo = np.sqrt(0.1 * 1000 * 1000 / (100.0 * ppm) ** 2)  # along a side: sqrt of the area ratio
    hi = np.sqrt(0.9 * 1000 * 1000 / (100.0 * ppm) ** 2)
    assert texels_per_pixel(V, tris, uv, (1000, 1000), spec, quantile=0.1) == pytest.approx(lo, rel=0.01)
    assert texels_per_pixel(V, tris, uv, (1000, 1000), spec, quantile=0.9) == pytest.approx(hi, rel=0.01)
    # behind the camera / outside the frame: nothing seen
    Vf, tf, uf = _square(z=5000.0)
    assert texels_per_pixel(Vf, tf, uf, (1000, 1000), spec) is None
    with pytest.raises(AvstimError, match=r"texels_per_pixel: vertices \(4, 3\), tris \(2, 3\), corner_uv \(2, 2\)"):
        texels_per_pixel(Vf, tf, uf[:, :2, 0], (1000, 1000), spec)


def _png(path, size):
    from render.imageio import write_png

    write_png(path, np.full((size, size, 3), 128, np.uint8))
    return str(path)


def test_auto_takes_the_nearest_texel_only_where_the_frame_minifies(tmp_path):
    backend.init("rgb")
    V, tris, uv = _square()
    maps = {"albedo": _png(tmp_path / "a.png", 1024), "normal": _png(tmp_path / "n.png", 128)}
    small = presets.get("perception", width=320, height=240)
    filters, summary = choose(small, V, tris, uv, maps)
    # 1024 texels over ~143 px: minified ~7x -> nearest; 128 texels: magnified -> bilinear
    assert filters == {"albedo": "nearest", "normal": "bilinear"}, summary
    assert summary["texels_per_pixel_p10"]["albedo"] >= MINIFIED_TEXELS > summary["texels_per_pixel_p10"]["normal"]
    large = presets.get("perception", width=2560, height=1920)
    assert choose(large, V, tris, uv, maps)[0] == {"albedo": "bilinear", "normal": "bilinear"}
    for mode in ("bilinear", "nearest"):
        assert choose(dict(small, texture_filter=mode), V, tris, uv, maps)[0] == {"albedo": mode, "normal": mode}
    # a spec written before the field existed was rendered bilinear
    old = {k: v for k, v in small.items() if k != "texture_filter"}
    assert choose(old, V, tris, uv, maps)[0] == {"albedo": "bilinear", "normal": "bilinear"}


def test_bad_texture_filter_names_the_field_and_the_choices():
    with pytest.raises(AvstimError, match="scene field 'texture_filter' is 'trilinear'; use one of auto, bilinear, "
                                          "nearest"):
        presets.get("perception", texture_filter="trilinear")


def test_default_face_renders_alike_with_either_lookup():
    """The default face at a minified size: 'auto' picks the nearest texel for its three maps,
    and the frame matches the bilinear one within sampling noise (same samples, same seed)."""
    from render.frames import FaceRenderer
    from scans.default_face import load_default_face

    face = load_default_face()
    base = dict(width=80, height=60, spp=16, denoise="off", sample_seed="fixed")
    imgs = {}
    for mode in ("auto", "bilinear"):
        r = FaceRenderer(face, presets.get("perception", texture_filter=mode, **base))
        s = r.material_summary["texture_filter"]
        if mode == "auto":
            assert s["maps"] == {"albedo": "nearest", "normal": "nearest", "specular": "nearest"}, s
        else:
            assert s == {"mode": "bilinear", "maps": {"albedo": "bilinear", "normal": "bilinear",
                                                      "specular": "bilinear"}}
        imgs[mode] = r.render(r.posed_vertices(np.zeros(face.n_modes)), seed=0)
    face_box = (slice(15, 50), slice(25, 55))
    a, b = imgs["auto"][face_box], imgs["bilinear"][face_box]
    assert np.abs(a.mean((0, 1)) / b.mean((0, 1)) - 1.0).max() < 0.01
    assert not np.array_equal(a, b)  # another lookup, not the same dict
