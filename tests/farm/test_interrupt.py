"""Ctrl-C and SIGTERM of a 2-worker local-cluster run: the signal goes to the whole process group
(as a terminal's Ctrl-C and SLURM's scancel do), the run prints one line, exits 130 / 143,
leaves its lock free and no temp file or process behind."""

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _group_alive(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid``, from /proc."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid pgrp ...
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


def _terminal_signals():
    """The run's SIGINT/SIGTERM as a terminal gives them: a test run started in the background by a
    non-interactive shell (``make test &``) inherits SIGINT ignored, which the CLI keeps on purpose
    (tests/render/test_stimulus.py::test_a_signal_the_parent_ignores_stays_ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_interrupt_after_the_first_frame_is_one_line(tmp_path, arctic, farm, sig, code):
    from render.farm.manifest import Manifest

    job = farm.make_job(tmp_path / "job", arctic, chunk=1)
    out = job.parent / "out"
    env = dict(os.environ, AVSTIM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    proc = subprocess.Popen([sys.executable, "-m", "render.cli", "farm", "run", str(job), "--workers", "2",
                             "--quiet"], env=env, cwd=job.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_terminal_signals)
    try:
        deadline = time.time() + 180
        manifest = out / "manifest.jsonl"  # the first finished frame recorded
        while not (manifest.is_file() and '"kind": "frame"' in manifest.read_text()):
            assert proc.poll() is None, proc.communicate()
            assert time.time() < deadline, "no frame written in 180 s"
            time.sleep(0.05)
        os.killpg(proc.pid, sig)  # the driver and its worker processes, like a terminal's Ctrl-C
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == code, stderr[-3000:]
    assert farm.own_lines(stderr) == [f"avstim: interrupted ({signal.Signals(sig).name})"], stderr[-3000:]
    assert "Traceback" not in stdout
    deadline = time.time() + 30  # the workers were stopped by the driver
    while _group_alive(proc.pid) and time.time() < deadline:
        time.sleep(0.1)
    assert not _group_alive(proc.pid), "worker processes outlived the driver"
    with open(out / ".lock") as f:  # the lock is free
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(f, fcntl.LOCK_UN)
    assert not list(out.rglob(".tmp-*"))
    m = Manifest(out / "manifest.jsonl")
    m.close()
    assert 1 <= sum(1 for k in m.records if k[0] == "frame") < 20  # interrupted mid-run, finished frames kept
