"""Temporal noise of a still face (issue 20): frame-to-frame flicker, error against a
high-spp reference and CPU time per frame, for the old default, the new default and every
option tried, in one run.

    .venv/bin/python benchmarks/temporal_noise.py [--frames 24] [--size 320x240] [--ref-spp 1024]
        [--options old,new,...] [--json OUT] [--crops DIR] [--seeds N] [--pores]

A still face (the default face, neutral, no head motion: a constant track) in the
``perception`` preset is rendered for ``--frames`` frames with the stimulus seed rule
(:func:`render.frames.frame_seed`, a new seed per frame) through :class:`FaceRenderer`
exactly as ``render_stimulus`` does.  Per option it reports

* **temporal SD**: per pixel and channel, the standard deviation over the frames of the
  8-bit sRGB code value (``render.output.to_display``, what the video carries), averaged
  over R, G, B; the median over the *face* pixels and over the *background* pixels (masks
  from a depth AOV: face nearer than the backdrop; both eroded by 2 px so that silhouette
  pixels count in neither);
* **FLIP** (``flip-evaluator``, LDR, sRGB display by the scene's reference white, as in
  render.regression) of each of the first 4 frames against a ``--ref-spp`` raw render
  (stratified sampler, denoise off; cached in ``--cache``), mean of the 4;
* **moving face** (``--motion-frames``, default 8): slow jaw and head motion; the median
  over inner face pixels of the SD of the temporal second difference of the code values
  (for noise independent between frames it equals the temporal SD; smooth motion adds little);
* **CPU time** of the ``render_current`` call (path tracing + guide pass + denoising, process
  CPU time, all threads), median over the frames, and its ratio to the old default
  (``raw16``) in the same run; machine load (``os.getloadavg``) at each frame.  The options
  are interleaved frame by frame (frame i of every option, then frame i + 1), so a change
  of load on a shared machine hits them alike.

``--seeds N`` also renders every option at N sample seeds (a seed per frame, the same for all,
interleaved) and reports mean and standard error of FLIP over the frame and the close-ups (one
sample pattern's close-ups carry ~10 % noise).
``--crops DIR`` also writes 4x close-ups (mouth, eye, cheek) of raw16, the new default and
the reference as one contact sheet (PNG); ``--pores`` adds the fine-detail check on a face
with synthetic pore albedo + normal-map texture (:func:`pore_face`), with its own sheet.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from render import backend  # noqa: E402
from render.frames import FaceRenderer, frame_seed  # noqa: E402
from render.output import to_display  # noqa: E402
from scans.default_face import load_default_face  # noqa: E402
from scenes import presets  # noqa: E402

# name -> (spp, denoise, scene overrides, denoiser keywords); "-fixed": the same sample seed every frame
_FRAME, _FIXED = {"sample_seed": "frame"}, {"sample_seed": "fixed"}
OPTIONS = {
    "raw16": (16, "off", _FRAME, {}),  # the old default
    "raw64": (64, "off", _FRAME, {}),
    "raw16-fixed": (16, "off", _FIXED, {}),
    "oidn16": (16, "oidn", _FRAME, {}),
    "oidn8": (8, "oidn", _FRAME, {}),
    "oidn4": (4, "oidn", _FRAME, {}),
    "oidn8-balanced": (8, "oidn", _FRAME, {"quality": "balanced"}),
    "oidn8-fast": (8, "oidn", _FRAME, {"quality": "fast"}),
    "oidn16-fixed": (16, "oidn", _FIXED, {}),
    "oidn8-fixed": (8, "oidn", _FIXED, {}),
    "oidn4-fixed": (4, "oidn", _FIXED, {}),
    "oidn8-fast-fixed": (8, "oidn", _FIXED, {"quality": "fast"}),
    # cheaper frames for the demo's time budget (issue 16): OIDN's fast network, Russian roulette
    # from depth 2 (rr2), fewer samples
    "oidn16-fast-fixed": (16, "oidn", _FIXED, {"quality": "fast"}),
    "oidn16-rr2-fixed": (16, "oidn", {**_FIXED, "rr_depth": 2}, {}),
    "oidn16-fast-rr2-fixed": (16, "oidn", {**_FIXED, "rr_depth": 2}, {"quality": "fast"}),
    "oidn12-fixed": (12, "oidn", _FIXED, {}),
    "oidn12-rr2-fixed": (12, "oidn", {**_FIXED, "rr_depth": 2}, {}),
    "oidn12-fast-fixed": (12, "oidn", _FIXED, {"quality": "fast"}),
    "oidn12-rr3-fixed": (12, "oidn", {**_FIXED, "rr_depth": 3}, {}),
    "oidn16-fast-rr2-d4-fixed": (16, "oidn", {**_FIXED, "rr_depth": 2, "max_depth": 4}, {"quality": "fast"}),
    "oidn14-fast-rr2-fixed": (14, "oidn", {**_FIXED, "rr_depth": 2}, {"quality": "fast"}),
    "oidn16-fast-rr1-fixed": (16, "oidn", {**_FIXED, "rr_depth": 1}, {"quality": "fast"}),
    "oidn16-fast-rr2-guide2-fixed": (16, "oidn", {**_FIXED, "rr_depth": 2}, {"quality": "fast", "guide_spp": 2}),
    "oidn12-fast-rr2-fixed": (12, "oidn", {**_FIXED, "rr_depth": 2}, {"quality": "fast"}),
    "oidn12-fast-rr2-guide2-fixed": (12, "oidn", {**_FIXED, "rr_depth": 2}, {"quality": "fast", "guide_spp": 2}),
    "oidn12-fast-guide2-fixed": (12, "oidn", _FIXED, {"quality": "fast", "guide_spp": 2}),
    "oidn12-fast-rr4-guide2-fixed": (12, "oidn", {**_FIXED, "rr_depth": 4}, {"quality": "fast", "guide_spp": 2}),
    "oidn10-fast-guide2-fixed": (10, "oidn", _FIXED, {"quality": "fast", "guide_spp": 2}),
    "oidn12-guide2-fixed": (12, "oidn", _FIXED, {"guide_spp": 2}),
    "oidn12-fast-d4-guide2-fixed": (12, "oidn", {**_FIXED, "max_depth": 4}, {"quality": "fast", "guide_spp": 2}),
    "oidn9-fast-guide2-fixed": (9, "oidn", _FIXED, {"quality": "fast", "guide_spp": 2}),
    "oidn12-fast-rr3-d4-guide2-fixed": (12, "oidn", {**_FIXED, "rr_depth": 3, "max_depth": 4},
                                        {"quality": "fast", "guide_spp": 2}),
    "oidn12-fast-d4-guide1-fixed": (12, "oidn", {**_FIXED, "max_depth": 4}, {"quality": "fast", "guide_spp": 1}),
    # the skin maps' lookups chosen by texel density (render.texfilter: the nearest texel where the frame
    # minifies them 2x or more, as at 320x240), and the same at another fixed seed (sampling noise)
    "oidn12-fast-d4-guide1-auto-fixed": (12, "oidn", {**_FIXED, "max_depth": 4, "texture_filter": "auto"},
                                         {"quality": "fast", "guide_spp": 1}),
    "oidn12-fast-d4-guide2-auto-fixed": (12, "oidn", {**_FIXED, "max_depth": 4, "texture_filter": "auto"},
                                         {"quality": "fast", "guide_spp": 2}),
    "oidn12-fast-d4-guide4-auto-fixed": (12, "oidn", {**_FIXED, "max_depth": 4, "texture_filter": "auto"},
                                         {"quality": "fast", "guide_spp": 4}),
    "oidn16-fast-rr2-d3-fixed": (16, "oidn", {**_FIXED, "rr_depth": 2, "max_depth": 3}, {"quality": "fast"}),
    "oidn16-fast-rr1-d4-fixed": (16, "oidn", {**_FIXED, "rr_depth": 1, "max_depth": 4}, {"quality": "fast"}),
}
FLIP_FRAMES = 4
# close-up boxes (x0, y0, x1, y1) as fractions of the frame (perception preset, default face)
# ("brow" was called "eye" before 2026-12-23: on the hero face it holds the brow and upper lid; "eye" is
# now the right eye's iris, pupil and lids)
CROPS = {"mouth": (0.36, 0.50, 0.64, 0.66), "brow": (0.26, 0.14, 0.44, 0.27), "eye": (0.31, 0.24, 0.45, 0.35),
         "cheek": (0.58, 0.34, 0.76, 0.50)}


def load() -> tuple[float, float, float]:
    return os.getloadavg()


def _pinned(denoise, overrides, denoiser_kw) -> dict:
    """The option's scene overrides with what its name leaves out pinned to the values the names
    meant before those fields existed: Russian roulette from depth 5 (Mitsuba's default), bilinear
    skin-map lookups and, when denoised, OIDN quality 'high'."""
    out = {"rr_depth": 5, "texture_filter": "bilinear", **(overrides or {})}
    if denoise != "off":
        out.setdefault("denoise_quality", (denoiser_kw or {}).get("quality", "high"))
    return out


def _guide_spp(denoiser_kw) -> int:
    return int((denoiser_kw or {}).get("guide_spp", 4))


def still_renderer(face, w, h, spp, denoise, overrides=None, denoiser_kw=None):
    """A FaceRenderer of the still face (scene overrides :func:`_pinned`); ``denoiser_kw``
    {"quality": ...} is the scene's ``denoise_quality``, {"guide_spp": n} the guide pass's spp."""
    overrides = _pinned(denoise, overrides, denoiser_kw)
    spec = presets.get("perception", width=w, height=h, spp=spp, denoise=denoise, **overrides)
    r = FaceRenderer(face, spec)
    if denoise != "off":  # the guide pass's spp: the option's, else 4 (what the names meant before 2026-12-23)
        r._guide_spp = lambda n=_guide_spp(denoiser_kw), s=r.spp: min(n, s)
    r.set_vertices(r.posed_vertices(np.zeros(face.n_modes), np.zeros(6)))
    return r, spec


def masks(face, w, h):
    """(face, background) boolean (H, W) masks from a depth AOV of the still face."""
    from scipy.ndimage import binary_erosion

    r, spec = still_renderer(face, w, h, 4, "off")
    mi = r._mi
    integ = mi.load_dict({"type": "aov", "aovs": "dd:depth", "integrator": {"type": "path", "max_depth": 1}})
    d = np.array(mi.render(r.scene, integrator=integ, spp=4, seed=0))[..., -1]
    back = spec["camera"]["distance_mm"] + spec["background"]["distance_mm"]
    face_m = d < 0.8 * back
    return binary_erosion(face_m, iterations=2), binary_erosion(~face_m, iterations=2)


def reference(face, w, h, ref_spp, cache: Path | None):
    path = cache / f"still_ref_{w}x{h}_{ref_spp}.npy" if cache else None
    if path is not None and path.is_file():
        return np.load(path)
    r, _ = still_renderer(face, w, h, ref_spp, "off", {"sampler": "stratified"})
    ref = r.render_current(seed=12345)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npy")
        np.save(tmp, ref)
        os.replace(tmp, path)
    return ref


def motion(face, i, fps=25.0):
    """Slow speech-like motion: jaw (mode 0) at 2 Hz, +-30 % of its limit, head yaw +-2 deg at 0.25 Hz."""
    t = i / fps
    wts = np.zeros(face.n_modes)
    wts[0] = 0.3 * face.weight_limit[0] * np.sin(2 * np.pi * 2.0 * t)
    return wts, np.array([0.0, 2.0 * np.sin(2 * np.pi * 0.25 * t), 0.0, 0.0, 0.0, 0.0])


def _d2_sd(codes, mask):
    """Median over ``mask`` of the RMS temporal second difference / sqrt(6) of (T, H, W, 3) codes."""
    c = np.stack(codes).astype(np.float64)
    d2 = (c[:-2] - 2 * c[1:-1] + c[2:]) / np.sqrt(6.0)
    return float(np.median(np.sqrt((d2 ** 2).mean(0)).mean(-1)[mask]))


def run_options(face, w, h, frames, opts, ref, white, face_m, back_m, motion_frames=0):
    """All options, interleaved frame by frame (frame i of every option, then frame i + 1),
    so that a change of machine load hits every option alike."""
    from scipy.ndimage import binary_erosion

    from render.regression import metrics

    rs = {}
    for o in opts:
        spp, denoise, overrides, kw = OPTIONS[o]
        rs[o] = still_renderer(face, w, h, spp, denoise, overrides, kw)[0]
        rs[o].render_current(seed=frame_seed("warm", 0))  # kernels compile
    st = {o: {"codes": [], "cpu": [], "wall": [], "flips": [], "moving": []} for o in opts}
    firsts, crops, loads = {}, {}, []
    for i in range(frames):
        loads.append(load())
        for o in opts:
            c0, t0 = time.process_time(), time.perf_counter()
            img = rs[o].render_current(seed=frame_seed("still", i))
            st[o]["cpu"].append(time.process_time() - c0)
            st[o]["wall"].append(time.perf_counter() - t0)
            st[o]["codes"].append(to_display(img, white=white)[0])
            if i < FLIP_FRAMES:
                st[o]["flips"].append(metrics(img, ref, white)["flip"])
            if i == 0:
                firsts[o], crops[o] = img, flip_crops(img, ref, white)
    for i in range(motion_frames):
        for o in opts:
            rs[o].set_vertices(rs[o].posed_vertices(*motion(face, i)))
            st[o]["moving"].append(to_display(rs[o].render_current(seed=frame_seed("moving", i)), white=white)[0])
    inner = binary_erosion(face_m, iterations=6)  # the moving silhouette stays out
    res = {}
    for o in opts:
        x = st[o]
        sd = np.stack(x["codes"]).astype(np.float64).std(axis=0, ddof=1).mean(-1)  # (H, W)
        res[o] = {"spp": rs[o].spp, "denoise": rs[o].denoise_summary, "overrides": OPTIONS[o][2],
                  "sd_face_median": float(np.median(sd[face_m])), "sd_background_median": float(np.median(sd[back_m])),
                  "sd_face_p90": float(np.percentile(sd[face_m], 90)),
                  "moving_d2_sd_face_median": _d2_sd(x["moving"], inner) if motion_frames >= 3 else None,
                  "flip": float(np.mean(x["flips"])), "flip_frames": [float(f) for f in x["flips"]],
                  "flip_crops_frame0": crops[o],
                  "cpu_s_median": float(np.median(x["cpu"])),
                  "cpu_s_range": [float(min(x["cpu"])), float(max(x["cpu"]))],
                  "wall_s_median": float(np.median(x["wall"])),
                  "load_median": float(np.median([la[0] for la in loads])),
                  "load_range": [float(min(la[0] for la in loads)), float(max(la[0] for la in loads))]}
    return res, firsts


def _is_default(option, spec: dict) -> bool:
    """Whether a benchmark option renders as the preset ``spec`` does (spp, denoiser and its
    quality, sample seed, path depths)."""
    from render.denoise import GUIDE_SPP

    spp, denoise, overrides, kw = option
    if set(kw) - {"quality", "guide_spp"} or (denoise != "off" and _guide_spp(kw) != GUIDE_SPP):
        return False
    eff = dict(_pinned(denoise, overrides, kw), spp=spp, denoise=denoise)
    return all(spec.get(k) == v for k, v in eff.items())


def _box(img, box):
    H, W = img.shape[:2]
    x0, y0, x1, y1 = box
    return img[int(y0 * H):int(y1 * H), int(x0 * W):int(x1 * W)]


def flip_crops(img, ref, white) -> dict:
    """Mean FLIP of each close-up box (:data:`CROPS`) against the reference."""
    import flip_evaluator

    from render.regression import _display

    return {k: float(flip_evaluator.evaluate(_display(_box(ref, b), white).astype(np.float32),
                                             _display(_box(img, b), white).astype(np.float32), "LDR")[1])
            for k, b in CROPS.items()}


def contact_sheet(path: Path, images: dict, white: float, zoom: int = 4) -> None:
    """Rows: crops (mouth, brow, eye, cheek); columns: the given images (name -> linear (H, W, 3))."""
    from render.regression import _write_png

    rows = []
    for _, (x0, y0, x1, y1) in CROPS.items():
        cols = []
        for img in images.values():
            crop = to_display(_box(img, (x0, y0, x1, y1)), white=white)[0]
            crop = np.repeat(np.repeat(crop, zoom, 0), zoom, 1)
            cols.append(np.pad(crop, ((2, 2), (2, 2), (0, 0)), constant_values=255))
        rows.append(np.concatenate(cols, 1))
    wmax = max(r_.shape[1] for r_ in rows)
    sheet = np.concatenate([np.pad(r_, ((0, 0), (0, wmax - r_.shape[1]), (0, 0)), constant_values=255)
                            for r_ in rows], 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_png(path, sheet.astype(np.float64) / 255.0)


def pore_face(face, folder: Path, *, texels: int = 1024, seed: int = 0):
    """The default face with synthetic fine skin detail (planar UVs over the face's x/y
    extent): an albedo texture, the measured skin colour with darker pores (radius ~2
    texels), and a normal map with the same pores as dimples and a fine bump noise.  At
    320x240 a pore is about 1 px: detail a denoiser could mistake for noise."""
    import copy

    import colour
    from scipy.ndimage import gaussian_filter

    from render import backend
    from scenes import materials

    mi = backend.mitsuba("rgb")
    rng = np.random.default_rng(seed)
    pores = np.zeros((texels, texels))
    idx = rng.integers(0, texels, size=(texels * texels // 60, 2))
    pores[idx[:, 0], idx[:, 1]] = 1.0
    pores = np.clip(gaussian_filter(pores, 1.2) * 9.0, 0, 1)
    albedo = np.asarray(materials.skin_reflectance_rgb()) * (1.0 - 0.45 * pores[..., None])
    albedo *= 1.0 + 0.08 * gaussian_filter(rng.standard_normal((texels, texels)), 6)[..., None] / 0.05
    enc = colour.cctf_encoding(np.clip(albedo, 0, 1), function="sRGB")
    height = -pores + 0.3 * gaussian_filter(rng.standard_normal((texels, texels)), 1.5)
    gy, gx = np.gradient(height)
    n = np.stack([-3.0 * gx, 3.0 * gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    folder.mkdir(parents=True, exist_ok=True)
    for name, img in (("pores_albedo.png", enc), ("pores_normal.png", 0.5 * n + 0.5)):
        mi.Bitmap(np.ascontiguousarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8))).write(str(folder / name))
    f = copy.copy(face)
    v = face.vertices
    f.uv = np.stack([(v[:, 0] - v[:, 0].min()) / np.ptp(v[:, 0]), (v[:, 1].max() - v[:, 1]) / np.ptp(v[:, 1])], 1)
    f.textures = {"albedo": str(folder / "pores_albedo.png"), "normal": str(folder / "pores_normal.png")}
    return f


def texture_check(face, w, h, ref_spp, folder: Path, white, crops_dir=None):
    """Raw 16 spp (old default) and the new default against a raw high-spp reference on the
    pore face: FLIP over the frame and over the face pixels only; optional contact sheet."""
    from render.regression import metrics

    pf = pore_face(face, folder)
    out, imgs = {}, {}
    # the reference and raw16 (the old default) look the maps up bilinearly, as they were rendered
    for name, kw in (("reference", dict(spp=ref_spp, denoise="off", sampler="stratified", texture_filter="bilinear")),
                     ("raw16", dict(spp=16, denoise="off", sample_seed="frame", texture_filter="bilinear")),
                     ("new default", {})):
        r = FaceRenderer(pf, presets.get("perception", width=w, height=h, **kw))
        if name == "new default":
            out["new default texture_filter"] = r.material_summary["texture_filter"]
        r.set_vertices(r.posed_vertices(np.zeros(face.n_modes), np.zeros(6)))
        imgs[name] = r.render_current(seed=frame_seed("pores", 0) if name != "reference" else 12345)
    for name in ("raw16", "new default"):
        out[name] = {"flip": metrics(imgs[name], imgs["reference"], white)["flip"],
                     "flip_crops": flip_crops(imgs[name], imgs["reference"], white)}
    if crops_dir:
        p = Path(crops_dir) / "denoise_closeups_pores_raw16_new_reference.png"
        contact_sheet(p, imgs, white)
        out["sheet"] = str(p)
    return out


def seed_check(face, w, h, opts, ref, white, n_seeds: int, first: int = 1000) -> dict:
    """Each option's error over ``n_seeds`` sample seeds (``first`` .. ``first + n - 1``, a seed per
    frame: the option's sample_seed is overridden to 'frame'), the same seeds for every option and
    interleaved seed by seed: per option the mean and standard error of FLIP over the frame and the
    close-ups, and the median process CPU time of ``render_current``.  A close-up of one sample
    pattern carries ~10 % sampling noise (docs/denoising.md); this is the comparison to decide on."""
    from render.regression import metrics

    rs = {}
    for o in opts:
        spp, denoise, overrides, kw = OPTIONS[o]
        rs[o] = still_renderer(face, w, h, spp, denoise, {**overrides, "sample_seed": "frame"}, kw)[0]
        rs[o].render_current(seed=frame_seed("warm", 0))  # kernels compile
    got = {o: {"flip": [], "crops": [], "cpu": []} for o in opts}
    for s in range(first, first + n_seeds):
        for o in opts:
            c0 = time.process_time()
            img = rs[o].render_current(seed=s)
            got[o]["cpu"].append(time.process_time() - c0)
            got[o]["flip"].append(metrics(img, ref, white)["flip"])
            got[o]["crops"].append(flip_crops(img, ref, white))

    def stat(xs):
        xs = np.asarray(xs, float)
        return [float(xs.mean()), float(xs.std(ddof=1) / np.sqrt(len(xs))) if len(xs) > 1 else 0.0]

    return {o: {"seeds": [first, first + n_seeds - 1], "flip": stat(g["flip"]),
                "flip_crops": {k: stat([c[k] for c in g["crops"]]) for k in g["crops"][0]},
                "cpu_s_median": float(np.median(g["cpu"]))} for o, g in got.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--motion-frames", type=int, default=8, help="frames of the moving-face flicker measure (0: off)")
    ap.add_argument("--options", default=",".join(OPTIONS), help=f"comma list of {', '.join(OPTIONS)}")
    ap.add_argument("--cache", default=".cache/benchmarks", help="folder for the reference render")
    ap.add_argument("--crops", help="write close-up contact sheets (PNG) here")
    ap.add_argument("--pores", action="store_true",
                    help="also the fine-detail check: a face with synthetic pore albedo + normal map")
    ap.add_argument("--seeds", type=int, default=0,
                    help="also each option's error over this many sample seeds (mean and standard error)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    opts = a.options.split(",")
    bad = [o for o in opts if o not in OPTIONS]
    if bad or "raw16" not in opts:
        ap.error(f"--options: unknown {bad}; valid {', '.join(OPTIONS)} (raw16, the old default, is required)")
    info = backend.init("rgb")
    face = load_default_face()
    spec = presets.get("perception", width=w, height=h)
    white = float(presets.reference_white(spec).mean())
    print(f"{info.variant}, {info.threads} threads, perception {w}x{h}, still face, {a.frames} frames, "
          f"reference {a.ref_spp} spp (load average {load()[0]:.2f} on {os.cpu_count()} CPUs)", flush=True)
    face_m, back_m = masks(face, w, h)
    t0 = time.process_time()
    ref = reference(face, w, h, a.ref_spp, Path(a.cache) if a.cache else None)
    print(f"reference ready ({time.process_time() - t0:.1f} CPU-s); face {face_m.sum()} px, background "
          f"{back_m.sum()} px", flush=True)
    res, firsts = run_options(face, w, h, a.frames, opts, ref, white, face_m, back_m, a.motion_frames)
    for o, s in res.items():
        print(f"  {o:<16} {s['spp']:>3} spp  SD face {s['sd_face_median']:5.2f} (p90 {s['sd_face_p90']:5.2f})  "
              f"background {s['sd_background_median']:5.2f} code values  FLIP {s['flip']:.4f}  "
              f"CPU {s['cpu_s_median']:.3f} s/frame (range {s['cpu_s_range'][0]:.3f}-{s['cpu_s_range'][1]:.3f}), "
              f"load {s['load_median']:.1f} ({s['load_range'][0]:.1f}-{s['load_range'][1]:.1f}); "
              "FLIP close-ups " + " ".join(
                  f"{k} {v:.4f}" for k, v in s["flip_crops_frame0"].items())
              + (f"; moving face: 2nd-difference SD {s['moving_d2_sd_face_median']:.2f}"
                 if s["moving_d2_sd_face_median"] is not None else ""), flush=True)
    base = res["raw16"]
    print(f"ratios to the old default (raw16, {base['cpu_s_median']:.3f} CPU-s/frame, FLIP {base['flip']:.4f}):")
    for o, s in res.items():
        s["cpu_ratio_to_raw16"] = s["cpu_s_median"] / base["cpu_s_median"]
        ok = (s["sd_face_median"] <= 1.0 and s["sd_background_median"] <= 0.5 and s["cpu_ratio_to_raw16"] <= 1.5
              and s["flip"] <= base["flip"])
        print(f"  {o:<16} CPU x{s['cpu_ratio_to_raw16']:.2f}  FLIP x{s['flip'] / base['flip']:.2f}  "
              f"acceptance (SD face <= 1, background <= 0.5, CPU <= 1.5x, FLIP <= raw16): {'yes' if ok else 'no'}")
    if a.crops:
        new = presets.get("perception")
        name = next((o for o in opts if _is_default(OPTIONS[o], new)), None)
        sheet = {"raw16": firsts["raw16"]}
        if name and name != "raw16":
            sheet[name] = firsts[name]
        sheet["reference"] = ref
        p = Path(a.crops) / f"denoise_closeups_{'_'.join(sheet)}.png"
        contact_sheet(p, sheet, white)
        print(f"contact sheet (rows mouth, brow, eye, cheek; columns {', '.join(sheet)}): {p}")
    seeds = None
    if a.seeds > 0:
        seeds = seed_check(face, w, h, opts, ref, white, a.seeds)
        print(f"over {a.seeds} sample seeds (a seed per frame, the same for every option): mean +- standard error")
        for o, r in seeds.items():
            print(f"  {o:<16} FLIP {r['flip'][0]:.4f}  CPU {r['cpu_s_median']:.3f} s/frame  close-ups " + " ".join(
                f"{k} {m:.4f}+-{e:.4f}" for k, (m, e) in r["flip_crops"].items()), flush=True)
    pores = None
    if a.pores:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            pores = texture_check(face, w, h, a.ref_spp, Path(tmp), white, a.crops)
        print("pore face (synthetic albedo + normal-map detail), FLIP against the reference: " + ", ".join(
            f"{k} {v['flip']:.4f} (close-ups " + " ".join(f"{c} {x:.4f}" for c, x in v["flip_crops"].items()) + ")"
            for k, v in pores.items() if k in ("raw16", "new default"))
              + (f"; contact sheet {pores['sheet']}" if "sheet" in pores else ""))
    if a.json:
        Path(a.json).write_text(json.dumps({"variant": info.variant, "threads": info.threads, "size": [w, h],
                                            "frames": a.frames, "ref_spp": a.ref_spp, "options": res,
                                            "seeds": seeds, "pores": pores}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
