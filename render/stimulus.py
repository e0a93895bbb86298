"""One stimulus end to end: audio (+ track) + face model + scene -> EXR frames + video + sidecar.

Everything is validated before anything is written; outputs go to temp names and are
renamed into place at the end, so a failure leaves no partial output behind.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from render import backend, sidecar
from render.atomic import output_blocker, publish, sha256_file
from render.errors import AvstimError
from render.exr import DEFAULT_HALF
from render.frameout import FrameSink, run_frames
from render.frames import FaceRenderer, frame_seed, frame_seed_rule
from render.mouth import MouthTable
from render.mouth import table_name as mouth_table_name
from render.output import display_profile
from render.video import PRESETS as VIDEO_PRESETS
from render.video import StimulusWriter
from scans.default_face import face_path, is_face_name
from scans.facemodel import FaceModel, grid_to_model
from scenes import presets

log = logging.getLogger(__name__)


def _face_size(points: np.ndarray) -> float:
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))


def mode_weights(track, face: FaceModel) -> np.ndarray:
    """(T, n_weights) face-model weights from a track: the track's marker motion (offsets from its
    rest shape, the speaker's lips-closed posture, or its PCA mean when it has none),
    reflected into the model frame and scaled by relative face size, through the face
    model's marker map.  Markers are matched by name; a face whose markers carry another
    layout's names (e.g. the scan-sim / ICT landmarks of '--markers landmarks') gets the
    track's motion retargeted (:func:`scans.retarget.retarget_offsets`, aligned on the
    markers that :data:`scans.retarget.SPEAKER_TO_LANDMARKS` pairs up)."""
    missing = [n for n in face.marker_names if n not in track.marker_names]
    if missing:
        from scans.retarget import SPEAKER_TO_LANDMARKS, retarget_offsets

        to_track = {v: k for k, v in SPEAKER_TO_LANDMARKS.items()}
        name_map = {n: to_track[n] for n in face.marker_names if to_track.get(n) in track.marker_names}
        if len(name_map) < 4:
            raise AvstimError(f"the track has no markers {missing} that the face model needs, and only "
                              f"{len(name_map)} of the face's markers pair with the track's layout; use a track with "
                              "the same marker names (GRID/OPTOTRAK layout) or a face built with the speaker's markers "
                              "('avstim scans talk --markers speaker')")
        ref = grid_to_model(track.reference)
        off = retarget_offsets(grid_to_model(track.markers()) - ref, ref, track.marker_names,
                               face.marker_positions(), face.marker_names, name_map=name_map)
        log.info("track markers retargeted onto the face's %d markers (aligned on %d pairs)", len(face.marker_names),
                 len(name_map))
        return face.weights_from_marker_offsets(off)
    idx = [track.marker_names.index(n) for n in face.marker_names]
    ref = track.reference
    markers = track.markers()
    offsets = grid_to_model(markers[:, idx] - ref[idx])
    scale = _face_size(face.marker_positions()) / _face_size(grid_to_model(ref[idx]))
    lip_offsets = None
    from scans.lips import INNER_LIP_NAMES

    if getattr(face, "lip_vertex", None) is not None and all(n in track.marker_names for n in INNER_LIP_NAMES):
        # the track's inner lips (offsets from its lips-closed rest) drive the face's inner-lip vertices
        li = [track.marker_names.index(n) for n in INNER_LIP_NAMES]
        lip_offsets = scale * grid_to_model(markers[:, li] - ref[li])
    return face.weights_from_marker_offsets(scale * offsets, lip_offsets)


def _checked_fps(fps) -> float:
    """``fps`` (25, 29.97, "30000/1001", a Fraction) as the float of its exact rate
    (:func:`estimation.cliargs.parse_fps`; 29.97 is 30000/1001, with a warning)."""
    from estimation.cliargs import parse_fps

    try:
        return float(parse_fps(fps, "--fps"))
    except AvstimError:
        raise AvstimError(f"--fps is {fps}; it must be a positive, finite number or a fraction such as 30000/1001"
                          ) from None


def _check_options(out_dir: Path, *, stem: str, preset: str, spp, width, height, fps: float, bits: int) -> int:
    """Everything about the options that can be checked before any input is read; returns the
    video stream's bit depth."""
    from render.output import BITS

    if preset not in VIDEO_PRESETS:
        raise AvstimError(f"--preset {preset!r} is not known; valid: {', '.join(VIDEO_PRESETS)}")
    for name, v in (("--spp", spp), ("--size width", width), ("--size height", height)):
        if v is not None and v < 1:
            raise AvstimError(f"{name} is {v}; it must be a positive integer")
    _checked_fps(fps)
    if not stem or stem in (".", "..") or any(c in stem for c in "/\\\0"):
        raise AvstimError(f"--stem {stem!r}: give a plain file name stem without '/', '\\' (the files go into --out)")
    blocked = output_blocker(out_dir, include_self=True)
    if blocked is not None:
        where, why = blocked
        what = {"file": "a file", "link": "a symbolic link to a missing place", "readonly": "not writable"}[why]
        raise AvstimError(f"--out {out_dir}: " + ("exists and is not a folder" if where == out_dir.absolute() and
                                                  why == "file" else f"cannot create the folder ({where} is {what})")
                          + "; pass a writable folder (it is created if missing)")
    if bits not in BITS:
        raise AvstimError(f"--bits is {bits}; use one of {', '.join(map(str, BITS))}")
    vdepth = VIDEO_PRESETS[preset].depth(bits)
    if vdepth < bits:
        log.warning("--bits %d with video preset %r: its %s stream carries %d bits per component, the frames are "
                    "rounded to that; use --preset archive for a bit-exact %d-bit video", bits, preset,
                    VIDEO_PRESETS[preset].vcodec, vdepth, bits)
    return vdepth


