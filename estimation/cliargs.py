"""Up-front checks of command-line values shared by the ``estimate`` and ``scans`` commands.

Each raises :class:`AvstimError` naming the option, the value and the fix, so that a bad
option fails before any (long) computation instead of after it.
"""

from __future__ import annotations

import math

from render.errors import AvstimError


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
