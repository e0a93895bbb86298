"""Eye state per frame: blinks timed to the speech and gaze held on the camera.

``eye_state(audio, sample_rate, head_pose, fps=..., blinks=..., gaze=..., seed=...)``
returns an :class:`EyeTrack`: ``state`` (T, 4) with columns :data:`EYE_STATE_NAMES` =
``blink_l, blink_r`` (0 open ... 1 closed), ``gaze_yaw_deg, gaze_pitch_deg`` (eye rotation
in the head: ``Rotation.from_euler("xyz", [gaze_pitch, gaze_yaw, 0], degrees=True)`` in the
GRID head frame, the convention of the head pose's rx, ry; in the model frame it is
``S R S`` with ``S = diag(-1, 1, 1)``, as :func:`render.frames.pose_matrix` does for the
head), plus ``meta`` (seed, methods, parameters, the blink and saccade events).

Models (one module per method, each citing its sources):

* blinks (:mod:`.blinks`): ``"speech"`` — timed to the pauses of the speech
  (:mod:`.pauses`) at conversational rates, with a refractory gap, closing faster than
  opening; ``"none"`` — never.
* gaze (:mod:`.gaze`): ``"camera"`` — the eyes counter-rotate the head (VOR) to stay on
  the camera, with microsaccades and drift unless ``microsaccades=False``;
  ``"averted:<deg>"`` — the same, on a point turned ``deg`` about the vertical axis
  (positive: toward the subject's right).
* lid follows gaze: the upper lid moves with vertical eye position (Becker & Fuchs 1988,
  "Lid-eye coordination during vertical gaze changes in man and monkey", J. Neurophysiol.
  60:1227-1252).  The blink columns carry it: ``blink = clip(b + (1 - b) * LID_GAIN_PER_DEG
  * pitch, 0, 1)`` with ``b`` the blink curve and ``pitch`` the fixation pitch (deg,
  positive down), ``LID_GAIN_PER_DEG = 1/45``: blink 1 is taken as 45 deg of lid travel, so
  the lid lowers one degree per degree of downward gaze; upward gaze leaves it at 0.
* eyes during blinks: they move down (and nasally) by a few degrees and back (Collewijn,
  van der Steen & Steinman 1985, "Human eye movements associated with blinks and
  prolonged eyelid closure", J. Neurophysiol. 54:11-27): ``pitch += BLINK_EYE_DOWN_DEG * b``.

Modes of ``avstim render --eyes`` (:data:`EYE_MODES`): ``speech`` = speech blinks, camera
gaze with microsaccades; ``open`` = no blinks, camera gaze without microsaccades (eyes
open and still on the camera, counter-rotating the head).

The camera position comes from the scene (:func:`scenes.presets.camera_origin`, the head
at the origin); the eye rotation centre is the head frame's origin (the nose bridge, a
cyclopean eye: one gaze for both eyes; a renderer may converge each eye on
``meta["target_mm"]``).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

import numpy as np

from render.errors import AvstimError

from .blinks import BLINK_METHODS, blink_curve, make_blink_model
from .gaze import TargetFixation, direction_angles, gaze_directions
from .pauses import speech_pauses

log = logging.getLogger(__name__)

EYE_STATE_NAMES = ("blink_l", "blink_r", "gaze_yaw_deg", "gaze_pitch_deg")
EYE_MODES = {"speech": {"blinks": "speech", "gaze": "camera", "microsaccades": True},
             "open": {"blinks": "none", "gaze": "camera", "microsaccades": False}}
LID_GAIN_PER_DEG = 1.0 / 45.0
BLINK_EYE_DOWN_DEG = 2.0
MODEL_NAME = "estimation.eyes/2"  # /1 until 2026-12-23: the fixational movements depended on the frame rate

__all__ = [
    "BLINK_METHODS",
    "EYE_MODES",
    "EYE_STATE_NAMES",
    "EyeTrack",
    "blink_curve",
    "camera_target",
    "check_eye_state",
    "direction_angles",
    "eye_state",
    "eye_state_for_mode",
    "gaze_directions",
    "parse_gaze",
    "speech_pauses",
    "world_gaze_error_deg",
]


@dataclass
class EyeTrack:
    """``state`` (T, 4) float: :data:`EYE_STATE_NAMES`; ``in_saccade`` (T,) bool; ``meta`` JSON-able dict."""

    state: np.ndarray
    meta: dict = field(default_factory=dict)
    in_saccade: np.ndarray | None = None


def parse_gaze(text: str) -> float:
    """``"camera"`` -> 0, ``"averted:<deg>"`` -> deg (float); else :class:`AvstimError`."""
    if text == "camera":
        return 0.0
    m = re.fullmatch(r"averted:([-+]?\d+(\.\d*)?|[-+]?\.\d+)", str(text))
    if m is None or not abs(float(m.group(1))) < 90:
        raise AvstimError(f"gaze {text!r} is not known; use \"camera\" or \"averted:<deg>\" with deg between -90 "
                          "and 90 (positive: toward the talker's right), e.g. \"averted:10\"")
    return float(m.group(1))


def camera_target(scene: str | dict = "perception") -> np.ndarray:
    """(3,) camera position (mm, world = model frame, the head at the origin) of a scene preset
    name or spec dict."""
    from scenes import presets

    spec = presets.get(scene) if isinstance(scene, str) else scene
    return presets.camera_origin(spec)


def check_eye_state(a, n_frames: int | None = None, where: str = "eye_state") -> np.ndarray:
    """``a`` as (T, 4) float64, finite, blinks in [0, 1]; :class:`AvstimError` naming ``where`` otherwise."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 4 or (n_frames is not None and a.shape[0] != n_frames):
        exp = f"({n_frames if n_frames is not None else 'T'}, 4)"
        raise AvstimError(f"{where} has shape {a.shape}; expected {exp} = {', '.join(EYE_STATE_NAMES)}")
    if not np.all(np.isfinite(a)):
        rows = np.unique(np.nonzero(~np.isfinite(a))[0])
        raise AvstimError(f"{where} holds NaN/inf (first bad row {rows[0]}, {len(rows)} rows); remake it with "
                          "'avstim estimate run'")
    if a[:, :2].min() < 0 or a[:, :2].max() > 1:
        raise AvstimError(f"{where}: blink_l/blink_r range {a[:, :2].min():.3g}..{a[:, :2].max():.3g}; they must "
                          "lie in [0, 1] (0 open, 1 closed)")
    return a


