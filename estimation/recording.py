"""Writing a recording folder (the layout ``avstim estimate train --data`` reads, ``docs/formats.md``).

:func:`write_utterance` writes ``<id>.flac`` (mono 16-bit) and ``<id>.npz`` (motion) of one
utterance, :func:`write_manifest` the folder's ``manifest.json``; every file is written to a
temp file beside it and renamed into place (:mod:`render.atomic`), so an interrupted import
leaves whole files only.  The readers are :func:`estimation.train.load_utterance` and
:func:`estimation.train.list_ids`.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

from render.atomic import atomic_path, save_npz
from render.atomic import write_text as atomic_write_text
from render.errors import AvstimError

log = logging.getLogger(__name__)

HEAD_POSE_NAMES = ("rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm")
_ID = re.compile(r"[^A-Za-z0-9_.-]+")


def utterance_id(stem: str) -> str:
    """A file-name-safe utterance id from a trial's file stem (runs of other characters -> ``_``)."""
    uid = _ID.sub("_", stem).strip("._")
    if not uid:
        raise AvstimError(f"{stem!r}: no usable utterance id in this file name; rename the trial file")
    return uid


def write_utterance(folder, uid: str, *, audio: np.ndarray, sample_rate: int, fps: float, markers: np.ndarray,
                    marker_names, head_pose: np.ndarray, valid: np.ndarray | None = None,
                    inner_lips: np.ndarray | None = None, inner_lip_names=(), words=None, phones=None,
                    extra: dict | None = None) -> tuple[Path, Path]:
    """Write ``<uid>.flac`` + ``<uid>.npz`` of one utterance into ``folder``.

    Parameters
    ----------
    audio : (N,) float in [-1, 1] mono speech at ``sample_rate`` Hz, starting at frame 0
    markers : (T, M, 3) mm head frame (NaN = gap), named ``marker_names`` (M,)
    head_pose : (T, 6) rx, ry, rz deg + tx, ty, tz mm (NaN = not measured)
    valid : (T,) bool, default: frames whose markers and pose are all finite
    inner_lips : (T, L, 3) mm or None, named ``inner_lip_names`` (L,)
    words, phones : (labels (N,), times (N, 2) s) or None
    extra : more arrays for the ``.npz``

    Returns (audio path, motion path).
    """
    import soundfile as sf

    m = np.asarray(markers, dtype=np.float64)
    pose = np.asarray(head_pose, dtype=np.float64)
    T = m.shape[0]
    names = [str(n) for n in marker_names]
    if m.ndim != 3 or m.shape[1:] != (len(names), 3) or pose.shape != (T, 6):
        raise AvstimError(f"write_utterance {uid}: markers {m.shape}, head_pose {pose.shape} for {len(names)} "
                          "names; expected (T, M, 3) and (T, 6)")
    finite = np.isfinite(m.reshape(T, -1)).all(1) & np.isfinite(pose).all(1)
    arrays = {"id": np.array(uid), "fps": np.float64(fps), "sample_rate": np.int64(sample_rate),
              "frame_times": np.arange(T) / float(fps), "markers": m.astype(np.float32),
              "marker_names": np.array(names), "head_pose": pose.astype(np.float32),
              "head_pose_names": np.array(HEAD_POSE_NAMES)}
    if inner_lips is not None:
        il = np.asarray(inner_lips, dtype=np.float64)
        if il.shape != (T, len(inner_lip_names), 3):
            raise AvstimError(f"write_utterance {uid}: inner_lips {il.shape}; expected "
                              f"({T}, {len(inner_lip_names)}, 3)")
        finite &= np.isfinite(il.reshape(T, -1)).all(1)
        arrays["inner_lips"] = il.astype(np.float32)
        arrays["inner_lip_names"] = np.array([str(n) for n in inner_lip_names])
    arrays["valid"] = finite if valid is None else np.asarray(valid, bool) & finite
    for key, al in (("word", words), ("phone", phones)):
        if al is not None:
            labels, times = al
            arrays[f"{key}_labels"] = np.array([str(s) for s in labels], dtype=str)
            arrays[f"{key}_times"] = np.asarray(times, dtype=np.float64).reshape(-1, 2)
    arrays.update(extra or {})
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    x = np.clip(np.asarray(audio, dtype=np.float64), -1.0, 1.0)
    flac = folder / f"{uid}.flac"
    with atomic_path(flac) as tmp:
        sf.write(str(tmp), x, int(sample_rate), subtype="PCM_16", format="FLAC")
    npz = save_npz(folder / f"{uid}.npz", arrays)
    return flac, npz


def write_manifest(folder, utterances: list[dict], **fields) -> Path:
    """``manifest.json`` of ``folder``: ``fields`` + ``utterances`` (each a dict with ``id``)."""
    if not utterances or any("id" not in u for u in utterances):
        raise AvstimError(f"{folder}: no utterances to list; import at least one trial")
    return atomic_write_text(Path(folder) / "manifest.json",
                             json.dumps({**fields, "utterances": utterances}, indent=2) + "\n")
