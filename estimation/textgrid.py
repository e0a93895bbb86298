"""Praat TextGrid reader (text files: the long and the short format; UTF-8, UTF-16 or Latin-1).

Praat writes a TextGrid as a stream of numbers and double-quoted strings (a quote inside a
string is doubled: ``""``); the long format adds labels (``xmin =``, ``intervals [3]:``)
and the short format leaves them out.  Both are read the way Praat reads them: the labels
are skipped and the values taken in order::

    "ooTextFile" "TextGrid" xmin xmax <exists> n_tiers
    per tier: class name xmin xmax n, then n x (xmin xmax text) for an "IntervalTier"
                                    or n x (time mark)      for a "TextTier"

Encodings: a byte-order mark decides (UTF-16 LE/BE, UTF-8); without one, NUL bytes in
every other position mean UTF-16 without a mark, else UTF-8, else Latin-1 (Praat's old
"try ISO Latin-1, then UTF-16" preference) with a log line.  Binary TextGrids
(``ooBinaryFile``) are refused: save the TextGrid as a text file in Praat.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)

SILENCE = "sil"  # label of empty intervals in the recording folder (as GRID's alignments)
_TOKEN = re.compile(r'"(?:[^"]|"")*"|<exists>|<absent>|\[[^\]\n]*\]'
                    r'|(?<![A-Za-z_?])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?')


@dataclass(frozen=True)
class Tier:
    """One tier.  ``kind`` is ``"interval"`` (``items``: (start, end, text)) or ``"point"``
    (``items``: (time, time, mark)); times in seconds."""

    name: str
    kind: str
    xmin: float
    xmax: float
    items: tuple[tuple[float, float, str], ...]

    def alignment(self, *, silence: str = SILENCE) -> tuple[tuple[str, ...], np.ndarray]:
        """(labels (N,), times (N, 2) start, end s) of an interval tier; empty or blank
        labels become ``silence`` (the recording folder's ``word_labels`` / ``word_times``)."""
        labels = tuple(t.strip() or silence for _, _, t in self.items)
        times = np.array([[a, b] for a, b, _ in self.items], dtype=np.float64).reshape(-1, 2)
        return labels, times


@dataclass(frozen=True)
class TextGrid:
    xmin: float
    xmax: float
    tiers: tuple[Tier, ...]
    path: str = ""

    def find(self, *names: str, kind: str = "interval") -> Tier | None:
        """The first tier of ``kind`` whose name is one of ``names`` (case-insensitive), or None."""
        want = [n.lower() for n in names]
        for n in want:
            for t in self.tiers:
                if t.kind == kind and t.name.strip().lower() == n:
                    return t
        return None


def decode(raw: bytes, where: str = "TextGrid") -> str:
    """TextGrid bytes -> text (see the module docstring for the encodings tried)."""
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        return raw.decode("utf-16")
    if raw.startswith(b"\xef\xbb\xbf"):
        return raw[3:].decode("utf-8")
    head = raw[:200]
    if len(head) >= 4 and head[1::2].count(0) > len(head) // 4:
        return raw.decode("utf-16-le")
    if len(head) >= 4 and head[0::2].count(0) > len(head) // 4:
        return raw.decode("utf-16-be")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        log.info("%s: not UTF-8 or UTF-16; read as ISO Latin-1", where)
        return raw.decode("latin-1")


def parse(text: str, where: str = "TextGrid") -> TextGrid:
    """Parse TextGrid text (long or short format)."""
    toks = [t for t in _TOKEN.findall(text) if not t.startswith("[")]
    pos = 0

    def take(kind: str, what: str):
        nonlocal pos
        if pos >= len(toks):
            raise AvstimError(f"{where}: ends early, at {what}; re-save the TextGrid from Praat as a text file")
        t = toks[pos]
        pos += 1
        if kind == "str":
            if not t.startswith('"'):
                raise AvstimError(f"{where}: expected a quoted {what}, found {t!r}; re-save the TextGrid from Praat")
            return t[1:-1].replace('""', '"')
        if kind == "flag":
            return t
        try:
            return float(t)
        except ValueError:
            raise AvstimError(f"{where}: expected a number for {what}, found {t[:40]!r}; re-save the TextGrid "
                              "from Praat as a text file") from None

    if "ooBinaryFile" in text[:40]:
        raise AvstimError(f"{where}: a binary TextGrid; save it from Praat as a text file (Save as text file)")
    ftype, oclass = take("str", "file type"), take("str", "object class")
    if not ftype.startswith("ooTextFile") or oclass != "TextGrid":
        raise AvstimError(f"{where}: file type {ftype!r}, object class {oclass!r}; expected a Praat TextGrid "
                          "(\"ooTextFile\", \"TextGrid\")")
    xmin, xmax = take("num", "xmin"), take("num", "xmax")
    if take("flag", "tiers flag") != "<exists>":
        return TextGrid(xmin, xmax, (), where)
    tiers = []
    for k in range(int(take("num", "the tier count"))):
        cls, name = take("str", f"tier {k + 1} class"), take("str", f"tier {k + 1} name")
        if cls not in ("IntervalTier", "TextTier"):
            raise AvstimError(f"{where}: tier {k + 1} ({name!r}) has class {cls!r}; expected IntervalTier or "
                              "TextTier")
        t0, t1, n = take("num", "tier xmin"), take("num", "tier xmax"), int(take("num", f"tier {name!r} size"))
        items = []
        for i in range(n):
            if cls == "IntervalTier":
                a, b = take("num", f"tier {name!r} interval {i + 1} xmin"), take("num", "interval xmax")
                items.append((a, b, take("str", f"tier {name!r} interval {i + 1} text")))
            else:
                a = take("num", f"tier {name!r} point {i + 1} time")
                items.append((a, a, take("str", f"tier {name!r} point {i + 1} mark")))
        tiers.append(Tier(name, "interval" if cls == "IntervalTier" else "point", t0, t1, tuple(items)))
    return TextGrid(xmin, xmax, tuple(tiers), where)


def read_textgrid(path: str | os.PathLike) -> TextGrid:
    """Read a Praat TextGrid text file (long or short format, UTF-8/UTF-16/Latin-1)."""
    path = Path(path)
    if not path.is_file():
        raise AvstimError(f"{path}: TextGrid not found; pass an existing Praat .TextGrid file")
    raw = path.read_bytes()
    if raw.startswith(b"ooBinaryFile"):
        raise AvstimError(f"{path}: a binary TextGrid; save it from Praat as a text file (Save as text file)")
    return parse(decode(raw, str(path)), str(path))