def _check_settings(spec: dict, *, track, materials_opts, eyes: str, exr_compression: str, exr_half: bool) -> None:
    """The options that need the scene spec (``presets.get``'s), checked before the audio is read:
    even size, skin mode, eye mode, EXR storage, and that a given track file exists."""
    from estimation.eyes import EYE_MODES
    from render.exr import check_exr_options
    from scenes.materials import SKIN_MODES

    if spec["width"] % 2 or spec["height"] % 2:
        raise AvstimError(f"--size {spec['width']}x{spec['height']}: width and height must be even "
                          "(the video codecs subsample chroma by 2)")
    skin = (materials_opts or {}).get("skin", "surface")
    if skin not in SKIN_MODES:  # the message scenes.materials.skin gives when it builds the material
        raise AvstimError(f"skin mode {skin!r} is not known; valid: {', '.join(SKIN_MODES)}")
    if eyes not in EYE_MODES:
        raise AvstimError(f"--eyes {eyes!r} is not known; use one of: {', '.join(EYE_MODES)}")
    check_exr_options(exr_compression, exr_half, where="--exr-compression")
    if track is not None and not Path(track).is_file():
        raise AvstimError(f"--track {track}: file not found; pass a face track .npz (or leave --track out to "
                          "estimate the motion from the audio)")


def _motion(track, audio, sr: int, *, fps: float, n_frames: int, audio_path: Path, head_seed: int = 0):
    """(FaceTrack, description of its source): estimated from the audio, or read from a motion file
    (a FaceTrack or a GRID motion .npz, as the farm's ``motion = "measured"`` reads it:
    :func:`estimation.markers.load_motion`), resampled to ``fps`` when it is at another rate, and
    checked against the audio's frame count.  ``head_seed``: the seed of the estimated head motion's
    residual (:func:`estimation.pipeline.estimate_track`)."""
    if track is None:
        from estimation.pipeline import estimate_track

        return (estimate_track(audio, sr, fps=fps, n_frames=n_frames, source=str(audio_path), eyes=None,
                               head_seed=head_seed),
                f"estimated from audio by the shipped models (head seed {head_seed})")
    from estimation.cliargs import fps_fraction, fps_text
    from estimation.markers import load_motion

    track_path = Path(track)
    native = load_motion(track_path, where="--track")
    track = native.resampled(fps) if fps_fraction(native.fps) != fps_fraction(fps) else native
    desc = str(track_path)
    if track is not native:
        desc += f" (resampled from {fps_text(native.fps)} to {fps_text(fps)} fps, pchip)"
        log.info("%s: track at %s fps resampled to --fps %s", track_path, fps_text(native.fps), fps_text(fps))
    if track.n_frames < n_frames:
        raise AvstimError(f"{track_path}: track has {track.n_frames} frames ({track.duration_s:.3f} s) but the "
                          f"audio {audio_path.name} needs {n_frames} ({len(audio) / sr:.3f} s); "
                          "make the track from the same audio")
    return track, desc


