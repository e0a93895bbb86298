"""The frame-output loop, used by ``avstim render`` and the farm alike.

:func:`run_frames` renders frames (vertices set per frame, ``mi.render`` with the frame's seed)
and hands each image to a sink; per-frame measurements of the posed mesh (e.g. mouth
descriptors) go into a :class:`FrameTable` on the way.  Sinks:

* :class:`FrameSink`: optional linear EXR (:mod:`render.exr`), display conversion
  (:func:`render.output.to_display`), encode (:class:`render.video.StimulusWriter`); ``avstim
  render`` feeds it rendered images, the farm's mux feeds it the stored EXR frames
  (:func:`exr_frames`), so both produce the same video, hashes and clipped fractions;
* :class:`ExrSink`: EXR frames only (the farm's render tasks).
"""

from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import numpy as np

from render.atomic import sha256_file, write_bytes
from render.errors import AvstimError
from render.exr import DEFAULT_COMPRESSION, as_stored, check_exr_options, read_exr, write_exr


class FrameSink:
    """Per-frame outputs: EXR (optional), display conversion, encode.  Called in frame order
    as ``sink(i, image (H, W, 3) float32)``; keeps its own timings and the clipped fractions
    per frame: ``clipped`` (highlights: above the reference white) and ``shadow_clipped``
    (below the display's black level, :meth:`render.output.DisplayProfile.codes`).

    ``exr_compression`` / ``exr_half``: how the EXR frames are stored (:func:`render.exr.write_exr`);
    with ``exr_half`` the display values are made from the half-rounded image
    (:func:`render.exr.as_stored`), with or without ``exr_dir``, so that a video and the EXR frames
    it is re-derived from (the farm's mux, ``avstim verify`` of an archive) always agree."""

    def __init__(self, writer, *, white: float, display, bits: int = 8, exr_dir: Path | None = None,
                 fps: float, inputs_sha256: str = "", exr_compression: str = DEFAULT_COMPRESSION,
                 exr_half: bool = False):
        from render.output import display_profile

        check_exr_options(exr_compression, exr_half)
        self.writer, self.white, self.bits = writer, float(white), int(bits)
        self.display = display_profile(display)  # once: a profile caches its decision levels
        self.exr_dir, self.fps, self.inputs_sha256 = exr_dir, float(fps), inputs_sha256
        self.exr_compression, self.exr_half = exr_compression, bool(exr_half)
        self.clipped: list[float] = []
        self.shadow_clipped: list[float] = []
        self.seconds = {"exr": 0.0, "display": 0.0, "encode": 0.0}

    def __call__(self, i: int, img: np.ndarray) -> None:
        from render.output import to_display

        t0 = time.perf_counter()
        if self.exr_dir is not None:
            write_exr(self.exr_dir / f"{i:06d}.exr", img, frame=i, fps=self.fps, inputs_sha256=self.inputs_sha256,
                      compression=self.exr_compression, half=self.exr_half)
        if self.exr_half:
            img = as_stored(img, half=True)
        t1 = time.perf_counter()
        frame, clip = to_display(img, white=self.white, display=self.display, bits=self.bits)
        self.clipped.append(clip.highlights)
        self.shadow_clipped.append(clip.shadows)
        t2 = time.perf_counter()
        self.writer.add_frame(frame)
        t3 = time.perf_counter()
        for k, dt in (("exr", t1 - t0), ("display", t2 - t1), ("encode", t3 - t2)):
            self.seconds[k] += dt


class ExrSink:
    """EXR frames only, each written atomically into ``out_dir`` (``compression``, ``half``: see
    :func:`render.exr.write_exr`); ``frames`` lists ``(i, path, sha256)`` in the order written."""

    def __init__(self, out_dir: Path, *, fps: float, inputs_sha256: str, compression: str = DEFAULT_COMPRESSION,
                 half: bool = False):
        check_exr_options(compression, half)
        self.out_dir, self.fps, self.inputs_sha256 = Path(out_dir), float(fps), inputs_sha256
        self.compression, self.half = compression, bool(half)
        self.frames: list[tuple[int, str, str]] = []
        self.seconds = {"exr": 0.0}

    def __call__(self, i: int, img: np.ndarray) -> None:
        t0 = time.perf_counter()
        p = write_exr(self.out_dir / f"{int(i):06d}.exr", img, frame=int(i), fps=self.fps,
                      inputs_sha256=self.inputs_sha256, compression=self.compression, half=self.half)
        self.frames.append((int(i), str(p), sha256_file(p)))
        self.seconds["exr"] += time.perf_counter() - t0


