"""Typed payloads of the farm's two Dask tasks (built by :mod:`render.farm.runner`, run by
:mod:`render.farm.worker`).  Plain dataclasses of numbers, arrays, strings and dicts, so they
pickle to any worker."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FrameTask:
    """Render frames ``frames`` of unit ``unit`` into ``frames_dir`` (one EXR each).

    weights : (n, n_weights) face-model weights and poses : (n, 6) head poses of those frames.
    """

    unit: str
    frames: list
    weights: np.ndarray
    poses: np.ndarray
    face_path: str
    face_sha256: str
    scene: dict
    frames_dir: str
    fps: float
    inputs_sha256: str
    threads: int = 1
    eye_state: np.ndarray | None = None  # (n, 4) estimation.eyes.EYE_STATE_NAMES, None: eyes open, ahead
    exr_compression: str = "zip"  # how the frames are stored: render.exr.write_exr
    exr_half: bool = False  # the plan sets it from the job (render.exr.DEFAULT_HALF by default)


@dataclass
class MuxTask:
    """Assemble stimulus ``id`` from its unit's stored frames ``[(path, sha256)]`` and its audio
    (n,) float64; write ``video`` and its sidecar ``sidecar``.  ``inputs``, ``job``, ``seeds``,
    ``variant`` and ``inputs_sha256`` go into the sidecar (:mod:`render.sidecar`).  ``weights`` (T,
    n_weights) and ``poses`` (T, 6) of the unit, with ``face_path``, give the mouth descriptors
    (``<id>_mouth.csv``, :class:`render.mouth.MouthTable`); None: no table."""

    id: str
    frames: list
    audio: np.ndarray
    sample_rate: int
    fps: float
    scene: dict
    preset: str
    display: str
    white: float
    video: str
    sidecar: str
    inputs_sha256: str
    inputs: dict = field(default_factory=dict)
    job: dict = field(default_factory=dict)
    seeds: dict = field(default_factory=dict)
    variant: str | None = None
    weights: np.ndarray | None = None
    poses: np.ndarray | None = None
    face_path: str | None = None
    face_sha256: str = ""
