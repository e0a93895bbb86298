"""Atomic file output: write to a temp file beside the target, then rename into place.

A crash or error leaves the previous file (or nothing) — never a half-written one.
The temp file gets the permissions a plain ``open()`` would give (0o666 & ~umask), not
``mkstemp``'s 0o600, so outputs on shared cluster storage stay readable by the group.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None):
    """Yield a temp path beside ``path``; on success it is renamed to ``path``.

    ``suffix`` defaults to the target's suffix (libraries that pick the format from the
    file name, like ``np.savez`` or OpenEXR, then see the right one).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix if suffix is None else suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)