def render_stimulus(audio_path, out_dir, *, stem: str = "stimulus", track=None, face=None,
                    scene: str = "perception", width: int | None = None, height: int | None = None,
                    spp: int | None = None, fps: float = 25.0, preset: str = "playback",
                    display="srgb", bits: int = 8, exr: bool = True, progress: bool = True,
                    materials_opts: dict | None = None, extra_meta: dict | None = None, eyes: str = "speech",
                    eye_seed: int = 0, head_seed: int = 0, denoise: str | None = None, exr_compression: str = "zip",
                    exr_half: bool = DEFAULT_HALF, texture_filter: str | None = None) -> dict:
    """Render one stimulus; returns the sidecar dict (also written as ``<stem>.json``, see
    :mod:`render.sidecar`).

    display : a display profile (see :func:`render.output.display_profile`); bits : 8, 10, 16;
    materials_opts : per-job material options for :class:`render.frames.FaceRenderer`
    (e.g. ``{"skin": "subsurface"}``); extra_meta : goes into the sidecar's ``job`` entry;
    eyes : ``speech`` | ``open`` (:data:`estimation.eyes.EYE_MODES`): a track's own eye state is used
    with ``speech``, else it is modelled from the audio and the head motion with ``eye_seed``, the
    scene's camera as the gaze target; head_seed : the seed of the head motion estimated from the
    audio (no ``track``; :func:`estimation.pipeline.estimate_track`); denoise : ``oidn`` | ``off``
    (:mod:`render.denoise`; None: the scene preset's); texture_filter : ``auto`` | ``bilinear`` |
    ``nearest`` (:mod:`render.texfilter`; None: the scene preset's); exr_compression, exr_half : how
    the EXR frames are stored (:func:`render.exr.write_exr`: lossless compression; half floats, lossy,
    and then the video is made from the half-rounded frames too).

    Every option is checked before the audio is read (:func:`_check_options`, :func:`_check_settings`).
    """
    from estimation.audio import load_audio

    t_start = time.time()
    audio_path, out_dir = Path(audio_path), Path(out_dir)
    fps = _checked_fps(fps)
    vdepth = _check_options(out_dir, stem=stem, preset=preset, spp=spp, width=width, height=height, fps=fps,
                            bits=bits)
    profile = display_profile(display)
    spec = presets.get(scene, width=width, height=height, spp=spp, fps=float(fps), denoise=denoise,
                       texture_filter=texture_filter)
    _check_settings(spec, track=track, materials_opts=materials_opts, eyes=eyes, exr_compression=exr_compression,
                    exr_half=exr_half)
    if face is None or (isinstance(face, str) and is_face_name(face)):
        face = face_path(face or "default")  # a shipped face by name: its file (textures beside it)
    face_model = _load_face(face)
    audio, sr = load_audio(audio_path)
    n_frames = int(round(fps * len(audio) / sr))
    if n_frames < 1:
        raise AvstimError(f"{audio_path}: audio is {len(audio) / sr:.3f} s, shorter than one video frame; "
                          "pass a longer recording")
    track, track_src = _motion(track, audio, sr, fps=fps, n_frames=n_frames, audio_path=audio_path,
                               head_seed=head_seed)
    if face is not None and not isinstance(face, FaceModel):
        face_model.provenance.setdefault("source", str(face))
    weights = mode_weights(track, face_model)[:n_frames]
    poses = track.head_pose[:n_frames]
    eye_states, eye_desc = _eye_states(track, eyes, eye_seed, audio, sr, poses, fps, spec, track_src)
    for name, arr in (("face PCs", weights), ("head pose", poses)):
        if not np.isfinite(arr).all():
            raise AvstimError(f"{track_src}: the track's {name} hold NaN/inf; re-estimate or repair the track")
    base_dir = Path(face).parent if isinstance(face, (str, os.PathLike)) else None
    # builds the scene: validates materials/textures before anything is written
    renderer = FaceRenderer(face_model, spec, materials=materials_opts, base_dir=base_dir)
    spec = renderer.spec  # as rendered (the sampler may round spp up)
    mouth = MouthTable(face_model, spec, fps=fps)  # before any temp file: a face it cannot measure fails here

    # outputs (temp names until complete)
    out_dir.mkdir(parents=True, exist_ok=True)
    video_path = out_dir / f"{stem}.{VIDEO_PRESETS[preset].container}"
    exr_dir = out_dir / f"{stem}_exr"
    inputs = {"audio": str(audio_path), "audio_sha256": sha256_file(audio_path), "track": track_src,
              "face": face_model.provenance.get("source", str(face)), "scene": spec,
              "materials": renderer.material_summary, "display": profile.describe(), "bits": bits,
              "eyes": eye_desc, "denoise": renderer.denoise_summary}
    if exr_half:  # the display frames are made from the half-rounded image: another video
        inputs["exr_half"] = True
    inputs_sha = sidecar.inputs_sha256(inputs)
    white = float(presets.reference_white(spec).mean())
    writer = StimulusWriter(video_path, width=spec["width"], height=spec["height"], fps=fps,
                            audio=audio, sample_rate=sr, preset=preset, display=profile, bits=bits)
    tmp_exr = Path(tempfile.mkdtemp(prefix=f".tmp-{stem}_exr-", dir=out_dir)) if exr else None
    sink = FrameSink(writer, white=white, display=profile, bits=bits, exr_dir=tmp_exr, fps=fps,
                     inputs_sha256=inputs_sha, exr_compression=exr_compression, exr_half=exr_half)
    try:
        timing = run_frames(renderer, n_frames,
                            lambda i: renderer.posed_vertices(weights[i], poses[i], eye_state=eye_states[i]),
                            lambda i: frame_seed(stem, i), sink, measure=mouth, desc=f"render {stem}",
                            progress=progress)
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
        publish(tmp_exr, exr_dir)
        for p in sorted(exr_dir.iterdir()):
            outputs[f"{exr_dir.name}/{p.name}"] = sha256_file(p)
    table = mouth_table_name(stem)
    tables = {table: mouth.write(out_dir / table, n_frames)}
    outputs[table] = sha256_file(out_dir / table)
    side = sidecar.build(
        inputs=inputs, inputs_hash=inputs_sha, spec=spec, fps=fps, audio_samples=len(audio), audio_sample_rate=sr,
        video_preset=preset, video=video_path.name, profile=profile, bits=bits, video_bits=vdepth,
        reference_white=white, frame_sha256=writer.frame_sha256, clipped=sink.clipped,
        shadow_clipped=sink.shadow_clipped,
        seeds=frame_seed_rule(spec, "sha256(stem \\0 frame)[:4] little-endian & 0x7fffffff", stem=stem),
        seconds={"total": time.time() - t_start, **timing}, outputs=outputs, backend_info=backend.info(),
        tables=tables, job=dict(extra_meta) if extra_meta else None)
    sidecar.write_sidecar(out_dir / f"{stem}.json", side)
    log.info("wrote %s (%d frames) in %.1f s", video_path, n_frames, time.time() - t_start)
    return side


