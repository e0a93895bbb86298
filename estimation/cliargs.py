"""Up-front checks of command-line values shared by the ``estimate``, ``render`` and ``scans`` commands
and the farm's job files.

Each raises :class:`AvstimError` naming the option, the value and the fix, so that a bad
option fails before any (long) computation instead of after it.

Frame rates (:func:`parse_fps`) are exact rationals: ``25``, ``50``, ``"30000/1001"``, ``"2997/100"``.
A decimal within 0.005 fps of an NTSC rate ``N * 1000 / 1001`` (N = 24, 30, 48, 60, 120, 240: 23.976,
29.97, 59.94, ...) is taken as that rate, with a warning, as video tools write those rates; give
the fraction (``"2997/100"``) for exactly 29.97 fps.  A float stored by avstim (the track's or
sidecar's ``fps``) reads back to the same fraction with :func:`fps_fraction`.
"""

from __future__ import annotations

import logging
import math
from fractions import Fraction

from render.errors import AvstimError

log = logging.getLogger(__name__)

NTSC_BASES = (24, 30, 48, 60, 120, 240)
NTSC_SNAP_FPS = 0.005
MAX_DENOMINATOR = 1001  # the video's time base and the EXR header's rational (render.video, render.exr)


def fps_fraction(fps) -> Fraction:
    """The exact rate of a frame rate avstim stores as a float (``float(30000/1001)`` -> 30000/1001):
    the nearest fraction with a denominator of at most :data:`MAX_DENOMINATOR`, as the video and
    EXR writers take it."""
    return Fraction(fps).limit_denominator(MAX_DENOMINATOR)


def fps_text(fps) -> str:
    """``"25"``, ``"30000/1001"``: the exact rate (:func:`fps_fraction`) as text."""
    r = fps_fraction(fps)
    return str(r.numerator) if r.denominator == 1 else f"{r.numerator}/{r.denominator}"


def _fraction_of(value) -> Fraction | None:
    """``value`` (number, Fraction or text ``N``, ``N.M``, ``N/D``) as a Fraction; None if it is none."""
    if isinstance(value, bool):
        return None
    if isinstance(value, Fraction):
        return value
    if isinstance(value, str):
        text = value.strip()
        num, slash, den = text.partition("/")
        try:
            if slash:
                return Fraction(int(num), int(den)) if int(den) != 0 else None
            return _decimal(float(text), text)
        except ValueError:
            return None
    try:
        return _decimal(float(value), None)
    except (TypeError, ValueError, OverflowError):
        return None


def _decimal(x: float, text: str | None) -> Fraction | None:
    if not (math.isfinite(x) and x > 0):
        return None
    for n in NTSC_BASES:
        ntsc = Fraction(1000 * n, 1001)
        if x != n and abs(x - float(ntsc)) <= NTSC_SNAP_FPS:
            return ntsc
    return Fraction(text) if text is not None and "e" not in text.lower() else Fraction(x)


def parse_fps(value, option: str = "--fps", *, warn: bool = True) -> Fraction:
    """``value`` (25, 29.97, ``"30000/1001"``, a Fraction) as an exact positive frame rate.

    A decimal near an NTSC rate is snapped to it (29.97 -> 30000/1001) with a warning (``warn``);
    a rate whose fraction needs a denominator over :data:`MAX_DENOMINATOR` is rounded to the nearest
    one that does not, with a warning.  AvstimError naming ``option`` for anything else."""
    r = _fraction_of(value)
    if r is None or r <= 0:
        raise AvstimError(f"{option} {value}: the frame rate must be a positive, finite number of Hz or a fraction "
                          "(e.g. 25, 50 or 30000/1001); leave it out for the default")
    asked = float(r)  # the rate as written (a decimal's float before any NTSC snap, see _decimal)
    if not (isinstance(value, Fraction) or (isinstance(value, str) and "/" in value)):
        asked = float(value)
    if r.denominator > MAX_DENOMINATOR:
        r = r.limit_denominator(MAX_DENOMINATOR)
        if r <= 0:
            raise AvstimError(f"{option} {value}: the frame rate is too small; give at least 1/{MAX_DENOMINATOR} Hz")
    if warn and float(r) != asked:
        log.warning("%s %s taken as %s fps (%.9g)%s", option, value, fps_text(r), float(r),
                    "; give the fraction (e.g. 2997/100) for another exact rate" if r.denominator == 1001 else "")
    return r


def positive_fps(value, option: str = "--fps"):
    """``value`` (or None: the command's default) as a finite frame rate > 0 (Hz, a float whose
    :func:`fps_fraction` is the exact rate :func:`parse_fps` read)."""
    if value is None:
        return None
    return float(parse_fps(value, option))


def fps_arg(text: str):
    """argparse ``type`` of ``--fps``: the exact rate (a Fraction: ``--fps 30`` == 30) when ``text``
    needs no snapping or rounding, else ``text`` itself, for the command to check with
    :func:`parse_fps` once logging is set up (its warning, or its AvstimError naming the option)."""
    try:
        r = parse_fps(text, warn=False)
    except AvstimError:
        return text
    return r if "/" in text or float(r) == float(text) else text
