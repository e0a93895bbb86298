"""Speech audio -> :class:`FaceTrack` with the shipped models.

``estimate_track`` computes, for frame ``i`` at ``i / fps`` s, the acoustic features
(:mod:`estimation.features`, and :mod:`estimation.spectral` for models that use log mel
energies) and F0 (:mod:`estimation.f0`) with the settings the models
were trained with (stored in the model files), predicts face PCs with the face
method and within-utterance head motion with the head method, adds the eye state
(:mod:`estimation.eyes`: blinks timed to the speech, gaze held on the camera against that
head motion) and packs them with the face PCA into a track.  The head motion is the head
model's estimate restored to the talker's amplitude (``HeadContextMLP.sample`` etc.,
:mod:`estimation.amplitude`) with ``head_seed``; the seed and the amplitude method are
recorded in the track's ``source``.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

from .audio import is_silent, resample, warn_clipping
from .closure import track_basis
from .f0 import extract_f0
from .face import FACE_INPUTS, face_inputs
from .features import acoustic_features
from .head import head_features
from .models import load_closure_model, load_face_model, load_head_model, load_pca, pca_rest
from .spectral import DEFAULT_MEL, log_mel_features
from .cliargs import fps_fraction, fps_text
from .track import FaceTrack, resample_frames
from .voice import voice_meta

log = logging.getLogger(__name__)

MODEL_FPS = 25.0  # the models' frame rate when their PCA file does not say (its meta "fps": the training data's)


def estimate_track(audio: np.ndarray, sample_rate: float, *, fps: float = 25.0, n_frames: int | None = None,
                   face_method: str | None = None, head_method: str | None = None, source: str = "",
                   models_dir=None, closure: bool = True, rest: bool = True, head_seed: int = 0,
                   eyes: str | None = "speech", eye_seed: int = 0, scene: str | dict = "perception") -> FaceTrack:
    """Estimate a face track from mono speech audio.

    Parameters
    ----------
    audio : (N,) float mono, full scale 1 (a (N, C) array is mixed to mono)
    sample_rate : Hz; resampled to the models' rate (16 kHz) with a warning if different
    fps : output frame rate; frame ``i`` at ``i / fps`` s
    n_frames : default ``round(fps * N / sample_rate)``
    face_method, head_method : names (defaults: ``DEFAULT_FACE_METHOD`` / ``DEFAULT_HEAD_METHOD``)
    eyes : ``--eyes`` mode of :data:`estimation.eyes.EYE_MODES` (``"speech"``, ``"open"``), or None for
        a track without eye state; eye_seed : its seed; scene : preset name or spec whose camera the eyes
        fixate
    closure : close the lips where the model set's closure head (``face_closure.npz``,
        :mod:`estimation.closure`) says the talker's are closed (/p b m/, silence): the track then
        has one more basis row than the PCA, the closure mode, and ``face_pcs`` (T, K + 1); model
        sets without a closure head give the face method's PCs as they are
    rest : with ``closure``, also close the lips in the pauses (:func:`estimation.closure.rest_mask`:
        silent runs of at least 0.3 s, less 0.2 s before speech resumes and 0.1 s after it stops,
        relative to the recording's own levels), whatever the closure head says there
    head_seed : seed of the head motion's random residual (same seed, same motion)

    Returns
    -------
    FaceTrack with ``face_pcs`` (T, K), ``head_pose`` (T, 6) (motion about the reference pose) and
    ``eye_state`` (T, 4) (``meta["eyes"]``: its model, seed and events) unless ``eyes`` is None.
    """
    from .face import DEFAULT_FACE_METHOD
    from .head import DEFAULT_HEAD_METHOD

    face_method = face_method or DEFAULT_FACE_METHOD
    head_method = head_method or DEFAULT_HEAD_METHOD
    audio = _checked_audio(audio, sample_rate, fps, head_seed, source)
    face = load_face_model(face_method, models_dir=models_dir)
    head = load_head_model(head_method, models_dir=models_dir)
    pca = load_pca(models_dir=models_dir)
    rate = float(pca.meta.get("sample_rate", 16000))
    window_s = float(pca.meta.get("window_s", 0.04))
    n_frames = _frame_count(audio, sample_rate, window_s, fps, n_frames)
    model_fps = float(pca.meta.get("fps", MODEL_FPS))
    same_rate = fps_fraction(fps) == fps_fraction(model_fps)
    n_model = n_frames if same_rate else _frame_count(audio, sample_rate, window_s, model_fps, None)
    src = source or "audio"
    audio = _audio_at_model_rate(audio, sample_rate, rate, src)
    times = np.arange(n_model) / model_fps
    feats, f0 = _speech_features(audio, rate, times, pca.meta)
    pcs, mel = _face_method_pcs(face, face_method, audio, rate, times, feats)
    names = tuple(pca.meta.get("marker_names", [f"m{i}" for i in range(pca.mean_.shape[0])]))
    closer = load_closure_model(models_dir=models_dir, pca=pca) if closure else None
    prob = (_closure_prob(closer, audio, rate, times, feats, mel, model_fps, rest=rest)
            if closer is not None else None)
    pose = head.sample(head_features(f0, feats[:, -1]), seed=int(head_seed), fps=model_fps)
    if not same_rate:  # the models' frames -> the output's instants (docs/formats.md, "Frame rates")
        pcs, pose = resample_frames(pcs, model_fps, fps, n_frames), resample_frames(pose, model_fps, fps, n_frames)
        if prob is not None:
            prob = np.clip(resample_frames(prob[:, None], model_fps, fps, n_frames)[:, 0], 0.0, 1.0)
    if closer is not None:
        pcs = np.hstack([pcs, _closure_mode(pcs, prob, closer, pca, names)[:, None]])
    mean, basis = track_basis(pca, closer)
    if not (np.all(np.isfinite(pcs)) and np.all(np.isfinite(pose))):  # defensive: should not happen
        raise AvstimError("estimate_track: the models produced NaN/inf; retrain them with 'avstim estimate train'")
    eye = _eye_state(eyes, audio, rate, pose, fps, eye_seed, scene)
    desc = _track_source(src, face_method, head_method, head, head_seed, closer, eyes, rest)
    if not same_rate:
        desc += f"; estimated at {fps_text(model_fps)} fps, resampled to {fps_text(fps)} fps (pchip)"
    return FaceTrack(fps=float(fps), face_pcs=pcs, head_pose=pose, pca_mean=mean, pca_basis=basis,
                     marker_names=names, source=desc, rest=pca_rest(pca),
                     eye_state=None if eye is None else eye.state,
                     meta={**({"eyes": eye.meta} if eye is not None else {}), **voice_meta(audio, rate, f0, pca, src)})


def _checked_audio(audio, sample_rate, fps, head_seed, source: str) -> np.ndarray:
    """``audio`` as (N,) float64 mono (a (N, C) array mixed down); AvstimError naming a bad argument."""
    audio = np.asarray(audio, dtype=np.float64)
    if audio.ndim == 2:
        audio = audio.mean(axis=1)
    if audio.ndim != 1:
        raise AvstimError(f"estimate_track: audio has shape {audio.shape}; expected (N,) mono or (N, C)")
    if not (np.isfinite(sample_rate) and sample_rate > 0):
        raise AvstimError(f"estimate_track: sample_rate={sample_rate!r}; pass the audio's rate in Hz")
    if not (np.isfinite(fps) and fps > 0):
        raise AvstimError(f"estimate_track: fps={fps!r}; pass a positive frame rate")
    if isinstance(head_seed, bool) or not isinstance(head_seed, (int, np.integer)) or head_seed < 0:
        raise AvstimError(f"estimate_track: head_seed={head_seed!r}; pass a non-negative integer")
    if not np.all(np.isfinite(audio)):
        n_bad = int(np.count_nonzero(~np.isfinite(audio)))
        raise AvstimError(f"{source or 'estimate_track'}: the audio holds {n_bad} NaN/inf samples (first at "
                          f"{int(np.flatnonzero(~np.isfinite(audio))[0]) / sample_rate:.3f} s); repair or re-export "
                          "the recording")
    return audio


def _frame_count(audio: np.ndarray, sample_rate, window_s: float, fps, n_frames: int | None) -> int:
    """Frames of the track (default ``round(fps * duration)``), once the audio is known to hold one
    ``window_s`` analysis window."""
    n_min = int(np.ceil(window_s * sample_rate))
    if audio.shape[0] < n_min:
        raise AvstimError(f"estimate_track: audio is {audio.shape[0]} samples "
                          f"({audio.shape[0] / sample_rate * 1000:.1f} ms), "
                          f"shorter than one {window_s * 1000:.0f} ms analysis window; pass at least "
                          f"{n_min} samples (pad the recording with silence)")
    duration = audio.shape[0] / sample_rate
    if n_frames is None:
        n_frames = max(1, int(round(fps * duration)))
    if n_frames < 1:
        raise AvstimError(f"estimate_track: n_frames={n_frames}; pass a positive frame count")
    return n_frames


def _audio_at_model_rate(audio: np.ndarray, sample_rate, rate: float, src: str) -> np.ndarray:
    """Warn about silent or clipped audio; resample it to the models' ``rate`` (with a warning)."""
    if is_silent(audio):
        log.warning("%s: audio is silent (RMS < 1e-4 of full scale); the track holds the rest face", src)
    warn_clipping(audio, src)
    if int(round(sample_rate)) != int(round(rate)):
        log.warning("estimate_track: resampling audio from %g Hz to the models' %g Hz", sample_rate, rate)
        audio = resample(audio, sample_rate, rate)
    return audio


def _speech_features(audio: np.ndarray, rate: float, times: np.ndarray, meta: dict):
    """(T, 11) LSP + log RMS features and (T,) F0 with the settings the models were trained with."""
    window_s = float(meta.get("window_s", 0.04))
    feats = acoustic_features(audio, rate, times, window_s=window_s, order=int(meta.get("lpc_order", 10)))
    f0 = extract_f0(audio, rate, times, fmin=float(meta.get("f0_min", 60)), fmax=float(meta.get("f0_max", 400)))
    return feats, f0


def _log_mel(audio: np.ndarray, rate: float, times: np.ndarray, settings: dict) -> np.ndarray:
    """(T, B) log mel energies with :data:`DEFAULT_MEL` updated by a model's ``settings``."""
    mel_cfg = {**DEFAULT_MEL, **settings}
    mel_cfg["offsets_s"] = tuple(mel_cfg["offsets_s"])
    return log_mel_features(audio, rate, times, **mel_cfg)


def _face_method_pcs(face, face_method: str, audio: np.ndarray, rate: float, times: np.ndarray, feats: np.ndarray):
    """The face method's (T, K) PCs and the log mel energies it used (None for LSP-only methods)."""
    kind = getattr(face, "meta", {}).get("inputs") or FACE_INPUTS[face_method]
    mel = None
    if "mel" in kind:
        mel = _log_mel(audio, rate, times, getattr(face, "meta", {}).get("mel", {}))
    return face.predict(face_inputs(kind, feats, mel)), mel


def _closure_prob(closer, audio: np.ndarray, rate: float, times: np.ndarray, feats: np.ndarray,
                  mel: np.ndarray | None, fps: float, *, rest: bool) -> np.ndarray:
    """(T,) the closure head's probability that the lips are closed at the model frames ``times``,
    1 in the pauses with ``rest`` (:func:`estimation.closure.rest_mask`), as
    :func:`estimation.train.apply_closure` takes it."""
    from .closure import rest_mask

    ckind = closer.meta.get("inputs", "mel+lsp")
    if "mel" in ckind and mel is None:
        mel = _log_mel(audio, rate, times, {})
    prob = closer.predict(face_inputs(ckind, feats, mel))[:, 0]
    return np.where(rest_mask(feats[:, -1], fps), 1.0, prob) if rest else prob


def _closure_mode(pcs: np.ndarray, prob: np.ndarray, closer, pca, names: tuple) -> np.ndarray:
    """(T,) closure-mode coefficient closing the lips of the PCs (T, K) where ``prob`` (T,) says so
    (:func:`estimation.closure.close_lips`, the rule of :func:`estimation.train.apply_closure`)."""
    from .closure import close_lips

    return close_lips(pca.inverse_transform(pcs), prob, names, direction=np.asarray(closer.meta["direction"]),
                      closed_gap_mm=float(closer.meta["closed_gap_mm"]))


def _eye_state(eyes: str | None, audio: np.ndarray, rate: float, pose: np.ndarray, fps: float, eye_seed: int,
               scene):
    """The eye model's output for ``--eyes`` mode ``eyes`` (None: no eye state)."""
    if eyes is None:
        return None
    from .eyes import eye_state_for_mode

    return eye_state_for_mode(eyes, audio, rate, pose, fps=float(fps), seed=eye_seed, scene=scene)


def _track_source(src: str, face_method: str, head_method: str, head, head_seed: int, closer,
                  eyes: str | None, rest: bool = True) -> str:
    """The track's ``source``: input, methods, head amplitude and seed, closure method and rest
    rule, eye mode."""
    return (f"{src}; face={face_method}; head={head_method} (amplitude={head.amplitude}, seed={int(head_seed)})"
            + ("; closure=" + str(closer.meta.get("method", "closure-mlp")) + ("" if rest else " (rest off)")
               if closer is not None else "")
            + (f"; eyes={eyes}" if eyes else ""))