def _eye_states(track, eyes: str, seed: int, audio, sr, poses, fps: float, spec: dict, track_src: str):
    """(T, 4) eye state for the rendered frames + its description for the sidecar: the track's own
    with ``--eyes speech`` when it has one, else modelled (:mod:`estimation.eyes`) from the audio and
    the head poses (T, 6), the scene's camera the gaze target."""
    from estimation.eyes import EYE_MODES, camera_target, check_eye_state, eye_state_for_mode

    if eyes not in EYE_MODES:
        raise AvstimError(f"--eyes {eyes!r} is not known; use one of: {', '.join(EYE_MODES)}")
    n = poses.shape[0]
    if eyes == "speech" and getattr(track, "eye_state", None) is not None:
        m = track.meta.get("eyes", {})
        cam = camera_target(spec)
        if m.get("target_mm") is not None and np.linalg.norm(np.asarray(m["target_mm"], float) - cam) > 1.0:
            log.warning("%s: its eye state looks at %s mm but the scene's camera is at %s mm; the eyes will look past "
                        "the camera (remake the track with 'avstim estimate run --scene %s', or use --eyes open)",
                        track_src, np.round(m["target_mm"], 1).tolist(), np.round(cam, 1).tolist(), spec.get("name"))
        return check_eye_state(track.eye_state[:n], n, f"{track_src}: field 'eye_state'"), {
            "mode": eyes, "from": "track", "seed": m.get("seed"), "model": m.get("model"),
            "n_blinks": len([b for b in m.get("blink_events", []) if b.get("onset_s", 0) < n / fps])}
    e = eye_state_for_mode(eyes, audio, sr, poses, fps=fps, seed=seed, scene=spec)
    return e.state, {"mode": eyes, "from": "model", "seed": seed, "model": e.meta["model"],
                     "n_blinks": len(e.meta["blink_events"]),
                     "blink_onsets_s": [b["onset_s"] for b in e.meta["blink_events"]]}


def _load_face(face) -> FaceModel:
    if face is None:
        from scans.default_face import load_default_face

        return load_default_face()
    if isinstance(face, FaceModel):
        return face
    model = FaceModel.load(face)
    # optional texture fields (per-vertex 'uv' (N, 2), 'textures' JSON {kind: path}) when the
    # face model's loader does not already provide them
    if getattr(model, "uv", None) is None or getattr(model, "textures", None) is None:
        with np.load(face, allow_pickle=False) as z:
            if getattr(model, "uv", None) is None and "uv" in z.files:
                model.uv = np.asarray(z["uv"], dtype=np.float64)
            if getattr(model, "textures", None) is None and "textures" in z.files:
                try:
                    model.textures = dict(json.loads(str(z["textures"])))
                except (ValueError, TypeError):
                    raise AvstimError(f"{face}: field 'textures' is not a JSON object "
                                      '{"albedo": PATH, "specular": PATH, "normal": PATH}') from None
    return model
