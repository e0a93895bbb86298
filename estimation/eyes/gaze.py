"""Gaze held on a target (the camera) while the head moves, with fixational saccades.

* **Counter-rotation (vestibulo-ocular reflex)**: while a target is fixated the eyes
  rotate against the head so that the line of sight stays on it; for the slow, small
  head movements of speech the combined VOR and fixation keep gaze on the target with a
  gain near 1 (Leigh & Zee, "The Neurology of Eye Movements", 5th ed. 2015, ch. 2).
  Per frame the eye-in-head direction is the target direction seen from the eye,
  ``d_head = R_head^T (target - (R_head p_eye + t_head))`` (GRID head frame, the head pose
  of the track), turned into ``gaze_yaw = atan2(d_x, d_z)`` and
  ``gaze_pitch = atan2(-d_y, hypot(d_x, d_z))`` (deg).  These are the angles of
  ``Rotation.from_euler("xyz", [gaze_pitch, gaze_yaw, 0], degrees=True)`` applied to the
  head's forward axis +z, the convention of the head pose's rx, ry: positive yaw turns the
  eye toward the subject's right (+x), positive pitch turns it down.  ``vor_gain`` < 1
  scales the counter-rotation (the eyes then drift with the head).
* **Fixational eye movements** (Martinez-Conde, Macknik & Hubel 2004, "The role of
  fixational eye movements in visual perception", Nat. Rev. Neurosci. 5:229-240):
  microsaccades are conjugate, 0.1-1 deg, about 1-2 per second, with a horizontal
  preference; between them the eyes drift slowly.  Microsaccades correct the fixation
  error the drift builds up (Engbert & Kliegl 2004, "Microsaccades keep the eyes' balance
  during fixation", Psychol. Sci. 15:431-436).  Here: onsets a gamma renewal process
  (shape 4, mean rate ``saccade_rate_hz`` 1.2 /s); amplitude lognormal (median
  ``saccade_median_deg`` 0.3 deg, sigma 0.5), at most 1 deg; direction toward the
  accumulated offset's opposite when it exceeds 0.15 deg (von Mises, kappa 2), otherwise
  horizontal (von Mises about 0 or 180 deg, kappa 1.5); the offset is kept within 1 deg
  of the target.  Duration from the saccadic main sequence, ``21 ms + 2.2 ms/deg * A``
  (Carpenter 1988, "Movements of the Eyes"; microsaccades lie on the same main sequence:
  Zuber, Stark & Cook 1965, Science 150:1459-1460), a smoothstep in position.  Drift: a
  random walk with diffusion ``drift_deg2_per_s`` (0.01 deg^2/s per axis).

Deterministic: drawn from ``numpy.random.default_rng([seed, 2, k])``, one stream per kind of draw
(k = 0 drift, 1 onsets, 2 amplitudes and directions, 3 the start), so that the eye movements up
to a time do not depend on the frame rate or the duration.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from render.errors import AvstimError

GRID_FLIP = np.diag([-1.0, 1.0, 1.0])  # model/world frame <-> GRID head frame (reflect x)
_DT = 0.002  # s, grid of the fixational process


@dataclass(frozen=True)
class Saccade:
    onset_s: float
    duration_s: float
    d_yaw_deg: float
    d_pitch_deg: float

    def as_dict(self) -> dict:
        return {k: round(float(v), 6) for k, v in asdict(self).items()}


def direction_angles(d: np.ndarray) -> np.ndarray:
    """(T, 2) yaw, pitch (deg) of directions (T, 3) in the GRID head frame (see the module docstring)."""
    d = np.asarray(d, dtype=np.float64)
    return np.degrees(np.column_stack([np.arctan2(d[:, 0], d[:, 2]), np.arctan2(-d[:, 1], np.hypot(d[:, 0], d[:, 2]))]))


def gaze_directions(head_pose: np.ndarray, gaze_deg: np.ndarray) -> np.ndarray:
    """(T, 3) unit world gaze directions (GRID frame) of eyes at ``gaze_deg`` (T, 2) yaw, pitch in a
    head at ``head_pose`` (T, 6): ``R_head R_eye (0, 0, 1)``."""
    head_pose = np.asarray(head_pose, dtype=np.float64)
    gaze_deg = np.asarray(gaze_deg, dtype=np.float64)
    if head_pose.ndim != 2 or head_pose.shape[1] != 6 or gaze_deg.shape != (head_pose.shape[0], 2):
        raise AvstimError(f"gaze_directions: head_pose {head_pose.shape}, gaze {gaze_deg.shape}; "
                          "expected (T, 6), (T, 2)")
    R_head = Rotation.from_euler("xyz", head_pose[:, :3], degrees=True)
    R_eye = Rotation.from_euler("xyz", np.column_stack([gaze_deg[:, 1], gaze_deg[:, 0], np.zeros(len(gaze_deg))]),
                                degrees=True)
    return (R_head * R_eye).apply(np.array([0.0, 0.0, 1.0]))


class TargetFixation:
    """Eyes held on ``target_mm`` (world/model frame, mm; the head at the origin) with VOR
    counter-rotation and, when ``microsaccades``, fixational saccades and drift.

    ``averted_deg`` turns the fixated point about the vertical axis through the eye by that
    angle (positive: toward the subject's right, the sign of gaze_yaw).
    ``angles(head_pose, times)`` -> (yaw_pitch (T, 2) deg, in_saccade (T,) bool); after it
    ``saccades_`` lists the :class:`Saccade` events.
    """

    def __init__(self, *, target_mm, averted_deg: float = 0.0, eye_centre_mm=(0.0, 0.0, 0.0), vor_gain: float = 1.0,
                 microsaccades: bool = True, saccade_rate_hz: float = 1.2, saccade_median_deg: float = 0.3,
                 drift_deg2_per_s: float = 0.01, seed: int = 0):
        self.target_mm = target_mm
        self.averted_deg = averted_deg
        self.eye_centre_mm = eye_centre_mm
        self.vor_gain = vor_gain
        self.microsaccades = microsaccades
        self.saccade_rate_hz = saccade_rate_hz
        self.saccade_median_deg = saccade_median_deg
        self.drift_deg2_per_s = drift_deg2_per_s
        self.seed = seed

    def get_params(self) -> dict:
        p = {k: getattr(self, k) for k in ("averted_deg", "vor_gain", "microsaccades", "saccade_rate_hz",
                                           "saccade_median_deg", "drift_deg2_per_s", "seed")}
        p["target_mm"] = [float(v) for v in np.asarray(self.target_mm, float)]
        p["eye_centre_mm"] = [float(v) for v in np.asarray(self.eye_centre_mm, float)]
        return p

    def target_grid(self) -> np.ndarray:
        """(3,) fixated point in the GRID frame (after aversion)."""
        target = np.asarray(self.target_mm, dtype=np.float64)
        eye = np.asarray(self.eye_centre_mm, dtype=np.float64)
        if target.shape != (3,) or eye.shape != (3,) or not (np.all(np.isfinite(target)) and np.all(np.isfinite(eye))):
            raise AvstimError(f"gaze target {self.target_mm!r} / eye centre {self.eye_centre_mm!r}: expected finite "
                              "(3,) points in mm")
        if not (np.isfinite(self.averted_deg) and abs(self.averted_deg) < 90):
            raise AvstimError(f"gaze averted:{self.averted_deg!r}: give an angle in degrees between -90 and 90")
        tg, eg = GRID_FLIP @ target, GRID_FLIP @ eye
        if np.linalg.norm(tg - eg) < 1.0:
            raise AvstimError(f"gaze target {self.target_mm!r} lies at the eye; pass the camera position (mm)")
        R = Rotation.from_euler("y", self.averted_deg, degrees=True)
        return eg + R.apply(tg - eg)

    def angles(self, head_pose: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        head_pose = np.asarray(head_pose, dtype=np.float64)
        times = np.asarray(times, dtype=np.float64)
        if head_pose.ndim != 2 or head_pose.shape[1] != 6 or times.shape != (head_pose.shape[0],):
            raise AvstimError(f"gaze: head_pose has shape {head_pose.shape} and times {times.shape}; expected (T, 6) "
                              "and (T,)")
        target = self.target_grid()
        eye = GRID_FLIP @ np.asarray(self.eye_centre_mm, dtype=np.float64)
        R = Rotation.from_euler("xyz", head_pose[:, :3], degrees=True)
        eye_world = R.apply(eye) + head_pose[:, 3:]
        exact = direction_angles(R.inv().apply(target - eye_world))
        rest = direction_angles((target - eye)[None])[0]
        ang = rest + float(self.vor_gain) * (exact - rest)
        in_sacc = np.zeros(len(times), dtype=bool)
        self.saccades_ = []
        if self.microsaccades and len(times):
            offset, in_sacc = self._fixational(times)
            ang = ang + offset
        return ang, in_sacc

    def _fixational(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # one random stream per kind of draw (drift steps, onsets, the saccades' amplitudes and
        # directions, the start), each drawn in time order: the path up to any time is the same
        # whatever the last frame's time, so every frame rate samples the same eye movements
        # (one stream for all of them made the saccades depend on the grid's length: up to 0.8 deg
        # between 25 and 50 fps renders of one seed, until 2026-12-23)
        drift, ons, rng, start = (np.random.default_rng([int(self.seed), 2, k]) for k in range(4))
        t_end = float(times.max()) + _DT
        grid = np.arange(0.0, t_end + _DT, _DT)
        steps = drift.standard_normal((len(grid), 2)) * np.sqrt(2.0 * self.drift_deg2_per_s * _DT)
        onsets = []
        t = ons.uniform() * ons.gamma(4.0, 1.0 / (4.0 * self.saccade_rate_hz))
        while t < t_end:
            onsets.append(t)
            t += ons.gamma(4.0, 1.0 / (4.0 * self.saccade_rate_hz))
        o = start.normal(0.0, 0.1, 2)
        off = np.zeros((len(grid), 2))
        flag = np.zeros(len(grid), dtype=bool)
        k_next, i = 0, 0
        while i < len(grid):
            if k_next < len(onsets) and grid[i] >= onsets[k_next]:
                amp = float(min(1.0, self.saccade_median_deg * np.exp(0.5 * rng.standard_normal())))
                if np.hypot(*o) > 0.15:
                    theta = rng.vonmises(np.arctan2(-o[1], -o[0]), 2.0)
                else:
                    theta = rng.vonmises(0.0, 1.5) + (np.pi if rng.uniform() < 0.5 else 0.0)
                new = o + amp * np.array([np.cos(theta), np.sin(theta)])
                r = np.hypot(*new)
                if r > 1.0:
                    new = new / r
                dur = 0.021 + 0.0022 * amp
                n = max(1, int(round(dur / _DT)))
                s = (np.arange(1, n + 1) / n)
                s = s * s * (3.0 - 2.0 * s)
                j = min(len(grid), i + n)
                off[i:j] = o + s[: j - i, None] * (new - o)
                flag[i:j] = True
                self.saccades_.append(Saccade(float(grid[i]), dur, *(new - o)))
                o = new
                k_next += 1
                while k_next < len(onsets) and onsets[k_next] < grid[min(j, len(grid) - 1)]:
                    k_next += 1  # onsets during this saccade are absorbed by it
                i = j
                continue
            o = o + steps[i]
            r = np.hypot(*o)
            if r > 1.0:
                o = o / r
            off[i] = o
            i += 1
        idx = np.clip(np.round(times / _DT).astype(np.int64), 0, len(grid) - 1)
        return off[idx], flag[idx]

