"""Mitsuba/Dr.Jit backend selection — the one place that decides the variant.

Order of preference:

1. ``cuda_ad_<kind>`` when a CUDA device works;
2. ``llvm_ad_<kind>`` when a libLLVM >= 17 is found (Dr.Jit's LLVM backend aborts with
   "Cannot select ... fminimum" on LLVM 15/16, which Debian 12 ships as default);
3. ``scalar_<kind>`` with a warning that says how to get the fast path.

``DRJIT_LIBLLVM_PATH`` must be set *before* drjit is imported, so this module never
imports drjit at import time; call :func:`init` (or :func:`mitsuba`) first thing.
A ``DRJIT_LIBLLVM_PATH`` set by the user is respected (with a warning if its version is
known to be too old).  Set ``AVSTIM_VARIANT`` to force a variant (e.g. ``scalar_rgb``)
and ``AVSTIM_THREADS`` to fix the LLVM thread count.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import sys
from dataclasses import dataclass, field

from render.errors import AvstimError

log = logging.getLogger(__name__)

MIN_LLVM = 17
# Where distributions put libLLVM; searched in order, newest version wins.
LLVM_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
    "/usr/local/opt/llvm/lib/libLLVM*.dylib",
)
FAST_PATH_HINT = (
    "install LLVM >= 17 (Debian/Ubuntu: 'apt-get install -y libllvm19') or set "
    "DRJIT_LIBLLVM_PATH to a libLLVM >= 17; 'make demo' does this when run as root"
)
NO_LLVM_SENTINEL = "/nonexistent/avstim-no-usable-libLLVM.so"


def llvm_version_of(path: str) -> int | None:
    """Major LLVM version from a library path (``libLLVM.so.19.1``, ``libLLVM-17.so``,
    ``/usr/lib/llvm-18/lib/libLLVM.so``); ``None`` when the name does not say."""
    name = os.path.basename(path)
    for pattern in (r"libLLVM-(\d+)", r"libLLVM\.so\.(\d+)", r"libLLVM\.(\d+)\.dylib"):
        m = re.search(pattern, name)
        if m:
            return int(m.group(1))
    m = re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def find_llvm(min_version: int = MIN_LLVM, globs=LLVM_GLOBS) -> tuple[str | None, list[str]]:
    """Return (best libLLVM path with version >= min_version or None, all candidates seen)."""
    extra = []
    if os.environ.get("CONDA_PREFIX"):
        extra.append(os.path.join(os.environ["CONDA_PREFIX"], "lib", "libLLVM*.so*"))
    seen: list[str] = []
    best: tuple[int, str] | None = None
    for pattern in (*extra, *globs):
        for path in sorted(glob.glob(pattern)):
            if not os.path.isfile(path):
                continue
            seen.append(path)
            ver = llvm_version_of(path)
            if ver is None or ver < min_version:
                continue
            # prefer the highest version; for equal versions the most specific name
            key = (ver, len(os.path.basename(path)))
            if best is None or key > (best[0], len(os.path.basename(best[1]))):
                best = (ver, path)
    return (best[1] if best else None), seen


@dataclass
class BackendInfo:
    variant: str = ""
    backend: str = ""  # cuda | llvm | scalar
    llvm_path: str | None = None
    llvm_version: int | None = None
    llvm_source: str = ""  # "env", "found", "none"
    threads: int | None = None
    warnings: list[str] = field(default_factory=list)
    versions: dict = field(default_factory=dict)


_INFO: BackendInfo | None = None


def _prepare_llvm_env(info: BackendInfo) -> None:
    user = os.environ.get("DRJIT_LIBLLVM_PATH")
    if user and user != NO_LLVM_SENTINEL:
        info.llvm_path = user
        info.llvm_version = llvm_version_of(user)
        info.llvm_source = "env"
        bad = None
        if not os.path.isfile(user):
            bad = f"DRJIT_LIBLLVM_PATH={user} does not exist"
        elif info.llvm_version is not None and info.llvm_version < MIN_LLVM:
            bad = (f"DRJIT_LIBLLVM_PATH={user} is LLVM {info.llvm_version}; Dr.Jit aborts with LLVM < {MIN_LLVM} "
                   "('Cannot select ... fminimum')")
        if bad:
            alt, _ = find_llvm()
            fix = (f"a usable one is installed: unset DRJIT_LIBLLVM_PATH (avstim then finds it) or set it to {alt}"
                   if alt and alt != user else FAST_PATH_HINT)
            info.warnings.append(f"{bad}; {fix}")
        return
    path, _seen = find_llvm()
    if path:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
        info.llvm_path, info.llvm_version, info.llvm_source = path, llvm_version_of(path), "found"
    else:
        # Keep Dr.Jit from loading the system default (LLVM 15 on Debian 12 aborts the process).
        os.environ["DRJIT_LIBLLVM_PATH"] = NO_LLVM_SENTINEL
        info.llvm_source = "none"


def init(kind: str = "rgb", *, threads: int | None = None) -> BackendInfo:
    """Choose and set the Mitsuba variant for ``kind`` ('rgb', 'spectral', 'mono').

    Idempotent for the same kind; a later call with another kind switches variants on the
    same backend.  Returns a :class:`BackendInfo` for ``avstim doctor`` and sidecars.
    """
    global _INFO
    if kind not in ("rgb", "spectral", "mono"):
        raise AvstimError(f"backend kind {kind!r} is not known; use one of 'rgb', 'spectral', 'mono'")
    if _INFO is None:
        info = BackendInfo()
        if "drjit" not in sys.modules:
            _prepare_llvm_env(info)
        else:
            info.llvm_path = os.environ.get("DRJIT_LIBLLVM_PATH")
            info.llvm_version = llvm_version_of(info.llvm_path or "")
            info.llvm_source = "env"
        import drjit as dr

        # Fix the thread count before the LLVM backend starts its pool: shrinking a running
        # pool is lazy, so work right after a late set_thread_count() could still see the
        # old count.  (The different noise patterns once blamed on the thread count came
        # from the scene's emitter order: see scenes.presets.load_scene.)
        n = threads if threads is not None else os.environ.get("AVSTIM_THREADS")
        if n is not None:
            try:
                n = int(n)
            except ValueError:
                n = -1
            if n < 1:
                src = "threads" if threads is not None else "AVSTIM_THREADS"
                raise AvstimError(f"{src}={threads if threads is not None else os.environ['AVSTIM_THREADS']!r}: "
                                  "give a positive whole number of LLVM threads (or unset it: all cores)")
            dr.set_thread_count(n)
        import mitsuba as mi

        forced = os.environ.get("AVSTIM_VARIANT")
        if forced:
            info.backend = forced.split("_")[0]
        elif dr.has_backend(dr.JitBackend.CUDA):
            info.backend = "cuda"
        elif info.llvm_source != "none" and dr.has_backend(dr.JitBackend.LLVM) and (
                info.llvm_version is None or info.llvm_version >= MIN_LLVM):
            info.backend = "llvm"
        else:
            info.backend = "scalar"
            why = ("the libLLVM that DRJIT_LIBLLVM_PATH names is not usable (see above)" if info.llvm_source == "env"
                   else f"no libLLVM >= {MIN_LLVM}")
            msg = (f"no working CUDA device and {why}: rendering with the slow "
                   f"scalar variant (about 10-50x slower); to get the fast path, {FAST_PATH_HINT}")
            info.warnings.append(msg)
        info.versions = {"mitsuba": mi.__version__, "drjit": dr.__version__, "python": sys.version.split()[0]}
        _INFO = info
        for w in info.warnings:
            log.warning(w)
    info = _INFO
    import drjit as dr
    import mitsuba as mi

    forced = os.environ.get("AVSTIM_VARIANT")
    if forced:
        variant = forced
    elif info.backend == "scalar":
        variant = f"scalar_{kind}"
    else:
        variant = f"{info.backend}_ad_{kind}"
    if variant not in mi.variants():
        raise AvstimError(f"Mitsuba variant {variant!r} is not in this build ({', '.join(mi.variants())}); "
                          "unset AVSTIM_VARIANT or pick one of those")
    if mi.variant() != variant:
        try:
            mi.set_variant(variant)
        except (ImportError, RuntimeError) as exc:
            raise AvstimError(f"Mitsuba variant {variant!r} cannot start here ({str(exc).splitlines()[0]}); "
                              + ("AVSTIM_VARIANT asks for it: unset it or pick a variant this machine runs, e.g. "
                                 "llvm_ad_rgb or scalar_rgb" if forced else "run 'avstim doctor'")) from None
    info.variant = variant
    if info.backend == "llvm":
        info.threads = int(dr.thread_count())
    return info


def mitsuba(kind: str = "rgb"):
    """``init(kind)`` and return the configured ``mitsuba`` module."""
    init(kind)
    import mitsuba as mi

    return mi


def info() -> BackendInfo:
    """The current selection (initialising with 'rgb' if nothing was chosen yet)."""
    return _INFO if _INFO is not None else init()
