"""Farm scaling: frames/s with 1 and 2 Dask worker processes (1 LLVM thread each), and
the per-chunk overhead (scheduling + transfer + EXR write + hashing) as a share of the
render time, at the default chunk size.

Baseline: the same job on 1 worker, measured in the same run.  Each configuration runs
a fresh LocalCluster on a fresh output folder; the frame phase (first chunk submitted to
last chunk back) is timed, so cluster start-up and the mux are reported apart.

    .venv/bin/python benchmarks/farm_scaling.py [--size 320x240] [--spp 16] [--seconds 2]

Defaults are the demo's frame settings.  The per-chunk overhead is what a chunk costs
beyond rendering: EXR write + sha256 inside the task, plus the scheduling/transfer gaps
between consecutive tasks on a worker.  One-off costs (scene load, waiting for the first
task, the idle tail after a worker's last chunk) and mux tasks that run on the same
workers during the frame phase are reported apart.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

JOB = """\
[job]
out = "out"
width = {w}
height = {h}
spp = {spp}
chunk_frames = {chunk}
face_method = "context-ridge"
head_method = "context-ridge"

[[stimulus]]
id = "a0007"
audio = "speech.wav"

[conditions]
head = ["from_f0", "none"]
"""


def main() -> None:
    import soundfile as sf

    from render.farm.runner import run_job
    from render.farm.spec import DEFAULT_CHUNK
    from scans import assets

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240", help="WxH (default: the demo's 320x240)")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel (default: the demo's 16)")
    ap.add_argument("--seconds", type=float, default=2.0, help="speech excerpt length (2 videos of it)")
    ap.add_argument("--chunk", type=int, default=DEFAULT_CHUNK)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    x, sr = sf.read(assets.arctic_audio())
    results = {}
    for workers in (1, 2):
        root = Path(tempfile.mkdtemp(prefix=f"farm-bench-{workers}-"))
        sf.write(root / "speech.wav", x[int(0.3 * sr): int((0.3 + a.seconds) * sr)], sr)
        (root / "job.toml").write_text(JOB.format(w=w, h=h, spp=a.spp, chunk=a.chunk))
        s = run_job(root / "job.toml", workers=workers)
        chunks = s["chunks"]
        render = sum(c["t_render"] for c in chunks)
        load = sum(c["t_load"] for c in chunks)
        frames = s["rendered_frames"]
        wall = s["frames_seconds"]
        p0, p1 = s["frames_wall"]
        # mux tasks of finished stimuli run on the same workers during the frame phase: their
        # overlap with the phase is neither render nor per-chunk overhead
        mux = sum(max(0.0, min(m["wall"][1], p1) - max(m["wall"][0], p0)) for m in s["muxes"])
        write = sum(c["t_write"] for c in chunks)
        in_task = sum(c["t_task"] - c["t_render"] - c["t_load"] for c in chunks)  # write + hash + unpack
        idle = workers * (p1 - p0) - render - load - mux - in_task  # scheduling + transfer + start/tail idle
        # per-chunk scheduling + transfer: the gaps between consecutive tasks on one worker
        # (start-up before a worker's first task and the idle tail after its last are not per chunk)
        gaps = 0.0
        for pid in {c["pid"] for c in chunks}:
            spans = sorted([tuple(c["wall"]) for c in chunks if c["pid"] == pid]
                           + [tuple(m["wall"]) for m in s["muxes"] if m["pid"] == pid])
            gaps += sum(max(0.0, b0 - a1) for (_, a1), (b0, _) in zip(spans, spans[1:]) if a1 < p1)
        overhead = in_task + gaps
        results[workers] = {"frames": frames, "wall": wall, "fps": frames / wall, "render": render, "load": load,
                            "overhead_share": overhead / render, "write": write, "in_task": in_task, "mux": mux,
                            "gaps": gaps, "idle": idle - gaps,
                            "total": s["seconds"]}
        r = results[workers]
        print(f"{workers} worker(s): {frames} frames {w}x{h} {a.spp} spp in {wall:.2f} s (frame phase; job "
              f"{r['total']:.1f} s) = {r['fps']:.2f} frames/s; render {render:.2f} s, scene loads {load:.2f} s, "
              f"EXR write+hash {r['write']:.2f} s, mux during the phase {r['mux']:.2f} s, start-up/tail idle "
              f"{r['idle']:.2f} s; per-chunk overhead (write + hash + scheduling gaps {r['gaps']:.2f} s) "
              f"{100 * r['overhead_share']:.1f} % of render time (chunk {a.chunk})")
    print(f"speed-up 2 workers vs 1 worker (baseline): {results[2]['fps'] / results[1]['fps']:.2f}x "
          f"on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
