"""What runs on a Dask worker: render a chunk of frames, mux a stimulus.

Each worker process keeps one :class:`render.frames.FaceRenderer` per (face model, scene)
in :data:`_RENDERERS` and reuses it for all its chunks: the scene is loaded and the
kernels compiled once per process, not per chunk or frame.

Determinism: a frame's pixels depend only on the unit's inputs and its seed
``frame_seed(unit, i)``, given a scene whose emitters are in a fixed order
(:func:`scenes.presets.load_scene`) and a fixed LLVM thread count.  With two or more
LLVM threads identical renders can differ in the last bits; with one thread they are
bit-identical, so the farm renders with ``AVSTIM_THREADS=1`` per worker process (set by
the cluster it starts, by :class:`ThreadsPlugin` for an external cluster, and enforced in
:func:`_renderer`), and runs more worker processes instead.
The H.264 encode uses one x264 thread, so a stimulus's bytes do not depend on the host.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from distributed.diagnostics.plugin import SchedulerPlugin, WorkerPlugin

from render.errors import AvstimError
from render.farm.tasks import FrameTask, MuxTask

log = logging.getLogger(__name__)

_RENDERERS: dict = {}
LOADS = {"count": 0}


def _sha256(path: Path) -> str:
    from render.farm.plan import sha256_file

    return sha256_file(path)


def _set_threads(threads: int):
    from render import backend

    info = backend.init("rgb", threads=threads)
    if info.backend == "llvm":
        import drjit as dr

        if int(dr.thread_count()) != threads:
            dr.set_thread_count(threads)
            info.threads = threads
    return info


_FACES: dict = {}


def _renderer(face_path: str, face_sha: str, spec: dict, threads: int):
    from render.frames import FaceRenderer

    info = _set_threads(threads)
    key = (face_path, face_sha, json.dumps(spec, sort_keys=True))
    r = _RENDERERS.get(key)
    if r is None:
        # relative textures lie beside the face file
        r = FaceRenderer(_face(face_path, face_sha), spec, base_dir=Path(face_path).parent)
        _RENDERERS[key] = r
        LOADS["count"] += 1
    return r, info


def _face(face_path: str, face_sha: str):
    """The face model of ``face_path`` with digest ``face_sha`` (the plan's), loaded once per worker
    process for the render and the mux tasks alike; a changed file is loaded anew."""
    from scans.facemodel import FaceModel

    key = (face_path, face_sha)
    face = _FACES.get(key)
    if face is None:
        face = _FACES[key] = FaceModel.load(face_path)
    return face


def render_chunk(task: FrameTask) -> dict:
    """Render frames ``task.frames`` of one unit to ``task.frames_dir`` (EXR, atomic) with
    the frame loop of :func:`render.frameout.run_frames`.

    Returns the written frames [(i, path, sha256)] and timings.
    """
    from render.frameout import ExrSink, run_frames
    from render.frames import frame_seed

    t0, wall0 = time.perf_counter(), time.time()
    loads_before = LOADS["count"]
    renderer, info = _renderer(task.face_path, task.face_sha256, task.scene, int(task.threads))
    t_load = time.perf_counter() - t0
    out = Path(task.frames_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = [int(i) for i in task.frames]
    weights, poses = np.asarray(task.weights), np.asarray(task.poses)
    if weights.shape[0] != len(frames) or poses.shape != (len(frames), 6):
        raise AvstimError(f"chunk of unit {task.unit}: weights {weights.shape} / poses {poses.shape} do not "
                          f"match {len(frames)} frames")
    row = {i: j for j, i in enumerate(frames)}
    sink = ExrSink(out, fps=float(task.fps), inputs_sha256=task.inputs_sha256, compression=task.exr_compression,
                   half=task.exr_half)
    eyes = task.eye_state
    t = run_frames(renderer, frames, lambda i: renderer.posed_vertices(
        weights[row[i]], poses[row[i]], eye_state=None if eyes is None else eyes[row[i]]),
        lambda i: frame_seed(task.unit, i), sink)
    return {"unit": task.unit, "frames": sink.frames, "pid": os.getpid(), "loads": LOADS["count"] - loads_before,
            "variant": info.variant, "threads": info.threads, "t_load": t_load,
            "t_render": t["update"] + t["mi_render"], "t_write": t["outputs"],
            "t_task": time.perf_counter() - t0, "wall": (wall0, time.time())}


def mux_stimulus(task: MuxTask) -> dict:
    """Assemble one stimulus from its stored frames + audio with the frame-output loop of
    ``avstim render`` (:class:`render.frameout.FrameSink`): mp4 (atomic), verified, and its
    sidecar ``<id>.json`` (:mod:`render.sidecar`, the same keys as ``avstim render``'s).

    ``task.display``: a spec :func:`render.output.display_profile` parses (paths absolute).
    """
    from render import backend, sidecar
    from render.frameout import FrameSink, exr_frames
    from render.output import display_profile
    from render.video import PRESETS, StimulusWriter, verify

    t0, wall0 = time.perf_counter(), time.time()
    video = Path(task.video)
    video.parent.mkdir(parents=True, exist_ok=True)
    audio = np.asarray(task.audio, dtype=np.float64)
    spec, fps, sr = task.scene, float(task.fps), int(task.sample_rate)
    profile = display_profile(task.display)  # once: it caches its decision levels
    writer = StimulusWriter(video, width=int(spec["width"]), height=int(spec["height"]), fps=fps, audio=audio,
                            sample_rate=sr, preset=task.preset, display=profile,
                            threads=1)  # x264 output depends on its thread count
    sink = FrameSink(writer, white=float(task.white), display=profile, bits=8, fps=fps)
    try:
        for i, rgb in exr_frames(task.frames, where=f"stimulus {task.id}"):
            sink(i, rgb)
        writer.finish()
    except BaseException:
        writer.abort()
        raise
    # reference: the display frames' digests, so a lossless (archive) video is checked bit for bit
    problems, facts = verify(video, audio_samples=len(audio), sample_rate=sr, fps=fps,
                             reference=list(writer.frame_sha256))
    if problems:
        video.unlink(missing_ok=True)
        raise AvstimError(f"{video}: the muxed stimulus fails verification: {problems[0]}")
    sha = _sha256(video)
    outputs, tables = {video.name: sha}, {}
    if task.weights is not None and task.face_path is not None:
        from render.mouth import MouthTable, table_name

        mouth = MouthTable(_face(task.face_path, task.face_sha256), spec, fps=fps)
        mouth.measure_track(task.weights, task.poses)
        name = table_name(task.id)
        tables[name] = mouth.write(video.parent / name, len(task.weights))
        outputs[name] = _sha256(video.parent / name)
    side = sidecar.build(
        inputs=task.inputs, inputs_hash=task.inputs_sha256, spec=spec, fps=fps, audio_samples=len(audio),
        audio_sample_rate=sr, video_preset=task.preset, video=video.name, profile=profile, bits=8,
        video_bits=PRESETS[task.preset].depth(8), reference_white=float(task.white),
        frame_sha256=writer.frame_sha256, clipped=sink.clipped, shadow_clipped=sink.shadow_clipped, seeds=task.seeds,
        seconds={}, outputs=outputs,  # timings: in the job summary, so the sidecar's bytes repeat
        backend_info=backend.info(), variant=task.variant, threads=1, tables=tables, job=task.job)
    side_sha = sidecar.write_sidecar(Path(task.sidecar), side)
    return {"id": task.id, "sha256": sha, "sidecar_sha256": side_sha, "frames": int(facts["frames"]),
            "pid": os.getpid(), "t_task": time.perf_counter() - t0, "wall": (wall0, time.time())}


class ThreadsPlugin(WorkerPlugin):
    """Dask worker plugin: fix ``AVSTIM_THREADS`` in each worker process before drjit is
    first imported there (for clusters the farm did not start itself)."""

    name = "avstim-threads"

    def __init__(self, threads: int = 1):
        self.threads = int(threads)

    def setup(self, worker=None):
        os.environ["AVSTIM_THREADS"] = str(self.threads)
        os.environ.setdefault("OMP_NUM_THREADS", "1")

    def teardown(self, worker=None):
        pass


class AttemptCounter(SchedulerPlugin):
    """Dask scheduler plugin: how often each farm task started processing (a restart after
    a lost worker counts again)."""

    name = "avstim-attempts"

    def __init__(self):
        self.starts: dict = {}

    def transition(self, key, start, finish, *args, **kwargs):
        if finish == "processing" and str(key).startswith("avstim-"):
            self.starts[str(key)] = self.starts.get(str(key), 0) + 1


def attempts_on_scheduler(dask_scheduler=None) -> dict:
    plugin = dask_scheduler.plugins.get(AttemptCounter.name)
    return dict(plugin.starts) if plugin is not None else {}
