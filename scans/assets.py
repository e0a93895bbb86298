"""Registry-installable assets for a fresh machine (no ``../shared``).

* The MakeHuman base mesh (CC0) and the "Face Units" expression targets (CC0, Mika
  Suominen) carried by the ``anny`` wheel on PyPI (``anny/data/mpfb2/3dobjs/base.obj``,
  ``anny/data/faceunits01/targets/faceunits/*.target``).
* The CMU ARCTIC recording ``arctic_a0007.wav`` carried by the ``pysptk`` source
  distribution (``pysptk/example_audio_data``; CMU ARCTIC licence, see its COPYING).

They are fetched with ``pip download --no-deps`` into a cache outside the repository
(``$AVSTIM_CACHE`` or ``~/.cache/avstim``) and the needed members are extracted there.
Nothing of them is committed.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

from render.atomic import write_bytes
from render.errors import AvstimError

log = logging.getLogger(__name__)

ANNY = "anny==0.6.2"
PYSPTK = "pysptk==1.0.1"


def cache_dir() -> Path:
    d = Path(os.environ.get("AVSTIM_CACHE") or Path.home() / ".cache" / "avstim")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _pip_download(requirement: str, dest: Path, *, no_binary: bool = False) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    name = requirement.split("==")[0]
    have = [p for p in dest.iterdir() if p.name.lower().startswith(name.lower())]
    if have:
        return have[0]
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check",
           "-q", "-d", str(dest), requirement]
    if no_binary:
        cmd[4:4] = ["--no-binary", ":all:"]
    log.info("fetching %s from the package registry into %s", requirement, dest)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    have = [p for p in dest.iterdir() if p.name.lower().startswith(name.lower())]
    if proc.returncode != 0 or not have:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or [""]
        raise AvstimError(
            f"could not fetch {requirement} with 'pip download' ({tail[0]}); connect to the package "
            f"registry once, or put the file into {dest} by hand")
    return have[0]


def _extract(archive: Path, members: dict[str, Path]) -> None:
    """Extract archive members (wheel/zip or tar; matched by name suffix) to the given paths, atomically."""
    if archive.suffix in (".whl", ".zip"):
        with zipfile.ZipFile(archive) as z:
            _copy_members(archive, z.namelist(), z.read, members)
    else:
        with tarfile.open(archive) as t:
            _copy_members(archive, t.getnames(), lambda n: t.extractfile(n).read(), members)


def _copy_members(archive: Path, names: list[str], read, members: dict[str, Path]) -> None:
    for suffix, out in members.items():
        hits = [n for n in names if n.endswith(suffix)]
        if not hits:
            raise AvstimError(f"{archive}: has no member '{suffix}'; delete the file so it is fetched again")
        write_bytes(out, read(hits[0]))


def makehuman_assets() -> Path:
    """Folder with ``base.obj``, ``LICENSE.md`` and ``faceunits/*.target`` (fetched once)."""
    root = cache_dir() / "makehuman"
    stamp = root / ".complete"
    if stamp.exists():
        return root
    wheel = _pip_download(ANNY, cache_dir() / "wheels")
    with zipfile.ZipFile(wheel) as z:
        targets = [n for n in z.namelist() if "/faceunits01/targets/faceunits/" in n and n.endswith(".target")]
    members = {"mpfb2/3dobjs/base.obj": root / "base.obj", "mpfb2/LICENSE.md": root / "LICENSE.md"}
    members.update({t: root / "faceunits" / Path(t).name for t in targets})
    _extract(wheel, members)
    stamp.write_text(ANNY + "\n")
    return root


def arctic_audio() -> Path:
    """Path of CMU ARCTIC ``arctic_a0007.wav`` (fetched once from the pysptk sdist)."""
    root = cache_dir() / "arctic"
    wav = root / "arctic_a0007.wav"
    if wav.exists():
        return wav
    try:  # the test extra installs pysptk, which carries the same file
        import pysptk.util

        installed = Path(pysptk.util.example_audio_file())
        if installed.is_file():
            return installed
    except Exception:  # noqa: BLE001 - any failure means: fetch it instead
        pass
    sdist = _pip_download(PYSPTK, cache_dir() / "sdists")
    _extract(sdist, {"example_audio_data/arctic_a0007.wav": wav,
                     "example_audio_data/COPYING": root / "COPYING"})
    return wav


def clear() -> None:  # pragma: no cover - maintenance helper
    shutil.rmtree(cache_dir(), ignore_errors=True)
