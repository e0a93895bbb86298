"""Line numbers of TOML keys, for line-precise job-file errors.

:mod:`tomllib` parses the values but keeps no positions.  :func:`key_lines` scans the
text once more and records, for every ``key = value`` line, its table path, e.g.
``("job", "fps")``, ``("stimulus", 1, "audio")`` (``[[stimulus]]`` tables are counted
from 0) or ``("conditions", "snr_db")``.  It understands table headers, arrays of
tables, dotted keys, quoted keys, comments, strings (basic, literal, multi-line) and
values spanning several lines (arrays, inline tables); it does not validate — tomllib
already did.
"""

from __future__ import annotations

import re

_BARE = r"[A-Za-z0-9_-]+"
_KEYPART = rf"(?:{_BARE}|\"(?:[^\"\\]|\\.)*\"|'[^']*')"
_KEY = rf"{_KEYPART}(?:\s*\.\s*{_KEYPART})*"
_HEADER = re.compile(rf"^\s*(\[\[?)\s*({_KEY})\s*\]\]?")
_ASSIGN = re.compile(rf"^\s*({_KEY})\s*=")
_PART = re.compile(_KEYPART)


def _split_key(text: str) -> tuple[str, ...]:
    out = []
    for m in _PART.finditer(text):
        p = m.group(0)
        if p[0] in "\"'":
            p = p[1:-1]
        out.append(p)
    return tuple(out)


def _scan_value(line: str, start: int, depth: int, mstring: str | None) -> tuple[int, str | None]:
    """Bracket depth after ``line[start:]``, skipping strings and comments."""
    i, n = start, len(line)
    while i < n:
        if mstring:
            j = line.find(mstring, i)
            if j < 0:
                return depth, mstring
            i, mstring = j + 3, None
            continue
        c = line[i]
        if c == "#":
            break
        if line.startswith('"""', i) or line.startswith("'''", i):
            mstring = line[i:i + 3]
            i += 3
            continue
        if c == '"':
            i += 1
            while i < n and line[i] != '"':
                i += 2 if line[i] == "\\" else 1
        elif c == "'":
            j = line.find("'", i + 1)
            i = n if j < 0 else j
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        i += 1
    return depth, mstring


def key_lines(text: str) -> dict[tuple, int]:
    """Map table paths (tuples of keys / array-table indices) to 1-based line numbers.

    Table headers are recorded under their own path (``("stimulus", 0)`` for the first
    ``[[stimulus]]``, ``("conditions",)`` for ``[conditions]``).
    """
    lines: dict[tuple, int] = {}
    counts: dict[tuple, int] = {}
    table: tuple = ()
    depth, mstring = 0, None
    for no, line in enumerate(text.splitlines(), start=1):
        if depth == 0 and mstring is None:
            h = _HEADER.match(line)
            if h:
                name = _split_key(h.group(2))
                if h.group(1) == "[[":
                    k = counts.get(name, -1) + 1
                    counts[name] = k
                    table = (*name, k)
                else:
                    table = name
                lines.setdefault(table, no)
                continue
            a = _ASSIGN.match(line)
            if a:
                key = (*table, *_split_key(a.group(1)))
                lines.setdefault(key, no)
                depth, mstring = _scan_value(line, a.end(), 0, None)
                continue
        else:
            depth, mstring = _scan_value(line, 0, depth, mstring)
    return lines


def unclosed_value_line(text: str, at: int | None = None) -> int | None:
    """The line of the ``key = value`` whose value (array, inline table, multi-line string) is
    open at line ``at`` (1-based; None: the end of the text) and never closed, else None.

    For such a syntax error :mod:`tomllib` reports where it gave up: "at end of document"
    (no line) or a later line; the mistake is on the line that opened the value.  A value that
    does close later (a missing comma inside a multi-line array) gives None: tomllib's line is
    the right one then."""
    depth, mstring, start = 0, None, None
    lines = text.splitlines()
    for no, line in enumerate(lines, start=1):
        if depth == 0 and mstring is None:
            if at is not None and no >= at:
                return None  # nothing open where tomllib stopped
            a = None if _HEADER.match(line) else _ASSIGN.match(line)
            if a:
                depth, mstring = _scan_value(line, a.end(), 0, None)
                start = no
        else:
            depth, mstring = _scan_value(line, 0, depth, mstring)
    return start if (depth > 0 or mstring is not None) else None


class Locator:
    """``line(path)``: the line of ``path``, else of its longest recorded prefix, else 1."""

    def __init__(self, text: str):
        self.lines = key_lines(text)

    def line(self, *path) -> int:
        path = tuple(path)
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return 1
