"""One stimulus end to end: audio (+ track) + face model + scene -> EXR frames + video + sidecar.

Everything is validated before anything is written; outputs go to temp names and are
renamed into place at the end, so a failure leaves no partial output behind.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from render import backend
from render.errors import AvstimError
from render.frames import FaceRenderer, frame_seed
from render.output import to_display, write_exr
from render.video import PRESETS as VIDEO_PRESETS
from render.video import StimulusWriter
from scans.facemodel import FaceModel, grid_to_model
from scenes import presets

log = logging.getLogger(__name__)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _face_size(points: np.ndarray) -> float:
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))


def mode_weights(track, face: FaceModel) -> np.ndarray:
    """(T, K) face-model weights from a track: the track's marker motion (offsets from its
    PCA mean), reflected into the model frame and scaled by relative face size, through
    the face model's marker map.  Markers are matched by name."""
    missing = [n for n in face.marker_names if n not in track.marker_names]
    if missing:
        raise AvstimError(f"the track has no markers {missing} that the face model needs; "
                          "use a track with the same marker names (GRID/OPTOTRAK layout)")
    idx = [track.marker_names.index(n) for n in face.marker_names]
    offsets = grid_to_model(track.markers()[:, idx] - track.pca_mean[idx])
    scale = _face_size(face.marker_positions()) / _face_size(grid_to_model(track.pca_mean[idx]))
    return face.weights_from_marker_offsets(scale * offsets)


def render_stimulus(audio_path, out_dir, *, stem: str = "stimulus", track=None, face=None,
                    scene: str = "perception", width: int | None = None, height: int | None = None,
                    spp: int | None = None, fps: float = 25.0, preset: str = "playback",
                    display: str = "srgb", exr: bool = True, progress: bool = True,
                    extra_meta: dict | None = None) -> dict:
    """Render one stimulus; returns the sidecar dict (also written as ``<stem>.json``)."""
    from estimation.audio import load_audio
    from estimation.track import FaceTrack

    t_start = time.time()
    audio_path = Path(audio_path)
    out_dir = Path(out_dir)
    if preset not in VIDEO_PRESETS:
        raise AvstimError(f"--preset {preset!r} is not known; valid: {', '.join(VIDEO_PRESETS)}")
    for name, v in (("--spp", spp), ("--size width", width), ("--size height", height)):
        if v is not None and v < 1:
            raise AvstimError(f"{name} is {v}; it must be a positive integer")
    if not (fps > 0):
        raise AvstimError(f"--fps is {fps}; it must be positive")
    spec = presets.get(scene, width=width, height=height, spp=spp, fps=float(fps))
    audio, sr = load_audio(audio_path)
    n_frames = int(round(fps * len(audio) / sr))
    if n_frames < 1:
        raise AvstimError(f"{audio_path}: audio is {len(audio) / sr:.3f} s, shorter than one video frame; "
                          "pass a longer recording")
    # motion
    if track is None:
        from estimation.pipeline import estimate_track

        track = estimate_track(audio, sr, fps=fps, n_frames=n_frames, source=str(audio_path))
        track_src = "estimated from audio by the shipped models"
    else:
        track_path = Path(track)
        track = FaceTrack.load(track_path)
        track_src = str(track_path)
        if abs(track.fps - fps) > 1e-9:
            raise AvstimError(f"{track_path}: track is at {track.fps:g} fps but --fps is {fps:g}; "
                              f"pass --fps {track.fps:g}")
        if track.n_frames < n_frames:
            raise AvstimError(f"{track_path}: track has {track.n_frames} frames ({track.duration_s:.3f} s) but the "
                              f"audio {audio_path.name} needs {n_frames} ({len(audio) / sr:.3f} s); "
                              "make the track from the same audio")
    face_model = _load_face(face)
    weights = mode_weights(track, face_model)[:n_frames]
    poses = track.head_pose[:n_frames]

    # outputs (temp names until complete)
    out_dir.mkdir(parents=True, exist_ok=True)
    video_path = out_dir / f"{stem}.mp4"
    sidecar_path = out_dir / f"{stem}.json"
    exr_dir = out_dir / f"{stem}_exr"
    inputs = {"audio": str(audio_path), "audio_sha256": sha256_file(audio_path), "track": track_src,
              "face": face_model.provenance.get("source", str(face)), "scene": spec}
    inputs_sha = hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()
    renderer = FaceRenderer(face_model, spec)
    white = float(presets.reference_white(spec).mean())
    tmp_exr = Path(tempfile.mkdtemp(prefix=f".tmp-{stem}_exr-", dir=out_dir)) if exr else None
    writer = StimulusWriter(video_path, width=spec["width"], height=spec["height"], fps=fps,
                            audio=audio, sample_rate=sr, preset=preset, display=display)
    clipped = []
    t_render = 0.0
    try:
        from tqdm import tqdm

        for i in tqdm(range(n_frames), desc=f"render {stem}", unit="frame", disable=not progress):
            t0 = time.time()
            img = renderer.render(renderer.posed_vertices(weights[i], poses[i]), seed=frame_seed(stem, i))
            t_render += time.time() - t0
            if tmp_exr is not None:
                write_exr(tmp_exr / f"{i:06d}.exr", img, frame=i, fps=fps, inputs_sha256=inputs_sha)
            rgb8, clip = to_display(img, white=white, display=display)
            clipped.append(clip)
            writer.add_frame(rgb8)
        writer.finish()
    except BaseException:
        writer.abort()
        if tmp_exr is not None:
            shutil.rmtree(tmp_exr, ignore_errors=True)
        raise
    outputs = {video_path.name: sha256_file(video_path)}
    if tmp_exr is not None:
        if exr_dir.exists():
            shutil.rmtree(exr_dir)
        os.replace(tmp_exr, exr_dir)
        for p in sorted(exr_dir.iterdir()):
            outputs[f"{exr_dir.name}/{p.name}"] = sha256_file(p)
    info = backend.info()
    sidecar = {
        "format": "avstim-stimulus/1",
        "inputs": inputs,
        "inputs_sha256": inputs_sha,
        "versions": info.versions,
        "variant": info.variant,
        "llvm": info.llvm_path if info.backend == "llvm" else None,
        "threads": info.threads,
        "spp": spec["spp"], "resolution": [spec["width"], spec["height"]], "fps": fps,
        "frame_count": n_frames,
        "audio_sample_rate": sr, "audio_samples": int(len(audio)),
        "video_preset": preset, "display": display,
        "seeds": {"rule": "sha256(stem \\0 frame)[:4] little-endian & 0x7fffffff", "stem": stem},
        "clipped_fraction_max": float(max(clipped)) if clipped else 0.0,
        "seconds": {"total": time.time() - t_start, "mi_render": t_render},
        "outputs": outputs,
    }
    if extra_meta:
        sidecar.update(extra_meta)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=out_dir)
    with os.fdopen(fd, "w") as f:
        json.dump(sidecar, f, indent=1, default=str)
    os.replace(tmp, sidecar_path)
    log.info("wrote %s (%d frames) in %.1f s", video_path, n_frames, time.time() - t_start)
    return sidecar


def _load_face(face) -> FaceModel:
    if face is None:
        from scans.default_face import load_default_face

        return load_default_face()
    if isinstance(face, FaceModel):
        return face
    return FaceModel.load(face)
