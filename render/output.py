"""Frame outputs: linear OpenEXR (atomic) and display-referred 8-bit through colour-science."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from render.errors import AvstimError

# Rec. ITU-R BT.709 / sRGB primaries and D65 white (Mitsuba's *_rgb working space)
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
DISPLAYS = ("srgb",)


def write_exr(path: Path, rgb: np.ndarray, *, frame: int, fps: float, inputs_sha256: str) -> Path:
    """Write linear scene-referred RGB (H, W, 3) float32 to ``path`` atomically."""
    import OpenEXR

    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise AvstimError(f"{path}: frame has shape {rgb.shape}; expected (H, W, 3)")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "chromaticities": REC709_CHROMATICITIES, "framenumber": int(frame),
              "avstim_time_s": f"{frame / fps:.9f}", "avstim_fps": f"{fps:.9g}",
              "avstim_inputs_sha256": inputs_sha256}
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".exr", dir=path.parent)
    os.close(fd)
    try:
        OpenEXR.File(header, {"RGB": rgb}).write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def to_display(rgb: np.ndarray, *, white: float, display: str = "srgb", bits: int = 8):
    """Display values from linear RGB: scale so that ``white`` (the radiance of a
    reference white card) maps to display white, then the display's inverse EOTF.

    Returns (uint array (H, W, 3), fraction of clipped pixels).
    """
    import colour

    if display not in DISPLAYS:
        raise AvstimError(f"display profile {display!r} is not known; valid: {', '.join(DISPLAYS)}")
    x = np.asarray(rgb, dtype=np.float64) / float(white)
    clipped = float(np.mean((x > 1.0).any(axis=-1)))
    v = colour.cctf_encoding(np.clip(x, 0.0, 1.0), function="sRGB")
    top = (1 << bits) - 1
    dtype = np.uint8 if bits <= 8 else np.uint16
    return np.round(v * top).astype(dtype), clipped
