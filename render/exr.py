"""Linear OpenEXR frames: write (atomic) and read — part of the base layer.

The base layer (``render.errors``, ``render.atomic``, ``render.exr``, ``render.imageio``) imports
no other project module except each other, and not Mitsuba: estimation, scans and scenes may use
it freely (see the README's Layout).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from render.atomic import atomic_path
from render.errors import AvstimError

# Rec. ITU-R BT.709 / sRGB primaries and D65 white (Mitsuba's *_rgb working space)
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)


def _timecode(frame: int, fps: float):
    """SMPTE ST 12-1 time code (non-drop) for frame ``frame`` at ``fps``, or None.

    Nominal integer rates up to 30 count frames; even rates up to 60 (50, 59.94, 60) count
    frame pairs, the second frame of a pair flagged by the field-phase bit (ST 12-1's
    high-frame-rate convention); above 60 fps, or odd rates above 30, there is no SMPTE
    time code and None is returned (the header keeps ``framenumber`` and the time in s)."""
    import OpenEXR

    nominal = max(1, int(round(fps)))
    pairs = nominal > 30
    if pairs and (nominal > 60 or nominal % 2):
        return None
    f = int(frame)
    tc = OpenEXR.TimeCode()
    tc.hours = (f // (3600 * nominal)) % 24
    tc.minutes = (f // (60 * nominal)) % 60
    tc.seconds = (f // nominal) % 60
    tc.frame = (f % nominal) // 2 if pairs else f % nominal
    tc.fieldPhase = bool(pairs and f % 2)
    tc.dropFrame = False
    return tc


EXR_COMPRESSION = {"none": "NO_COMPRESSION", "zip": "ZIP_COMPRESSION", "zips": "ZIPS_COMPRESSION",
                   "piz": "PIZ_COMPRESSION", "rle": "RLE_COMPRESSION"}
"""The lossless OpenEXR compressions (name -> OpenEXR constant): every one reads back bit for bit."""
DEFAULT_COMPRESSION = "zip"
# Stimulus frames are stored as 16-bit half floats by default (avstim render, demo, farm): a rendered
# float32 frame compresses by 4-5 % only (its low mantissa bits are noise), half floats + ZIP are 3.96x
# smaller (benchmarks/exr_size.py, 320x240 denoised frames: 233,586 against 926,036 bytes).  The
# frame is rounded to half (relative error <= 2^-11, far below the 8/10-bit display step and the
# Monte Carlo noise) *before* it is displayed and encoded, so the stored EXR is the exact frame of
# record: it reads back identical and the video is bit-exact to it.  float32 frames: exr_half = false
# (farm) / --exr-float32 (render).
DEFAULT_HALF = True


def check_exr_options(compression: str, half: bool, *, where: str = "EXR") -> None:
    """:class:`AvstimError` naming ``where`` (the option or job key) unless ``compression`` is one of
    :data:`EXR_COMPRESSION` and ``half`` a bool."""
    if compression not in EXR_COMPRESSION:
        raise AvstimError(f"{where}: EXR compression {compression!r} is not known; use one of "
                          f"{', '.join(EXR_COMPRESSION)} (all lossless; default {DEFAULT_COMPRESSION})")
    if not isinstance(half, bool):
        raise AvstimError(f"{where}: half-float {half!r} is not true or false")


def as_stored(rgb: np.ndarray, *, half: bool = False) -> np.ndarray:
    """(H, W, 3) float32: ``rgb`` as :func:`write_exr` stores it and :func:`read_exr` reads it back:
    the same float32 values, or (``half``) each rounded to the nearest IEEE half float (relative
    error <= 2**-11, about 0.05 %; values above 65504 become inf).  The frame loop converts
    this image for display, so a video and the EXR frames it was made from always agree."""
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if not half:
        return rgb
    with np.errstate(over="ignore"):
        return rgb.astype(np.float16).astype(np.float32)


def write_exr(path: Path, rgb: np.ndarray, *, frame: int, fps: float, inputs_sha256: str,
              compression: str = DEFAULT_COMPRESSION, half: bool = False) -> Path:
    """Write linear scene-referred RGB (H, W, 3) float32 to ``path`` atomically.

    ``compression``: one of :data:`EXR_COMPRESSION`, all lossless (default ``zip``); ``half``:
    store 16-bit half floats instead of 32-bit floats (lossy: :func:`as_stored`).  Measured on a
    denoised 320x240 16-spp frame of the default face (benchmarks/exr_size.py): float32 ZIP
    saves about 4 % (PIZ 5 %, at 3x ZIP's write time), as the low mantissa bits of a rendered
    float are noise that no lossless coder removes; half-float halves the data and then
    compresses too, to about a quarter of the uncompressed float32 frame.

    Header: BT.709 chromaticities, ``framenumber``, ``timeCode`` (SMPTE, non-drop, at the
    nominal integer rate; frame pairs at 50/60 fps, none above 60: :func:`_timecode`),
    ``framesPerSecond`` (exact rational), the frame's time in seconds and the inputs' sha256.
    """
    import fractions

    import OpenEXR

    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise AvstimError(f"{path}: frame has shape {rgb.shape}; expected (H, W, 3)")
    check_exr_options(compression, half, where=str(path))
    r = fractions.Fraction(fps).limit_denominator(1001)
    header = {"compression": getattr(OpenEXR, EXR_COMPRESSION[compression]), "type": OpenEXR.scanlineimage,
              "chromaticities": REC709_CHROMATICITIES, "framenumber": int(frame),
              "framesPerSecond": r,  # written as an OpenEXR rational
              "avstim_time_s": f"{frame / fps:.9f}", "avstim_fps": f"{fps:.9g}",
              "avstim_inputs_sha256": inputs_sha256}
    tc = _timecode(frame, fps)
    if tc is not None:
        header["timeCode"] = tc
    if half:
        with np.errstate(over="ignore"):
            rgb = rgb.astype(np.float16)
    path = Path(path)
    with atomic_path(path) as tmp:
        OpenEXR.File(header, {"RGB": rgb}).write(str(tmp))
    return path


def read_exr(path: Path) -> tuple[np.ndarray, dict]:
    """(H, W, 3) float32 and the header of an EXR written by :func:`write_exr` (half-float
    channels are widened to float32, exactly)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise AvstimError(f"{path}: EXR file not found")
    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            rgb = np.asarray(ch["RGB"].pixels, dtype=np.float32)
        elif all(c in ch for c in "RGB"):
            rgb = np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], -1)
        else:
            raise AvstimError(f"{path}: no RGB channels (has {', '.join(ch)})")
        return rgb, dict(f.header())
