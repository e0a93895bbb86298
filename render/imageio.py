"""8-bit image files (PNG, JPEG): read and write (atomic) — part of the base layer.

Decoding and encoding are FFmpeg's, through PyAV (already the project's video library), so the
base layer needs no Mitsuba: scans read scan textures and write baked maps with it, render writes
contact sheets and calibration charts with it.  Linear EXR frames are :mod:`render.exr`.

Note: FFmpeg's JPEG decoder rounds its inverse DCT differently from libjpeg (what Mitsuba's
``Bitmap`` uses): the same JPEG decodes to values within a few code values of libjpeg's
(measured on the Lee Perry-Smith albedo, 1024x1024: mean 0.70, max 7 of 255).
PNG is lossless either way.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from render.atomic import atomic_path
from render.errors import AvstimError

WRITABLE = (".png",)


def read_image(path: str | os.PathLike, *, what: str = "image") -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of a PNG / JPEG (any format FFmpeg decodes as a still), or of an
    EXR (linear values clipped to [0, 1] and scaled to 0..255, as a texture preview).

    Raises :class:`AvstimError` naming the file when it is missing or cannot be decoded.
    """
    import av

    path = Path(path)
    if not path.is_file():
        raise AvstimError(f"{path}: {what} file not found; pass an existing PNG or JPEG file")
    if path.suffix.lower() == ".exr":
        from render.exr import read_exr

        rgb, _ = read_exr(path)
        return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    try:
        with av.open(str(path)) as c:
            frame = next(c.decode(video=0))
            return np.ascontiguousarray(frame.to_ndarray(format="rgb24"))
    except (av.FFmpegError, StopIteration, ValueError, OSError) as exc:
        raise AvstimError(f"{path}: cannot read the {what} ({exc.__class__.__name__}); use PNG or JPEG") from None


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write (H, W, 3) uint8 RGB as a PNG, atomically (temp file, then rename).  The values are
    written as they are (display-referred code values: no transfer curve is applied)."""
    import av

    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise AvstimError(f"{path}: image has shape {rgb.shape} and dtype {rgb.dtype}; expected (H, W, 3) uint8")
    if path.suffix.lower() not in WRITABLE:
        raise AvstimError(f"{path}: images are written as PNG; end the file name in .png")
    with atomic_path(path) as tmp:
        with av.open(str(tmp), "w", format="image2") as out:
            s = out.add_stream("png", rate=1)
            s.width, s.height, s.pix_fmt = rgb.shape[1], rgb.shape[0], "rgb24"
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            for packet in s.encode(frame):
                out.mux(packet)
            for packet in s.encode():
                out.mux(packet)
    return path


def image_size(path: str | os.PathLike, *, what: str = "image") -> tuple[int, int]:
    """(width, height) of a PNG / JPEG from its header (FFmpeg's stream parameters; nothing is
    decoded).  Raises :class:`AvstimError` naming the file when it is missing or unreadable."""
    import av

    path = Path(path)
    if not path.is_file():
        raise AvstimError(f"{path}: {what} file not found; pass an existing PNG or JPEG file")
    try:
        with av.open(str(path)) as c:
            cc = c.streams.video[0].codec_context
            w, h = int(cc.width), int(cc.height)
    except (av.FFmpegError, IndexError, ValueError, OSError) as exc:
        raise AvstimError(f"{path}: cannot read the {what} ({exc.__class__.__name__}); use PNG or JPEG") from None
    if w < 1 or h < 1:
        raise AvstimError(f"{path}: cannot read the {what} (its header gives no picture size); use PNG or JPEG")
    return w, h