class FrameTable:
    """One row per frame of per-frame values (e.g. mouth descriptors), written as CSV with
    ``frame`` and ``time_s`` first; a value of None is an empty cell.

    columns : the value columns (after frame, time_s); fps : frame i is at i / fps s.
    """

    def __init__(self, columns, *, fps: float):
        self.columns = tuple(columns)
        if not self.columns or any(c in ("frame", "time_s") for c in self.columns):
            raise AvstimError(f"frame table columns {self.columns}: give value columns other than frame/time_s")
        self.fps = float(fps)
        self.rows: dict[int, dict] = {}

    def add(self, i: int, values: dict) -> None:
        extra = set(values) - set(self.columns)
        if extra:
            raise AvstimError(f"frame table: values {sorted(extra)} are not columns {self.columns}")
        self.rows[int(i)] = dict(values)

    def update(self, rows: dict) -> None:
        """Add ``{frame: values}`` (e.g. what a farm render task measured)."""
        for i, values in rows.items():
            self.add(int(i), values)

    @staticmethod
    def _cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, (bool, np.bool_)):
            return "1" if v else "0"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        v = float(v)
        return "" if not math.isfinite(v) else f"{v:.6g}"

    def text(self, n_frames: int) -> str:
        missing = [i for i in range(n_frames) if i not in self.rows]
        if missing:
            raise AvstimError(f"frame table: frames {missing[:5]} have no row; this is a bug in the frame loop")
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(("frame", "time_s") + self.columns)
        for i in range(n_frames):
            row = self.rows[i]
            w.writerow([str(i), f"{i / self.fps:.6f}"] + [self._cell(row.get(c)) for c in self.columns])
        return buf.getvalue()

    def write(self, path: Path, n_frames: int) -> dict:
        """Write atomically; returns ``{"rows": n_frames, "columns": [...]}`` for the sidecar."""
        write_bytes(path, self.text(n_frames).encode("utf-8"))
        return {"rows": int(n_frames), "columns": ["frame", "time_s", *self.columns]}


def table_rows(path: Path) -> int:
    """The number of data rows of a frame table CSV (for ``avstim verify``)."""
    with open(path, newline="", encoding="utf-8") as f:
        return max(0, sum(1 for _ in csv.reader(f)) - 1)


def run_frames(renderer, frames, vertices, seed, sink, *, measure=None, desc: str = "render",
               progress: bool = False) -> dict:
    """The frame loop: for each frame index i in ``frames`` (an int n means range(n)):
    set ``vertices(i)`` (N, 3) world mm (+ ``params.update()``), call ``measure(i, vertices)``
    if given (per-frame descriptors of the posed mesh), ``mi.render`` with ``seed(i)``, then
    ``sink(i, image)``.

    Returns seconds per phase, wall clock (``update``, ``mi_render``, ``outputs``, ``loop``) and
    process CPU time (``cpu_update``, ``cpu_mi_render``, ``cpu_outputs``; robust on a shared
    machine), plus the sink's own phase wall times and the renderer's (``guide_pass`` and
    ``denoise``, parts of ``mi_render``, when it reports them).
    (Measured: running the sink on a worker thread while the next frame renders did not
    shorten frames on 2 cores — the GIL-holding EXR writer slowed the vertex update — so the
    loop is serial.)
    """
    from tqdm import tqdm

    frames = range(frames) if isinstance(frames, (int, np.integer)) else list(frames)
    keys = ("update", "mi_render", "outputs")
    t = {k: 0.0 for k in keys} | {f"cpu_{k}": 0.0 for k in keys}
    phases0 = dict(getattr(renderer, "phase_seconds", {}))
    t_loop = time.perf_counter()
    for i in tqdm(frames, desc=desc, unit="frame", disable=not progress):
        w0, c0 = time.perf_counter(), time.process_time()
        v = vertices(i)
        renderer.set_vertices(v)
        if measure is not None:
            measure(i, v)
        w1, c1 = time.perf_counter(), time.process_time()
        img = renderer.render_current(seed(i))
        w2, c2 = time.perf_counter(), time.process_time()
        sink(i, img)
        w3, c3 = time.perf_counter(), time.process_time()
        for k, (wa, wb, ca, cb) in zip(keys, ((w0, w1, c0, c1), (w1, w2, c1, c2), (w2, w3, c2, c3))):
            t[k] += wb - wa
            t[f"cpu_{k}"] += cb - ca
    t["loop"] = time.perf_counter() - t_loop
    t.update(getattr(sink, "seconds", {}))
    t.update({k: v - phases0.get(k, 0.0) for k, v in getattr(renderer, "phase_seconds", {}).items()})
    return t


def exr_frames(paths, *, where: str = "stimulus"):
    """Yield ``(i, image (H, W, 3) float32)`` from stored EXR frames ``[(path, sha256 or None)]``,
    checking each file's sha256 when given (a frame changed on disk is an error naming it)."""
    for i, (path, sha) in enumerate(paths):
        if sha is not None and sha256_file(path) != sha:
            raise AvstimError(f"{path}: frame changed on disk while the {where} was muxed; run the job again to "
                              "re-render it")
        yield i, read_exr(Path(path))[0]


def display_frames_from_exr(sidecar: dict, out_dir: Path):
    """Re-derive the display frames (H, W, 3) from a stimulus's EXR frames and the sidecar's
    display profile, reference white and bit depth (for ``verify`` of an archive)."""
    from render.output import display_profile, to_display

    out_dir = Path(out_dir)
    names = sorted(k for k in sidecar.get("outputs", {}) if k.endswith(".exr"))
    profile = display_profile(sidecar["display_spec"])
    for _, rgb in exr_frames([(out_dir / n, None) for n in names]):
        yield to_display(rgb, white=sidecar["reference_white"], display=profile,
                         bits=int(sidecar.get("bits", 8)))[0]
