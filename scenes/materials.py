"""Material presets (plain dicts for ``mi.load_dict``) for the parts of a face model.

Skin, in order of preference:

1. **textures** of the face model (``face.textures = {"albedo": PATH, "specular": PATH,
   "normal": PATH}``, any subset, with per-vertex ``face.uv`` (N, 2) or per-corner
   ``face.face_uv``): albedo as an sRGB bitmap for the principled BSDF's ``base_color``,
   specular as a raw (linear) bitmap of the principled ``specular`` level per texel (a
   ``blendbsdf`` of the diffuse skin and the skin at specular 1, weighted by the map),
   a tangent-space normal map through Mitsuba's ``normalmap`` BSDF (x along dp/du, y = n x x);
2. otherwise a **measured spectral reflectance**: the "light skin" patch of the
   ColorChecker (N. Ohta's spectrophotometric measurements, shipped by colour-science as
   ``SDS_COLOURCHECKERS["ColorChecker N Ohta"]``), integrated under D65 with the CIE 1931
   2-degree observer into linear BT.709 RGB (the ``*_rgb`` working space) — or given to
   Mitsuba as the spectrum itself in a ``*_spectral`` variant;
3. ``skin="subsurface"`` (per job): a true subsurface mode — a smooth ``dielectric``
   boundary (IOR 1.4) around a ``homogeneous`` medium with the measured skin coefficients
   of Jensen et al. 2001, "A practical model for subsurface light transport" (Table 1,
   skin1: sigma_s' = (0.74, 0.88, 1.01) /mm, sigma_a = (0.032, 0.17, 0.48) /mm); needs the
   ``volpath`` integrator, which :func:`integrator_for` selects.

Eyes (glossy, dark iris/sclera average), teeth (enamel-like), the tongue (``mouth``; wet
mucosa: glossy over a red base) and the mouth cavity's lining (``cavity``,
:mod:`scans.mouthparts`) have their own materials.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path

from render.errors import AvstimError

SKIN_MODES = ("surface", "subsurface")
SKIN_SPECTRUM = ("ColorChecker N Ohta", "light skin")
# Jensen et al. 2001, Table 1 ("Skin1"), per mm
JENSEN_SKIN1 = {"sigma_s_prime": (0.74, 0.88, 1.01), "sigma_a": (0.032, 0.17, 0.48), "eta": 1.4}

MATERIALS = {
    "eyes": {"type": "principled", "base_color": {"type": "rgb", "value": [0.22, 0.16, 0.13]},
             "roughness": 0.08, "specular": 0.5},
    "teeth": {"type": "principled", "base_color": {"type": "rgb", "value": [0.80, 0.76, 0.66]},
              "roughness": 0.25, "specular": 0.4},
    # the tongue: wet oral mucosa, a glossy coat over a red diffuse base (linear BT.709 albedo;
    # an approximation, no measured spectrum is shipped)
    "mouth": {"type": "principled", "base_color": {"type": "rgb", "value": [0.30, 0.08, 0.08]},
              "roughness": 0.35, "specular": 0.5},
    # the mouth cavity's lining (scans.mouthparts): the same mucosa, rougher and a little darker
    "cavity": {"type": "principled", "base_color": {"type": "rgb", "value": [0.25, 0.07, 0.07]},
               "roughness": 0.45, "specular": 0.5},
}
SKIN_ROUGHNESS, SKIN_SPECULAR = 0.45, 0.35


@functools.lru_cache(maxsize=None)
def skin_reflectance_rgb() -> tuple[float, float, float]:
    """Linear BT.709 RGB albedo of the measured skin reflectance under D65 (CIE 1931 2 deg)."""
    import colour

    sd = colour.SDS_COLOURCHECKERS[SKIN_SPECTRUM[0]][SKIN_SPECTRUM[1]]
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    XYZ = colour.sd_to_XYZ(sd, cmfs, colour.SDS_ILLUMINANTS["D65"]) / 100.0
    rgb = colour.XYZ_to_RGB(XYZ, colour.RGB_COLOURSPACES["sRGB"], apply_cctf_encoding=False)
    return tuple(float(max(v, 0.0)) for v in rgb)


def skin_reflectance_spectrum() -> dict:
    """The measured skin reflectance as a Mitsuba ``regular`` spectrum (for *_spectral)."""
    import colour

    sd = colour.SDS_COLOURCHECKERS[SKIN_SPECTRUM[0]][SKIN_SPECTRUM[1]]
    wl = sd.wavelengths
    return {"type": "regular", "wavelength_min": float(wl[0]), "wavelength_max": float(wl[-1]),
            "values": ", ".join(f"{v:.6f}" for v in sd.values)}


def _texture(path, *, raw: bool, what: str, where: str, filter_type: str = "bilinear") -> dict:
    p = Path(path)
    if not p.is_file():
        raise AvstimError(f"{where}: {what} texture {p} not found; fix the face model's 'textures' "
                          f"entry or remove it to use the measured skin reflectance")
    return {"type": "bitmap", "filename": str(p), "raw": raw, "filter_type": filter_type}


def skin(*, mode: str = "surface", textures: dict | None = None, has_uv: bool = False,
         spectral: bool = False, where: str = "face model", filters: dict | None = None) -> dict:
    """The skin material dict (see the module docstring); ``textures`` maps 'albedo',
    'specular', 'normal' to image paths (already resolved); ``filters`` maps them to the
    bitmap lookup, 'bilinear' (the default) or 'nearest' (:mod:`render.texfilter`)."""
    filters = dict(filters or {})
    if mode not in SKIN_MODES:
        raise AvstimError(f"skin mode {mode!r} is not known; valid: {', '.join(SKIN_MODES)}")
    textures = {k: v for k, v in (textures or {}).items() if v}
    unknown = set(textures) - {"albedo", "specular", "normal"}
    if unknown:
        raise AvstimError(f"{where}: unknown texture kind(s) {sorted(unknown)}; use albedo, specular, normal")
    if textures and not has_uv:
        raise AvstimError(f"{where}: has textures {sorted(textures)} but no per-vertex 'uv' (N, 2); "
                          "add texture coordinates or drop the textures")
    if mode == "subsurface":
        return {"type": "dielectric", "int_ior": JENSEN_SKIN1["eta"], "ext_ior": 1.0}
    if "albedo" in textures:
        base = _texture(textures["albedo"], raw=False, what="albedo", where=where,
                        filter_type=filters.get("albedo", "bilinear"))
    elif spectral:
        base = skin_reflectance_spectrum()
    else:
        base = {"type": "rgb", "value": list(skin_reflectance_rgb())}
    bsdf = {"type": "principled", "base_color": base, "roughness": SKIN_ROUGHNESS,
            "specular": SKIN_SPECULAR}
    if "specular" in textures:
        # a specular-level map (the principled 'specular' per texel, which Mitsuba takes only as a
        # constant): a blend of the diffuse skin and the skin at specular 1 (F0 0.08) weighted by
        # the map, so a texel's specular reflection is that of principled 'specular' = its value
        bsdf = {"type": "blendbsdf",
                "weight": _texture(textures["specular"], raw=True, what="specular", where=where,
                                   filter_type=filters.get("specular", "bilinear")),
                "bsdf_0": {"type": "diffuse", "reflectance": copy.deepcopy(base)},
                "bsdf_1": dict(bsdf, specular=1.0)}
    if "normal" in textures:
        bsdf = {"type": "normalmap", "normalmap": _texture(textures["normal"], raw=True, what="normal", where=where,
                                                           filter_type=filters.get("normal", "bilinear")),
                "bsdf": bsdf}
    return bsdf


def skin_medium() -> dict:
    """Homogeneous skin medium (mm^-1) for the subsurface mode (Jensen et al. 2001, skin1)."""
    ss, sa = JENSEN_SKIN1["sigma_s_prime"], JENSEN_SKIN1["sigma_a"]
    st = [s + a for s, a in zip(ss, sa)]
    top = max(st)  # Mitsuba's RGB values must lie in [0, 1]: normalise and carry the rest in 'scale'
    return {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": [t / top for t in st]},
            "albedo": {"type": "rgb", "value": [s / t for s, t in zip(ss, st)]},
            "phase": {"type": "isotropic"}, "scale": top}


def integrator_for(mode: str, max_depth: int, rr_depth: int = 5) -> dict:
    """``path`` for surface skin, ``volpath`` (deeper, for scattering in the medium) for subsurface;
    ``rr_depth``: the depth at which Russian roulette starts (surface mode)."""
    if mode == "subsurface":
        return {"type": "volpath", "max_depth": max(int(max_depth), 64), "rr_depth": 16}
    return {"type": "path", "max_depth": int(max_depth), "rr_depth": int(rr_depth)}


def for_part(part: str, **skin_kw) -> dict:
    """Material dict for a face-model part name ('skin' takes :func:`skin`'s keywords)."""
    if part == "skin":
        return skin(**skin_kw)
    if part not in MATERIALS:
        raise AvstimError(f"no material for face-model part {part!r}; known parts: skin, {', '.join(MATERIALS)}")
    return copy.deepcopy(MATERIALS[part])
