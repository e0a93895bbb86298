"""Up-front checks of command-line values shared by the ``estimate`` and ``scans`` commands.

Each raises :class:`AvstimError` naming the option, the value and the fix, so that a bad
option fails before any (long) computation instead of after it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from render.errors import AvstimError


def output_file(value, option: str, *, example: str = "out.npz") -> Path:
    """``value`` as the path of an output *file*: not an existing folder, and its nearest
    existing parent must be a writable folder (missing folders are created on writing)."""
    p = Path(value)
    if p.is_dir():
        raise AvstimError(f"{option} {value}: is an existing folder; pass a file path such as {p / example}")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise AvstimError(f"{option} {value}: {parent} is a file, not a folder, so nothing can be written "
                                  "under it; pass an output path in a folder (or move that file)")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise AvstimError(f"{option} {value}: folder {parent} is not writable; pass an output path in a "
                                  "folder you can write to")
            break
    return p


def positive_fps(value, option: str = "--fps"):
    """``value`` (or None: the command's default) as a finite frame rate > 0 (Hz)."""
    if value is None:
        return None
    try:
        fps = float(value)
    except (TypeError, ValueError):
        fps = math.nan
    if not (math.isfinite(fps) and fps > 0):
        raise AvstimError(f"{option} {value}: the frame rate must be a positive, finite number of Hz "
                          "(e.g. 25); leave it out for the default")
    return fps
