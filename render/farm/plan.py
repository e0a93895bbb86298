"""From a validated job to the work: video *units* (frames to render) and stimuli (muxes).

The frames of a stimulus depend only on its utterance and its head and eye conditions, so
the stimuli of one utterance that differ in SNR, noise, offset or dubbed audio share one
unit: ``<stimulus>_head-<head>`` (+ ``_blinks-<b>_gaze-<g>``, :func:`unit_id`).  Each unit's
frame ``i`` is rendered with the seed ``render.frames.frame_seed(unit_id, i)``.  Everything
here runs in the driver and is deterministic; hashes of the inputs let a rerun tell what is
still valid.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.atomic import sha256_file  # noqa: F401  (re-exported for the farm modules)
from render.errors import AvstimError
from render.farm import conditions as cond
from render.farm.spec import Job, Stimulus, _slug, gaze_slug, noise_path

log = logging.getLogger(__name__)

PLAN_FORMAT = "avstim-farm/1"


def sha256_bytes(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str(p.dtype).encode() + str(p.shape).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        elif isinstance(p, bytes):
            h.update(p)
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()


@dataclass
class Unit:
    """The frames of one (utterance, head condition)."""

    id: str
    stimulus: str
    head: str
    weights: np.ndarray  # (T, n_weights): K mode weights (+ the marker residual with a marker field)
    poses: np.ndarray  # (T, 6)
    inputs_sha256: str = ""
    motion_source: str = ""  # where the face motion came from, job-relative (:func:`_motion_desc`)
    eye_state: np.ndarray | None = None  # (T, 4) estimation.eyes.EYE_STATE_NAMES
    eyes: dict = field(default_factory=dict)  # how eye_state was made (sidecars)

    @property
    def n_frames(self) -> int:
        return int(self.weights.shape[0])


@dataclass
class StimPlan:
    """One output stimulus: a unit's frames + its condition's audio."""

    id: str
    condition: dict
    stimulus: str
    unit: str
    audio: np.ndarray  # (n,) float64 in [-1, 1]
    sample_rate: int
    n_frames: int
    words: list = field(default_factory=list)  # words heard (after dub and offset)
    video_words: list = field(default_factory=list)
    gain_db: float = 0.0
    audio_sha256: str = ""
    audio_id: str = ""  # the [[stimulus]] whose audio is heard (its own unless dubbed)


@dataclass
class Plan:
    job: Job
    spec: dict
    face_path: Path
    face_sha256: str
    white: float
    units: dict  # id -> Unit
    stimuli: list  # StimPlan
    materials: dict = field(default_factory=dict)  # render.frames.face_materials summary (for the sidecars)
    denoise: dict = field(default_factory=dict)  # render.frames.denoise_summary (for the sidecars)


@dataclass
class _Utterance:
    st: Stimulus
    audio: np.ndarray
    sr: int
    n_frames: int
    track: object = None
    words: list = field(default_factory=list)
    f0_head: np.ndarray | None = None
    methods: dict = field(default_factory=dict)


def _excerpt(st: Stimulus, fps: float) -> tuple[np.ndarray, int]:
    from estimation.audio import load_audio

    audio, sr = load_audio(st.audio)
    a = int(round(st.start_s * sr))
    b = len(audio) if st.end_s is None else int(round(st.end_s * sr))
    if a >= len(audio):
        raise AvstimError(f"{st.audio}: start_s = {st.start_s} is past the end of the audio "
                          f"({len(audio) / sr:.3f} s); lower start_s in [[stimulus]] '{st.id}'")
    if b > len(audio) + 1:
        log.warning("%s: end_s = %g is past the end of the audio (%.3f s); [[stimulus]] '%s' ends there",
                    st.audio, st.end_s, len(audio) / sr, st.id)
    audio = audio[a:min(b, len(audio))]
    if int(round(fps * len(audio) / sr)) < 1:
        raise AvstimError(f"{st.audio}: the excerpt of [[stimulus]] '{st.id}' is shorter than one frame; "
                          + ("widen start_s/end_s" if st.end_s is not None or st.start_s > 0 else
                             "use a longer recording"))
    return audio, sr


def _measured_track(st: Stimulus, fps: float):
    """The FaceTrack of a measured-motion file (FaceTrack .npz or GRID motion .npz) at the job's rate,
    read as ``avstim render --track`` reads it (:func:`estimation.markers.load_motion`)."""
    from estimation.markers import load_motion

    return load_motion(st.track, fps=fps, where=f"[[stimulus]] '{st.id}' track")


def _excerpt_track(track, path, st: Stimulus, fps: float, n: int, fix: str):
    """Frames [start_s * fps, + n) of a recorded or EMG-estimated ``track``."""
    from estimation.track import FaceTrack

    f = int(round(st.start_s * fps))
    if track.n_frames < f + n:
        raise AvstimError(f"{path}: the track has {track.n_frames} frames but [[stimulus]] '{st.id}' needs "
                          f"frames {f}..{f + n - 1}; {fix}")
    return FaceTrack(fps=track.fps, face_pcs=track.face_pcs[f:f + n], head_pose=track.head_pose[f:f + n],
                     pca_mean=track.pca_mean, pca_basis=track.pca_basis, marker_names=track.marker_names,
                     source=track.source, rest=track.rest, meta=dict(track.meta))


def _utterance(st: Stimulus, fps: float, methods: dict) -> _Utterance:
    from estimation.pipeline import estimate_track

    audio, sr = _excerpt(st, fps)
    n = int(round(fps * len(audio) / sr))
    u = _Utterance(st=st, audio=audio, sr=sr, n_frames=n, methods=methods)
    if st.motion == "audio":
        u.track = estimate_track(audio, sr, fps=fps, n_frames=n, source=str(st.audio), eyes=None, **methods)
        u.f0_head = u.track.head_pose
    elif st.motion == "measured":
        u.track = _excerpt_track(_measured_track(st, fps), st.track, st, fps, n, "use the track of the same recording")
    else:  # emg: face PCs estimated from the EMG by the shipped EMG models; no head pose
        from estimation.emg.pipeline import track_from_emg

        u.track = _excerpt_track(track_from_emg(st.emg, fps=fps), st.emg, st, fps, n,
                                 "use the EMG recording of the same utterance")
    if st.alignment is not None:
        u.words = cond.shift_words(cond.load_words(st.alignment), -st.start_s, len(audio) / sr)
    return u


def _f0_head(u: _Utterance, fps: float) -> np.ndarray:
    if u.f0_head is None:
        from estimation.pipeline import estimate_track

        u.f0_head = estimate_track(u.audio, u.sr, fps=fps, n_frames=u.n_frames, eyes=None, **u.methods).head_pose
    return u.f0_head


def _own_head(u: _Utterance, fps: float) -> np.ndarray:
    return u.track.head_pose if u.st.motion == "measured" else _f0_head(u, fps)


def _align_point(u: _Utterance, how: str) -> float:
    if how == "start":
        return 0.0
    if how == "onset":
        words = cond.spoken(u.words)
        return words[0][1] if words else cond.speech_onset(u.audio, u.sr)
    k = int(re.fullmatch(r"word:(\d+)", how).group(1))
    words = cond.spoken(u.words)
    if len(words) < k:
        raise AvstimError(f"[[stimulus]] '{u.st.id}': audio_align = \"{how}\" but its alignment has only "
                          f"{len(words)} words in the excerpt; use a smaller N or \"onset\"")
    return words[k - 1][1]


def _motion_desc(job: Job, u: _Utterance, methods: dict) -> str:
    """Where a unit's face motion comes from, with job-relative paths (sidecars must not
    depend on where the job folder lies)."""
    st = u.st
    if st.motion == "audio":
        return (f"audio {st.audio_ref}: face={methods['face_method'] or 'default'}, "
                f"head={methods['head_method'] or 'default'} (residual seed {u.methods.get('head_seed', 0)})")
    if st.motion == "measured":
        return f"measured track {os.path.relpath(st.track, job.root)}"
    return f"EMG {os.path.relpath(st.emg, job.root)}: emg={u.track.meta.get('emg_method', '?')}"


def build(job: Job, *, face=None) -> Plan:
    """All units and stimuli of ``job`` (audio mixed, motion estimated)."""
    from render.stimulus import mode_weights
    from scans.facemodel import FaceModel
    from scenes import presets

    spec = presets.get(job.scene, width=job.width, height=job.height, spp=job.spp, fps=job.fps,
                       denoise=job.denoise, texture_filter=job.texture_filter)
    spec = rendered_spp(spec)
    if job.face is None:
        from scans.default_face import default_face_path, load_default_face

        face_model = face if face is not None else load_default_face()
        face_path = default_face_path()
    else:
        face_model = FaceModel.load(job.face)
        face_path = job.face
    face_sha = _face_sha256(face_model, face_path)
    white = float(presets.reference_white(spec).mean())
    methods = {"face_method": job.face_method, "head_method": job.head_method}
    # the head motion's random residual (estimation.amplitude) seeded per stimulus from [job] seed, as the eyes
    utts = {st.id: _utterance(st, job.fps, dict(methods, head_seed=int(cond.rng_for(job.seed, st.id, "head")
                                                                      .integers(0, 2 ** 31))))
            for st in job.stimuli}
    weights = {sid: mode_weights(u.track, face_model)[:u.n_frames] for sid, u in utts.items()}
    from render.frames import denoise_summary

    denoise = denoise_summary(spec)  # its versions too: another OIDN build gives other frames
    common = {"format": PLAN_FORMAT, "scene": spec, "face_sha256": face_sha, "fps": job.fps, "denoise": denoise}
    if job.exr_half:  # other stored frames (half floats); only when set: float32 outputs keep their inputs hash
        common["exr_half"] = True
    units: dict[str, Unit] = {}
    stims: list[StimPlan] = []
    clipping: list[tuple[float, str]] = []  # (highest level that fits, stimulus id) of mixes that would clip
    for c in job.conditions:
        u = utts[c.stimulus]
        uid = unit_id(c, job.axes)
        if uid not in units:
            if c.head.startswith("other:"):
                poses = cond.head_motion("other", _own_head(u, job.fps), _own_head(utts[c.head[6:]], job.fps))
            elif c.head == "from_f0":
                poses = cond.head_motion("from_f0", _f0_head(u, job.fps))
            else:
                poses = cond.head_motion(c.head, _own_head(u, job.fps))
            unit = Unit(id=uid, stimulus=c.stimulus, head=c.head, weights=np.asarray(weights[c.stimulus]),
                        poses=poses, motion_source=_motion_desc(job, u, methods))
            unit.eye_state, unit.eyes = _unit_eyes(job, spec, u, c, poses)
            unit.inputs_sha256 = sha256_bytes(common, uid, unit.weights, unit.poses, unit.eye_state)
            units[uid] = unit
        try:
            stims.append(_stimulus_audio(job, c, u, utts, uid))
        except AvstimError as exc:
            if getattr(exc, "limit_dbfs", None) is None:
                raise
            clipping.append((exc.limit_dbfs, c.id))
    if clipping:  # one error with the level that fits every stimulus, not one run per stimulus
        top, worst = min(clipping)
        raise AvstimError(f"{job.path}: speech_level_dbfs = {job.speech_level_dbfs:g}: the mixes of {len(clipping)} "
                          f"stimuli would clip (the worst: {worst}); set speech_level_dbfs to "
                          f"{math.floor(top * 10) / 10:g} or below, the highest level at which every stimulus fits")
    from render.frames import face_materials

    # with the spec: the skin maps' lookups as every worker's FaceRenderer chooses them
    materials = face_materials(face_model, base_dir=Path(face_path).parent, spec=spec)[1]
    stale = stale_stimuli(job)
    if stale:
        log.warning("%s: %d file(s) in %s belong to no stimulus of this design (a removed condition or stimulus?): "
                    "%s; they are not listed in stimuli.csv and are left in place: move or delete them", job.path,
                    len(stale), job.out / "stimuli", ", ".join(stale[:6]) + (", ..." if len(stale) > 6 else ""))
    return Plan(job=job, spec=spec, face_path=face_path, face_sha256=face_sha, white=white, units=units,
                stimuli=stims, materials=materials, denoise=denoise)


def sources(job: Job, plan: Plan, s: StimPlan) -> dict:
    """Where a stimulus's parts come from, for ``stimuli.csv``: ``audio_id`` (the [[stimulus]] whose
    audio is heard), ``audio_file`` (its file, job-relative, or ``registry:NAME``), ``congruent``
    (the video's own audio), ``face`` (the face model: a shipped name or a job-relative path) and
    ``motion_source`` (the unit's face motion, as the sidecar's ``inputs.track``)."""
    from scans.default_face import DEFAULT_FACE, makehuman_face_path

    src = job.stimulus(s.audio_id or s.stimulus)
    audio = src.audio_ref if src.audio_ref.startswith("registry:") else os.path.relpath(src.audio, job.root)
    if job.face is None:
        face = DEFAULT_FACE
    elif Path(job.face) == makehuman_face_path():
        face = "makehuman"
    else:
        face = os.path.relpath(job.face, job.root)
    return {"audio_id": src.id, "audio_file": audio, "congruent": src.id == s.stimulus, "face": face,
            "motion_source": plan.units[s.unit].motion_source}


def rendered_spp(spec: dict) -> dict:
    """``spec`` with the spp its sampler renders: Mitsuba's samplers round some counts up to their grid
    (multijitter a x b: 5 -> 6; stratified a^2; ldsampler 2^k).  Asked of the sampler itself, as
    :class:`render.frames.FaceRenderer` does for ``avstim render``, with the same warning, so the
    inputs hash, the denoiser's guide spp and the sidecars record what is rendered."""
    from render import backend

    mi = backend.mitsuba("rgb")
    n = int(mi.load_dict({"type": spec["sampler"], "sample_count": int(spec["spp"])}).sample_count())
    if n == int(spec["spp"]):
        return spec
    log.warning("spp %d: the %s sampler renders %d samples per pixel (its sample grid); recording %d",
                int(spec["spp"]), spec["sampler"], n, n)
    return dict(spec, spp=n)


def stale_stimuli(job: Job) -> list[str]:
    """Names of the files in ``out/stimuli/`` that belong to no stimulus of the job's design (the video,
    sidecar and mouth table of each of ``job.conditions``): left by a removed condition or stimulus, or
    another video preset.  ``farm check`` and ``farm run`` list them; they are never in ``stimuli.csv``,
    and never deleted (they are the user's files)."""
    from render.mouth import table_name
    from render.video import PRESETS

    folder = job.out / "stimuli"
    if not folder.is_dir():
        return []
    ext = PRESETS[job.video_preset].container
    keep = {name for c in job.conditions for name in (f"{c.id}.{ext}", f"{c.id}.json", table_name(c.id))}
    return sorted(p.name for p in folder.iterdir() if p.name not in keep and not p.name.startswith(".tmp-"))


def unit_id(c, axes: dict) -> str:
    """``<stimulus>_head-<head>`` (+ ``_blinks-<b>``, ``_gaze-<g>`` when the job varies them): the frames of a
    stimulus depend on its utterance, head motion and eye conditions only."""
    uid = f"{c.stimulus}_head-{_slug(c.head)}"
    if len(axes.get("blinks", ())) > 1:
        uid += f"_blinks-{_slug(c.blinks)}"
    if len(axes.get("gaze", ())) > 1:
        uid += "_" + gaze_slug(c.gaze)
    return uid


def _unit_eyes(job: Job, spec: dict, u: _Utterance, c, poses: np.ndarray) -> tuple[np.ndarray, dict]:
    """(T, 4) eye state of a unit and its description: blinks from the utterance's own audio (not a
    dubbed one: the talker blinks at the pauses of what it says), gaze on the scene's camera against
    the unit's head motion (:mod:`estimation.eyes`); the seed comes from ``[job] seed`` and the stimulus
    id, so every head / eye condition of an utterance has the same blinks."""
    from estimation.eyes import eye_state

    seed = int(cond.rng_for(job.seed, u.st.id, "eyes").integers(0, 2 ** 31))
    e = eye_state(u.audio, u.sr, poses, fps=job.fps, blinks=c.blinks, gaze=c.gaze, microsaccades=job.microsaccades,
                  seed=seed, scene=spec)
    return e.state, {"model": e.meta["model"], "seed": seed, "blinks": c.blinks, "gaze": c.gaze,
                     "microsaccades": job.microsaccades, "target_mm": e.meta["target_mm"],
                     "blink_onsets_s": [b["onset_s"] for b in e.meta["blink_events"]]}


def _face_sha256(face_model, face_path) -> str:
    """sha256 of the face file, or (textured faces) of the face file's and its textures' hashes:
    a changed texture must not reuse frames rendered with the old one."""
    from render.frames import face_files

    files = face_files(face_model, face_path)
    if len(files) == 1:
        return sha256_file(face_path)
    return sha256_bytes(*[sha256_file(p) for p in files])


def _stimulus_audio(job: Job, c, u: _Utterance, utts: dict, uid: str) -> StimPlan:
    n, sr = len(u.audio), u.sr
    duration = n / sr
    if c.congruent:
        speech, words = u.audio.copy(), list(u.words)
    else:
        d = utts[c.audio_id]
        src = d.audio
        if d.sr != sr:
            from estimation.audio import resample

            src = resample(src, d.sr, sr)
        shift_s = _align_point(u, job.audio_align) - _align_point(d, job.audio_align)
        speech = cond.place(src, n, int(round(shift_s * sr)))
        words = cond.shift_words(d.words, shift_s, duration)
    off = int(round(c.av_offset_ms * 1e-3 * sr))
    heard_before_offset = bool(np.any(speech))
    speech = cond.place(speech, n, off)
    words = cond.shift_words(words, off / sr, duration)
    gain = 0.0
    try:
        if not math.isinf(c.snr_db):
            kind = c.noise if c.noise in ("white", "speech-shaped") else "file"
            rng = cond.rng_for(job.seed, c.id, "noise")
            noise = cond.make_noise(kind, n, sr, rng, speech=speech, path=noise_path(job, c.noise))
            speech, gain = cond.mix_at_snr(speech, noise, c.snr_db, speech_level_dbfs=job.speech_level_dbfs)
        else:
            speech, gain = cond.mix_at_snr(speech, None, c.snr_db, speech_level_dbfs=job.speech_level_dbfs)
    except AvstimError as exc:
        why = ""
        if off and heard_before_offset and not np.any(speech):
            why = (f" (av_offset_ms = {c.av_offset_ms:g} shifts all of its audio out of the "
                   f"{duration:.3f} s excerpt; use a smaller offset or a longer excerpt)")
        err = AvstimError(f"{job.path}: stimulus {c.id}: {exc}{why}")
        err.limit_dbfs = getattr(exc, "limit_dbfs", None)
        raise err from None
    s = StimPlan(id=c.id, condition=c.values(), stimulus=c.stimulus, unit=uid, audio=speech, sample_rate=sr,
                 n_frames=u.n_frames, words=cond.spoken(words), video_words=cond.spoken(u.words), gain_db=gain,
                 audio_id=c.audio_id)
    s.audio_sha256 = sha256_bytes(speech, sr)
    return s