def eye_state(audio: np.ndarray, sample_rate: float, head_pose: np.ndarray, *, fps: float,
              blinks: str = "speech", gaze: str = "camera", microsaccades: bool = True, seed: int = 0,
              target_mm=None, scene: str | dict = "perception", blink_params: dict | None = None,
              gaze_params: dict | None = None) -> EyeTrack:
    """Eye state for ``head_pose`` (T, 6) frames at ``fps`` of mono speech ``audio`` (N,).

    blinks : ``"speech"`` | ``"none"``; gaze : ``"camera"`` | ``"averted:<deg>"``;
    target_mm : (3,) camera position (default: the ``scene`` preset's camera);
    seed : int, all randomness (the same seed gives the same state).
    """
    head_pose = np.asarray(head_pose, dtype=np.float64)
    if head_pose.ndim != 2 or head_pose.shape[1] != 6 or head_pose.shape[0] < 1:
        raise AvstimError(f"eye_state: head_pose has shape {head_pose.shape}; expected (T, 6) with T >= 1")
    if not np.all(np.isfinite(head_pose)):
        raise AvstimError("eye_state: head_pose holds NaN/inf; interpolate the head track first")
    if not (np.isfinite(fps) and fps > 0):
        raise AvstimError(f"eye_state: fps={fps!r}; pass a positive frame rate")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise AvstimError(f"eye seed {seed!r}: give a non-negative integer")
    audio = np.asarray(audio, dtype=np.float64)
    if audio.ndim == 2:
        audio = audio.mean(axis=1)
    averted = parse_gaze(gaze)
    target = camera_target(scene) if target_mm is None else np.asarray(target_mm, dtype=np.float64)
    T = head_pose.shape[0]
    times = np.arange(T) / float(fps)

    bm = make_blink_model(blinks, seed=int(seed), **(blink_params or {}))
    events = bm.events(audio, sample_rate)
    b = blink_curve(events, times)
    gm = TargetFixation(target_mm=target, averted_deg=averted, microsaccades=bool(microsaccades), seed=int(seed),
                        **(gaze_params or {}))
    ang, in_sacc = gm.angles(head_pose, times)
    lid = np.clip(LID_GAIN_PER_DEG * ang[:, 1], 0.0, 1.0)
    closure = np.clip(b + (1.0 - b) * lid, 0.0, 1.0)
    pitch = ang[:, 1] + BLINK_EYE_DOWN_DEG * b
    state = np.column_stack([closure, closure, ang[:, 0], pitch])
    pauses = getattr(bm, "pauses_", None)
    meta = {
        "model": MODEL_NAME, "seed": int(seed), "blinks": blinks, "gaze": gaze, "microsaccades": bool(microsaccades),
        "target_mm": [round(float(v), 6) for v in target], "fixated_point_grid_mm":
            [round(float(v), 6) for v in gm.target_grid()],
        "lid_gain_per_deg": LID_GAIN_PER_DEG, "blink_eye_down_deg": BLINK_EYE_DOWN_DEG,
        "blink_params": bm.get_params(), "gaze_params": gm.get_params(),
        "blink_events": [e.as_dict() for e in events],
        "saccade_events": [s.as_dict() for s in gm.saccades_],
        "pauses_s": [] if pauses is None else [[round(float(a), 4), round(float(c), 4)] for a, c in pauses.intervals],
    }
    if events:
        log.info("eyes: %d blinks in %.1f s (%.1f /min), %d microsaccades", len(events), T / fps,
                 60.0 * len(events) * fps / T, len(gm.saccades_))
    return EyeTrack(state=state, meta=meta, in_saccade=in_sacc)


def eye_state_for_mode(mode: str, audio, sample_rate, head_pose, **kw) -> EyeTrack:
    """:func:`eye_state` with the blinks / gaze / microsaccades of ``--eyes`` ``mode`` (:data:`EYE_MODES`)."""
    if mode not in EYE_MODES:
        raise AvstimError(f"--eyes {mode!r} is not known; use one of: {', '.join(EYE_MODES)}")
    out = eye_state(audio, sample_rate, head_pose, **EYE_MODES[mode], **kw)
    out.meta["mode"] = mode
    return out


def world_gaze_error_deg(head_pose: np.ndarray, state: np.ndarray, target_mm,
                         eye_centre_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(T,) angle (deg) between the world gaze (head rotation + eye rotation) and the direction from the
    (moving) eye to ``target_mm`` (world/model frame)."""
    from .gaze import GRID_FLIP

    head_pose = np.asarray(head_pose, dtype=np.float64)
    state = check_eye_state(state, head_pose.shape[0])
    g = gaze_directions(head_pose, state[:, 2:4])
    from scipy.spatial.transform import Rotation

    eye = Rotation.from_euler("xyz", head_pose[:, :3], degrees=True).apply(GRID_FLIP @ np.asarray(eye_centre_mm, float))
    d = GRID_FLIP @ np.asarray(target_mm, float) - (eye + head_pose[:, 3:])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((g * d).sum(1), -1.0, 1.0)))

