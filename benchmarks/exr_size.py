"""EXR bytes per frame and write time for each compression, float32 and half (issue 19, item 5).

    .venv/bin/python benchmarks/exr_size.py [--size 320x240] [--spp 16] [--frames 3] [--json OUT]

Renders ``--frames`` real frames of the default face (perception scene, the preset's denoiser,
a little mouth and head motion), writes each with :func:`render.exr.write_exr` in every
compression of :data:`render.exr.EXR_COMPRESSION`, as float32 and as half floats, and prints
per option: bytes per frame (mean), write ms per frame, the ratio to the uncompressed float32
frame measured in the same run, and whether the frame reads back bit-identical
(``np.array_equal`` with :func:`render.exr.as_stored`, i.e. with the half-rounded image for
half) and, for half, the largest relative error to the float32 render.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from render.exr import EXR_COMPRESSION, as_stored, read_exr, write_exr  # noqa: E402
from render.frames import FaceRenderer  # noqa: E402
from scans.default_face import load_default_face  # noqa: E402
from scenes import presets  # noqa: E402


def frames(size, spp, n):
    face = load_default_face()
    r = FaceRenderer(face, presets.get("perception", width=size[0], height=size[1], spp=spp))
    out = []
    for i in range(n):
        w = np.zeros(face.n_modes)
        w[0] = 0.8 * face.weight_limit[0] * np.sin(0.9 * i)
        pose = np.array([1.5 * np.sin(0.5 * i), 3.0 * np.sin(0.3 * i), 0.0, 0.0, 0.0, 0.0])
        out.append(r.render(r.posed_vertices(w, pose), seed=i + 1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    size = tuple(int(v) for v in a.size.split("x"))
    imgs = frames(size, a.spp, a.frames)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for half in (False, True):
            for comp in EXR_COMPRESSION:
                sizes, secs, exact, rel = [], [], True, 0.0
                for i, img in enumerate(imgs):
                    p = Path(tmp) / f"{comp}-{int(half)}-{i}.exr"
                    t0 = time.perf_counter()
                    write_exr(p, img, frame=i, fps=25.0, inputs_sha256="bench", compression=comp, half=half)
                    secs.append(time.perf_counter() - t0)
                    sizes.append(p.stat().st_size)
                    back = read_exr(p)[0]
                    exact &= bool(np.array_equal(back, as_stored(img, half=half)))
                    rel = max(rel, float(np.max(np.abs(back - img) / np.maximum(np.abs(img), 1e-30))))
                rows.append({"compression": comp, "half": half, "bytes_per_frame": float(np.mean(sizes)),
                             "write_ms": 1000 * float(np.median(secs)), "exact": exact, "max_rel_error": rel})
    base = next(r for r in rows if r["compression"] == "none" and not r["half"])["bytes_per_frame"]
    print(f"{a.frames} frames {size[0]}x{size[1]}, {a.spp} spp; baseline: uncompressed float32 "
          f"{base:.0f} B/frame ({base / (size[0] * size[1]):.2f} B/pixel)")
    print(f"{'compression':<12}{'type':<8}{'B/frame':>10}{'x smaller':>11}{'write ms':>10}  read back")
    for r in rows:
        r["ratio"] = base / r["bytes_per_frame"]
        back = "identical" if r["exact"] else "DIFFERS"
        if r["half"]:
            back += f" (to the half-rounded image; max rel. error to float32 {r['max_rel_error']:.1e})"
        print(f"{r['compression']:<12}{'half' if r['half'] else 'float32':<8}{r['bytes_per_frame']:>10.0f}"
              f"{r['ratio']:>10.2f}x{r['write_ms']:>10.1f}  {back}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
