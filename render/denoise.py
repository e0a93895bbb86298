"""Denoising of path-traced frames with albedo and normal guides.

Methods (:data:`scenes.presets.DENOISE_METHODS`, chosen by the scene spec's ``denoise`` field):

``oidn``
    Intel Open Image Denoise, the ``RT`` filter (a U-Net trained on path-traced images),
    HDR input, ``quality`` from the scene's ``denoise_quality`` (default ``fast``), guided by the
    first-hit albedo and shading normal
    (a separate pass of Mitsuba's ``aov`` integrator at :data:`GUIDE_SPP` spp, box-filtered
    like the colour), given to OIDN as they are with ``cleanAux = false`` (its weights for noisy
    auxiliary images; OIDN does not filter them itself: prefiltering them, its advice for final
    frames, takes two more RT filter runs, measured at 320x240 on 2 threads 96 ms each against
    50 ms for the main filter).
    Through the ``pyoidn`` binding (PyPI; it ships OIDN's
    CPU library).  A. T. Afra, *Intel Open Image Denoise*, 2019-, https://www.openimagedenoise.org
    (the guided U-Net follows Chaitanya et al. 2017, "Interactive reconstruction of Monte
    Carlo image sequences using a recurrent denoising autoencoder", ACM TOG 36(4)).
``off``
    The raw path-traced frame (for studies that need unfiltered Monte Carlo estimates).

Determinism: OIDN runs on its own thread pool; :class:`OIDNDenoiser` sizes it like Dr.Jit's
(``AVSTIM_THREADS``) with thread affinity off.  With one thread the output is bit-identical
for identical inputs (tests/render/test_denoise.py); with several threads it was identical
in every run measured here too, but OIDN documents no such guarantee, so the one-thread
rule of the renderer applies to the denoised frames as well.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError
from scenes.presets import check_denoise

log = logging.getLogger(__name__)

GUIDES = ("albedo", "normal")
# Mitsuba `aov` integrator string for the guides: first-hit albedo and shading normal (world space)
AOV_SPEC = "albedo:albedo,nn:sh_normal"
# samples per pixel of the guide pass (at most the frame's spp): 4 until 2026-12-23, then 1; 2 with
# the nearest-texel skin maps (the last change of 2026-12-23) (render.texfilter; docs/denoising.md)
GUIDE_SPP = 2


def _check_image(name: str, a, shape=None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 3 or a.shape[2] != 3 or (shape is not None and a.shape != shape):
        want = f"{shape}" if shape is not None else "(H, W, 3)"
        raise AvstimError(f"denoise: the {name} image has shape {a.shape}; expected {want}")
    return np.ascontiguousarray(a, dtype=np.float32)


class OIDNDenoiser:
    """Intel Open Image Denoise ``RT`` filter on the CPU, one device and filter reused per
    frame.

    Parameters (keyword-only)
    ----------
    threads : OIDN worker threads (default: Dr.Jit's thread count, i.e. ``AVSTIM_THREADS``)
    quality : 'high' | 'balanced' | 'fast'
    """

    def __init__(self, *, threads: int | None = None, quality: str = "high"):
        try:
            import pyoidn
        except ImportError:
            raise AvstimError("denoise 'oidn' needs the pyoidn package (pip install pyoidn); or render with "
                              "--denoise off") from None
        qualities = {"high": pyoidn.OIDN_QUALITY_HIGH, "balanced": pyoidn.OIDN_QUALITY_BALANCED,
                     "fast": pyoidn.OIDN_QUALITY_FAST}
        if quality not in qualities:
            raise AvstimError(f"denoise quality {quality!r} is not known; use one of {', '.join(qualities)}")
        if threads is None:
            from render import backend

            threads = backend.info().threads or 0  # 0: OIDN's default (all cores)
        self.threads = int(threads)
        self.quality = quality
        self._pyoidn = pyoidn
        self._device = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CPU)
        self._device.set_int("numThreads", self.threads)
        self._device.set_bool("setAffinity", False)
        self._device.commit()
        self._check("device creation")
        v = int(self._device.get_int("version"))
        self.version = f"{v // 10000}.{v // 100 % 100}.{v % 100}"
        self._filter = pyoidn.Filter(self._device, pyoidn.OIDN_FILTER_TYPE_RT)
        self._quality = qualities[quality]
        self._shape = None

    def _check(self, what: str) -> None:
        err = self._device.get_error()
        if err:
            raise RuntimeError(f"Open Image Denoise {what} failed: {err}")

    def __call__(self, color: np.ndarray, albedo: np.ndarray | None = None,
                 normal: np.ndarray | None = None) -> np.ndarray:
        """Denoised linear RGB (H, W, 3) float32.

        color : (H, W, 3) float linear radiance (HDR); albedo : (H, W, 3) float in [0, 1];
        normal : (H, W, 3) float in [-1, 1].  The normal guide is used only with the albedo."""
        p = self._pyoidn
        color = _check_image("colour", color)
        images = {p.OIDN_IMAGE_COLOR: color}
        if albedo is not None:
            images[p.OIDN_IMAGE_ALBEDO] = np.clip(_check_image("albedo", albedo, color.shape), 0.0, 1.0)
            if normal is not None:
                images[p.OIDN_IMAGE_NORMAL] = np.clip(_check_image("normal", normal, color.shape), -1.0, 1.0)
        elif normal is not None:
            raise AvstimError("denoise: a normal guide needs the albedo guide too (OIDN's RT filter)")
        key = (color.shape, tuple(sorted(images)))
        flt = self._filter
        if key == self._shape:
            # the same images as the last call: new contents in the buffers OIDN already holds
            # (no commit, which re-plans the filter: ~5 ms a frame at 320x240)
            for name, img in images.items():
                np.copyto(self._keep[name], img)
        else:
            if self._shape is not None:
                for name in (p.OIDN_IMAGE_ALBEDO, p.OIDN_IMAGE_NORMAL):
                    flt.unset_image(name)
            images = {name: img.copy() for name, img in images.items()}
            images[p.OIDN_IMAGE_OUTPUT] = np.empty_like(color)
            for name, img in images.items():
                flt.set_image(name, img, p.OIDN_FORMAT_FLOAT3)
            flt.set_bool("hdr", True)
            flt.set_bool("cleanAux", False)
            flt.set_quality(self._quality)
            flt.commit()
            self._keep = images  # OIDN holds pointers to these buffers
            self._shape = key
        flt.execute()
        self._check("filter execution")
        return self._keep[p.OIDN_IMAGE_OUTPUT].copy()

    def summary(self, guides=GUIDES) -> dict:
        import importlib.metadata as md

        return {"denoiser": "oidn", "library": "Intel Open Image Denoise", "version": self.version,
                "binding": f"pyoidn {md.version('pyoidn')}", "filter": "RT", "hdr": True,
                "quality": self.quality, "guides": list(guides), "guides_prefiltered": False, "clean_aux": False,
                "threads": self.threads or "all cores"}

    def close(self) -> None:
        if getattr(self, "_filter", None) is not None:
            self._filter.release()
            self._filter = None
        if getattr(self, "_device", None) is not None:
            self._device.release()
            self._device = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


def make(method: str, **kw):
    """The denoiser for ``method`` (:data:`scenes.presets.DENOISE_METHODS`): a callable ``(color, albedo, normal) ->
    (H, W, 3)`` with ``summary()``, or ``None`` for ``'off'``."""
    check_denoise(method, "denoise method")
    if method == "off":
        return None
    return OIDNDenoiser(**kw)


def denoise(color: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None, *,
            method: str = "oidn", **kw) -> np.ndarray:
    """One-off denoise of a (H, W, 3) linear frame with optional (H, W, 3) guides;
    ``method='off'`` returns the colour unchanged (as float32)."""
    d = make(method, **kw)
    if d is None:
        return _check_image("colour", color)
    try:
        return d(color, albedo, normal)
    finally:
        d.close()
