import os
import subprocess
import sys

import pytest

from render import backend


@pytest.mark.parametrize("path,version", [
    ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", 19),
    ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", 15),
    ("/usr/lib/llvm-18/lib/libLLVM.so", 18),
    ("/usr/lib/x86_64-linux-gnu/libLLVM-17.so", 17),
    ("/opt/homebrew/opt/llvm/lib/libLLVM.dylib", None),
])
def test_llvm_version_from_name(path, version):
    assert backend.llvm_version_of(path) == version


def test_find_llvm_prefers_new_enough(tmp_path):
    for name in ("libLLVM-15.so.1", "libLLVM-14.so", "libLLVM.so.19.1", "libLLVM-17.so"):
        (tmp_path / name).write_bytes(b"")
    best, seen = backend.find_llvm(globs=(str(tmp_path / "libLLVM*"),))
    assert best.endswith("libLLVM.so.19.1") and len(seen) == 4
    for name in ("libLLVM.so.19.1", "libLLVM-17.so"):
        (tmp_path / name).unlink()
    best, _ = backend.find_llvm(globs=(str(tmp_path / "libLLVM*"),))
    assert best is None


def _doctor(env):
    return subprocess.run([sys.executable, "-m", "render.cli", "doctor", "--json"], capture_output=True,
                          text=True, env=env, timeout=120)


def test_doctor_names_llvm_variant_when_llvm_found():
    best, _ = backend.find_llvm()
    if best is None:
        pytest.skip("no libLLVM >= 17 on this machine")
    env = {k: v for k, v in os.environ.items() if k not in ("DRJIT_LIBLLVM_PATH", "AVSTIM_VARIANT")}
    r = _doctor(env)
    assert r.returncode == 0, r.stderr
    import json

    rep = json.loads(r.stdout)
    assert rep["variant"] == "llvm_ad_rgb" and rep["llvm_path"] == best and rep["threads"] >= 1


def test_scalar_fallback_warns_with_fix(tmp_path):
    """A too-old libLLVM named by the user is not used blindly: avstim warns how to fix it."""
    env = {k: v for k, v in os.environ.items() if k != "AVSTIM_VARIANT"}
    env["DRJIT_LIBLLVM_PATH"] = str(tmp_path / "missing" / "libLLVM-15.so.1")
    r = _doctor(env)
    assert r.returncode == 0, r.stderr
    import json

    rep = json.loads(r.stdout)
    assert rep["variant"] == "scalar_rgb"
    assert any("libllvm19" in w for w in rep["warnings"])


@pytest.mark.parametrize("var, value, match", [
    ("AVSTIM_THREADS", "-1", r"AVSTIM_THREADS='-1': give a positive whole number of LLVM threads"),
    ("AVSTIM_THREADS", "abc", r"AVSTIM_THREADS='abc': give a positive whole number"),
    ("AVSTIM_VARIANT", "cuda_ad_rgb", r"variant 'cuda_ad_rgb' cannot start here .*AVSTIM_VARIANT asks for it"),
])
def test_bad_backend_environment_is_a_one_line_error(var, value, match):
    import re

    if var == "AVSTIM_VARIANT":
        if backend.init("rgb").backend == "cuda":
            pytest.skip("this machine has a CUDA device: the variant starts")
    env = dict(os.environ, **{var: value})
    r = _doctor(env)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert re.search(match, r.stderr), r.stderr
