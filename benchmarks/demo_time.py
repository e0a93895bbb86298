"""The demo's rendering time against a named baseline commit (issue 16: the new default face in
no more than 1.5x the time of the demo before it), measured in the same run.

    .venv/bin/python benchmarks/demo_time.py [--baseline 97ee2bc] [--rounds 2] [--keep DIR]

The baseline commit is checked out into a temporary git worktree and run with this checkout's
virtual environment (``PYTHONPATH`` puts the worktree's packages first).  Rounds alternate
baseline and current (baseline, current, baseline, current, ...), so a change of machine load
hits both alike.  Each run is ``python -m render.cli demo --quiet --out DIR`` in a fresh folder
(the demo's own settings: the ARCTIC sentence, 100 frames, 320x240, the scene preset's spp);
reported per run: the sidecar's ``seconds.total`` (rendering, what ``make demo`` prints), the
process's wall time and its CPU time (user + system, all threads; ``resource.getrusage`` of the
child), and the load average; then the medians and their ratios current / baseline, and the
spread of the per-round ratios (each round's current run against the baseline run just before it).

Baseline 97ee2bc is the code before the face merges of 2026-12-22 (MakeHuman face, raw 16 spp):
"today's time" of issue 16.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_demo(src: Path, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "render.cli", "demo", "--quiet", "--out", str(out)], cwd=src, env=env,
                   check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    side = json.loads((out / "demo.json").read_text())
    return {"render_s": float(side["seconds"]["total"]), "wall_s": wall,
            "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "load_start": load, "frames": int(side["frame_count"]), "spp": side.get("spp")}


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="97ee2bc", help="the baseline commit (default: the demo before issue 16)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--keep", help="keep the demo outputs here (default: a temporary folder)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="demo-time-") as tmp:
        tmp = Path(tmp)
        base_src = tmp / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base_src), a.baseline], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        keep = Path(a.keep) if a.keep else tmp
        res = {"baseline": [], "current": []}
        try:
            for rnd in range(a.rounds):
                for name, src in (("baseline", base_src), ("current", ROOT)):
                    r = run_demo(src, keep / f"{name}{rnd}")
                    res[name].append(r)
                    print(f"round {rnd} {name:<8}: rendering {r['render_s']:6.1f} s, wall {r['wall_s']:6.1f} s, CPU "
                          f"{r['cpu_s']:6.1f} s ({r['frames']} frames, {r['spp']} spp; load {r['load_start']:.2f})",
                          flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_src)], check=False,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    med = {k: {m: _median([r[m] for r in v]) for m in ("render_s", "wall_s", "cpu_s")} for k, v in res.items()}
    print(f"medians over {a.rounds} round(s), baseline {a.baseline} / current:")
    for m in ("render_s", "wall_s", "cpu_s"):
        b, c = med["baseline"][m], med["current"][m]
        print(f"  {m:<9} {b:7.1f} / {c:7.1f}  ratio {c / b:.2f}  (issue 16 line: <= 1.50)")
    # each round's own ratio (its baseline run and the current run right after it): steadier than the
    # ratio of the medians when the machine's speed drifts between rounds
    print("per-round ratios current / baseline (min, median, max):")
    for m in ("render_s", "wall_s", "cpu_s"):
        q = sorted(c[m] / b[m] for b, c in zip(res["baseline"], res["current"]))
        print(f"  {m:<9} {q[0]:.2f}  {_median(q):.2f}  {q[-1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
