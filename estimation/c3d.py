"""C3D motion-capture trials -> a recording folder (``avstim estimate import-c3d``).

A lab's own talker, recorded with an optical system (Qualisys, Vicon, OPTOTRAK via NDI
tools) and exported as one C3D file per trial, becomes a folder that ``avstim estimate
train --data`` reads (``docs/formats.md``, "C3D import"):

* **Markers**: ``POINT:LABELS`` mapped by a marker-map file (TOML or JSON, :func:`load_marker_map`)
  onto the 18-marker GRID/OPTOTRAK layout (+ the 8 inner-lip points where the lab has
  them); ``POINT:UNITS`` mm, cm or m -> mm; gaps (ezc3d's NaN for a negative residual, or an
  exact (0, 0, 0)) stay NaN.  A lip marker with more than :data:`MAX_LIP_GAP` of its frames
  missing is refused.  Labels match exactly or after a ``Subject:`` prefix (Vicon).
* **Head pose**: from the rigid head markers the map names, as in
  ``../shared/data/grid_s1/README.md`` (steps 6-7) but rigid (optical markers are metric, so
  no scale): a generalised Procrustes analysis over the frames of all trials gives the
  reference head shape, first unweighted, then with weights ``w_k = 1/max(r_k, median(r)/2)^2``
  from each marker's residual RMS ``r_k``; it is turned to the mean head orientation.  The
  head frame's axes are the GRID ones: +x toward the subject's right (the mean right-minus-left
  vector of the mapped ``*_left`` / ``*_right`` face markers), +y up (the lab's up axis, the
  map's ``head.up``, made orthogonal to x), +z toward the face's front (y x x in a right-handed
  lab: the frame is left-handed as GRID's); origin: the map's ``head.origin`` marker (GRID: the
  nose bridge) at the reference pose, else the head markers' centroid.  Each frame's pose is
  the weighted rigid fit (:func:`estimation.rigid.rigid_pose`) of its head markers onto the
  reference, and the face markers are mapped into the head frame: ``R^T (M - t)``.
* **Rate**: markers and poses at the C3D's ``POINT:RATE`` (e.g. 100-200 Hz) are low-pass
  filtered (4th-order Butterworth at 0.4 x the target rate, forward-backward) and sampled at
  the folder's frame rate (default 25 fps, that of the shipped models; frame ``i`` at
  ``i / fps`` s from the trial's first frame); an output frame within half a frame of a gap
  of a marker is NaN for that marker (an invalid frame).
* **Audio**: the map's analog channel (``ANALOG:LABELS``, rate >= 8 kHz; peak-normalised to
  0.9, the gain is stored), or ``<trial>.wav`` / ``<trial>.flac`` beside the C3D (kept at its
  level), assumed to start at the trial's first frame; resampled to 16 kHz, written as 16-bit FLAC
  of exactly ``T * 16000 / fps`` samples.  Audio shorter than the markers is refused.
* **Alignment**: ``<trial>.TextGrid`` beside the C3D (Praat, :mod:`estimation.textgrid`):
  the word tier -> ``word_labels`` / ``word_times``, a phone tier -> ``phone_labels`` /
  ``phone_times`` (empty intervals -> ``sil``).
* **Tracks**: ``tracks/<id>.npz``, each trial's measured motion as a face track
  (``avstim render --track``): its markers re-centred on the shipped face PCA's mean (as
  training centres an utterance) and projected on it and the closure mode by name
  (:func:`estimation.closure.project_markers`), invalid frames interpolated.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)

LAYOUT_MARKERS = ("chin_mid", "chin_left", "chin_right", "ul_mid", "ul_left", "ul_right", "ll_mid", "ll_left",
                  "ll_right", "lc_left", "lc_right", "cheek_mid_left", "cheek_mid_right", "cheek_low_left",
                  "cheek_low_right", "jaw_left", "jaw_right", "nose_tip")
INNER_LIP_NAMES = ("ul_inner_mid", "ul_inner_left", "ul_inner_right", "ll_inner_mid", "ll_inner_left",
                   "ll_inner_right", "lc_inner_left", "lc_inner_right")
LIP_PREFIXES = ("ul_", "ll_", "lc_")
MAX_LIP_GAP = 0.20
MIN_AUDIO_RATE = 8000.0
SAMPLE_RATE = 16000
TARGET_PEAK = 0.9
UNITS_MM = {"mm": 1.0, "millimeters": 1.0, "cm": 10.0, "m": 1000.0, "meters": 1000.0}
AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
MAP_KEYS = ("format", "markers", "inner_lips", "head", "audio", "textgrid")
MAP_FORMAT = "avstim-c3d-map/1"
WORD_TIERS = ("words", "word")
PHONE_TIERS = ("phones", "phone", "phonemes", "segments")
MAX_GPA_FRAMES = 4000
FLAT_TAIL_S = 0.25


# --- the marker map ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MarkerMap:
    """A lab's marker names on the avstim layout (see ``docs/formats.md``, "Marker map")."""

    path: str
    markers: dict[str, str]  # layout name -> C3D label (layout order)
    inner_lips: dict[str, str] = field(default_factory=dict)
    head: tuple[str, ...] = ()
    origin: str | None = None
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    audio_channel: str | None = None
    word_tiers: tuple[str, ...] = WORD_TIERS
    phone_tiers: tuple[str, ...] = PHONE_TIERS

    @property
    def labels(self) -> list[str]:
        """Every C3D label the map needs (face markers, inner lips, head markers), each once."""
        out = []
        for lab in [*self.markers.values(), *self.inner_lips.values(), *self.head]:
            if lab not in out:
                out.append(lab)
        return out


def _table(d: dict, key: str, where: str) -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise AvstimError(f"{where}: field '{key}' must be a table of names; see examples/c3d/qualisys_map.toml")
    return v


def _name_table(d: dict, key: str, allowed: tuple[str, ...], where: str) -> dict[str, str]:
    v = _table(d, key, where)
    for k, lab in v.items():
        if k not in allowed:
            raise AvstimError(f"{where}: field '{key}.{k}' is not a layout name; use one of {', '.join(allowed)}")
        if not isinstance(lab, str) or not lab.strip():
            raise AvstimError(f"{where}: field '{key}.{k}' must be the C3D marker label (a non-empty string)")
    return {k: v[k].strip() for k in allowed if k in v}


def load_marker_map(path: str | os.PathLike) -> MarkerMap:
    """Read and check a marker-map file (``.toml`` or ``.json``)."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise AvstimError(f"{where}: marker map not found; pass --map a .toml or .json file "
                          "(e.g. examples/c3d/qualisys_map.toml)")
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            d = tomllib.loads(path.read_text(encoding="utf-8"))
        elif path.suffix.lower() == ".json":
            d = json.loads(path.read_text(encoding="utf-8"))
        else:
            raise AvstimError(f"{where}: marker maps are .toml or .json files; rename it or convert it")
    except AvstimError:
        raise
    except Exception as exc:  # noqa: BLE001 - any syntax error is the same user error
        raise AvstimError(f"{where}: not a readable marker map ({exc.__class__.__name__}: {exc}); fix its syntax")
    if not isinstance(d, dict):
        raise AvstimError(f"{where}: a marker map is a table with [markers] and [head]; see examples/c3d/")
    unknown = [k for k in d if k not in MAP_KEYS]
    if unknown:
        raise AvstimError(f"{where}: field '{unknown[0]}' is not known; the fields are {', '.join(MAP_KEYS)}")
    if d.get("format", MAP_FORMAT) != MAP_FORMAT:
        raise AvstimError(f"{where}: field 'format' is {d['format']!r}; expected {MAP_FORMAT!r} (or leave it out)")
    markers = _name_table(d, "markers", LAYOUT_MARKERS, where)
    if len(markers) < 3:
        raise AvstimError(f"{where}: field 'markers' maps {len(markers)} layout marker(s); map at least the lips "
                          f"({', '.join(n for n in LAYOUT_MARKERS if n.startswith(LIP_PREFIXES))})")
    missing = [n for n in LAYOUT_MARKERS if n not in markers]
    if missing:
        log.warning("%s: layout marker(s) %s not mapped; the recording folder holds the other %d", where,
                    ", ".join(missing), len(markers))
    inner = _name_table(d, "inner_lips", INNER_LIP_NAMES, where)
    labels = list(markers.values()) + list(inner.values())
    dup = sorted({lab for lab in labels if labels.count(lab) > 1})
    if dup:
        raise AvstimError(f"{where}: C3D label {dup[0]!r} is mapped onto more than one layout marker; map each "
                          "label once")
    head = _table(d, "head", where)
    hm = head.get("markers", [])
    if not (isinstance(hm, list) and all(isinstance(h, str) and h.strip() for h in hm) and len(set(hm)) >= 3):
        raise AvstimError(f"{where}: field 'head.markers' must list at least 3 distinct rigid head-marker labels "
                          "(head band, forehead, nose bridge), e.g. markers = [\"HEAD_L\", \"HEAD_R\", \"NASION\"]")
    origin = head.get("origin")
    if origin is not None and origin not in hm and origin not in labels:
        raise AvstimError(f"{where}: field 'head.origin' {origin!r} is not one of the mapped or head markers; name "
                          "the marker at the nose bridge, or leave it out (the head markers' centroid)")
    up = str(head.get("up", "+z")).strip().lower()
    if up not in AXES:
        raise AvstimError(f"{where}: field 'head.up' is {up!r}; give the lab axis that points up: "
                          f"{', '.join(AXES)}")
    audio = _table(d, "audio", where)
    ch = audio.get("channel") or None
    if ch is not None and not isinstance(ch, str):
        raise AvstimError(f"{where}: field 'audio.channel' must be the analog channel label (a string)")
    tg = _table(d, "textgrid", where)
    tiers = {}
    for k, default in (("words", WORD_TIERS), ("phones", PHONE_TIERS)):
        v = tg.get(k)
        if v is not None and not isinstance(v, str):
            raise AvstimError(f"{where}: field 'textgrid.{k}' must be a tier name (a string)")
        tiers[k] = (v,) if v else default
    return MarkerMap(where, markers, inner, tuple(h.strip() for h in hm), origin, tuple(float(a) for a in AXES[up]),
                     ch.strip() if ch else None, tiers["words"], tiers["phones"])


# --- reading one trial ------------------------------------------------------------------------------------------

@dataclass
class Trial:
    """One C3D trial, read and checked.

    ``points`` (T, K, 3) mm in lab axes for ``MarkerMap.labels`` (NaN = gap) at ``rate`` Hz;
    ``audio`` (N,) at ``audio_rate`` Hz from the trial's first frame."""

    path: Path
    rate: float
    units: str
    points: np.ndarray
    labels: list[str]
    audio: np.ndarray
    audio_rate: float
    audio_source: str
    audio_gain: float = 1.0

    def get(self, labels) -> np.ndarray:
        """(T, len(labels), 3) of these labels."""
        return self.points[:, [self.labels.index(lab) for lab in labels]]


def _label_index(labels: list[str]) -> dict[str, int]:
    """label -> index; a ``Subject:Label`` label also answers to ``Label`` where only one subject has it
    (exact labels win)."""
    short: dict[str, list[int]] = {}
    for i, lab in enumerate(labels):
        if ":" in lab:
            short.setdefault(lab.split(":", 1)[1].strip(), []).append(i)
    idx = {k: v[0] for k, v in short.items() if len(v) == 1}
    idx.update({lab: i for i, lab in enumerate(labels)})
    return idx


def _param(c, group: str, name: str, default=None):
    return c["parameters"].get(group, {}).get(name, {}).get("value", default)


def _point_labels(c) -> list[str]:
    labels = [str(s).strip() for s in _param(c, "POINT", "LABELS", [])]
    k = 2
    while _param(c, "POINT", f"LABELS{k}") is not None:  # files with > 255 points continue in LABELS2, ...
        labels += [str(s).strip() for s in _param(c, "POINT", f"LABELS{k}")]
        k += 1
    return labels


def _units(c, where: Path) -> tuple[str, float]:
    u = _param(c, "POINT", "UNITS", [])
    unit = (str(u[0]) if len(u) else "mm").strip().lower() or "mm"
    if unit not in UNITS_MM:
        raise AvstimError(f"{where}: field 'POINT:UNITS' is {unit!r}; expected mm, cm or m - re-export the trial "
                          "with metric units")
    return unit, UNITS_MM[unit]


def _audio(c, path: Path, mmap: MarkerMap) -> tuple[np.ndarray, float, str, float]:
    """(audio (N,), rate, source, gain) of a trial: the map's analog channel or a WAV/FLAC beside it."""
    if mmap.audio_channel is None:
        from .audio import load_audio

        for suf in (".wav", ".WAV", ".flac", ".FLAC"):
            f = path.with_suffix(suf)
            if f.is_file():
                x, sr = load_audio(f)
                return x, float(sr), str(f), 1.0
        raise AvstimError(f"{path}: no audio: the map {mmap.path} names no analog channel ([audio] channel) and "
                          f"there is no {path.stem}.wav beside the trial; add one of them")
    labels = [str(s).strip() for s in _param(c, "ANALOG", "LABELS", [])]
    j = _label_index(labels).get(mmap.audio_channel)
    if j is None:
        raise AvstimError(f"{path}: analog channel {mmap.audio_channel!r} (the map's [audio] channel) is not in this "
                          f"C3D (ANALOG:LABELS: {', '.join(labels[:8]) or 'none'}); fix the map's channel name")
    rate_v = _param(c, "ANALOG", "RATE", [])
    rate = float(rate_v[0]) if len(rate_v) else 0.0
    if rate < MIN_AUDIO_RATE:
        raise AvstimError(f"{path}: audio channel {mmap.audio_channel!r} is sampled at {rate:g} Hz; speech needs "
                          f"at least {MIN_AUDIO_RATE:g} Hz - record the microphone faster or put a WAV "
                          "beside the trial")
    a = np.asarray(c["data"]["analogs"], dtype=np.float64)
    x = a.reshape(a.shape[-2], a.shape[-1])[j]
    if not np.all(np.isfinite(x)):
        raise AvstimError(f"{path}: audio channel {mmap.audio_channel!r} holds NaN/inf samples; re-export the trial")
    x = x - x.mean()
    peak = float(np.max(np.abs(x))) if x.size else 0.0
    if peak <= 0:
        raise AvstimError(f"{path}: audio channel {mmap.audio_channel!r} is silent (all samples equal); check the "
                          "channel name in the map")
    gain = TARGET_PEAK / peak
    return x[:_recorded_length(x, rate)] * gain, rate, f"{path}:{mmap.audio_channel}", gain


def _recorded_length(x: np.ndarray, rate: float) -> int:
    """Samples of an analog audio channel before a flat tail of more than :data:`FLAT_TAIL_S` (a channel
    whose capture stopped early is padded with a constant by the exporter; a microphone never is)."""
    changed = np.flatnonzero(x != x[-1])
    n = 0 if changed.size == 0 else int(changed[-1]) + 1
    return n if len(x) - n > FLAT_TAIL_S * rate else len(x)


def read_trial(path, mmap: MarkerMap) -> Trial:
    """Read one C3D trial: the map's markers (mm, NaN gaps) and its audio, checked (see module docstring)."""
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise AvstimError(f"{path}: C3D file not found; pass existing .c3d files or a folder of them")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # noqa: BLE001
        raise AvstimError(f"{path}: not a readable C3D file ({exc.__class__.__name__}); re-export the trial") from None
    labels = _point_labels(c)
    idx = _label_index(labels)
    missing = [lab for lab in mmap.labels if lab not in idx]
    if missing:
        raise AvstimError(f"{path}: marker {missing[0]!r}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1
                          else "") + f" of the map {Path(mmap.path).name} is not in this C3D (POINT:LABELS: "
                          f"{', '.join(labels[:6])}{' ...' if len(labels) > 6 else ''}); fix the map's labels")
    rate_v = _param(c, "POINT", "RATE", [])
    rate = float(rate_v[0]) if len(rate_v) else 0.0
    if not (np.isfinite(rate) and rate > 0):
        raise AvstimError(f"{path}: field 'POINT:RATE' is missing or not positive; re-export the trial")
    unit, scale = _units(c, path)
    pts = np.asarray(c["data"]["points"], dtype=np.float64)[:3]  # (3, L, T)
    X = pts[:, [idx[lab] for lab in mmap.labels], :].transpose(2, 1, 0) * scale  # (T, K, 3) mm
    if X.shape[0] < 2:
        raise AvstimError(f"{path}: holds {X.shape[0]} marker frame(s); a trial needs at least 2")
    X[np.all(X == 0.0, axis=2)] = np.nan  # (0, 0, 0) is a gap in several exporters
    X[~np.all(np.isfinite(X), axis=2)] = np.nan
    _check_lip_gaps(path, X, mmap)
    audio, arate, src, gain = _audio(c, path, mmap)
    need = (X.shape[0] - 1) / rate
    have = len(audio) / arate
    if have < need:
        raise AvstimError(f"{src}: the audio holds {have:.3f} s of sound but marker {mmap.labels[0]!r} covers "
                          f"{need:.3f} s ({X.shape[0]} frames at {rate:g} Hz); supply the full recording or trim "
                          "the trial")
    return Trial(path, rate, unit, X, mmap.labels, audio, arate, src, gain)


def _check_lip_gaps(path: Path, X: np.ndarray, mmap: MarkerMap) -> None:
    """AvstimError for the first lip marker with more than :data:`MAX_LIP_GAP` of its frames missing."""
    names = {**mmap.markers, **mmap.inner_lips}
    T = X.shape[0]
    for name, lab in names.items():
        if not name.startswith(LIP_PREFIXES):
            continue
        frac = float(np.mean(np.isnan(X[:, mmap.labels.index(lab), 0])))
        if frac > MAX_LIP_GAP:
            raise AvstimError(f"{path}: lip marker {lab!r} ({name}) has gaps in {frac:.0%} of its {T} frames (more "
                              f"than {MAX_LIP_GAP:.0%}); fill the gaps in the tracking software or leave the trial out")
    for lab in mmap.labels:
        frac = float(np.mean(np.isnan(X[:, mmap.labels.index(lab), 0])))
        if frac > MAX_LIP_GAP:
            log.warning("%s: marker %r has gaps in %.0f%% of its frames; those frames are invalid", path, lab,
                        100 * frac)


# --- the head frame ---------------------------------------------------------------------------------------------

@dataclass
class HeadFrame:
    """The session's head frame: ``q = axes @ (p_lab - origin)``; ``reference`` (K, 3) mm is the
    head markers' reference shape in it, ``weights`` (K,) their Procrustes weights."""

    labels: tuple[str, ...]
    reference: np.ndarray
    weights: np.ndarray
    axes: np.ndarray
    origin: np.ndarray
    residual_rms: np.ndarray
    origin_label: str | None

    def to_frame(self, p: np.ndarray) -> np.ndarray:
        """Lab points (..., 3) -> head-frame-axes coordinates (..., 3)."""
        return (np.asarray(p) - self.origin) @ self.axes.T


def _fit(X: np.ndarray, ref: np.ndarray, w: np.ndarray):
    """Weighted rigid fits X_i ~ R_i ref + t_i of full frames X (N, K, 3) (Kabsch, all frames at once):
    (R (N, 3, 3) proper rotations, t (N, 3))."""
    wn = w / w.sum()
    qc = wn @ ref
    pc = np.einsum("k,nki->ni", wn, X)
    cov = np.einsum("k,nki,kj->nij", wn, X - pc[:, None], ref - qc)  # sum_k w_k (P_k - pc)(Q_k - qc)^T
    U, _, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.repeat(np.eye(3)[None], len(X), 0)
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = U @ D @ Vt
    return R, pc - R @ qc


def _gpa(X: np.ndarray, w: np.ndarray, iters: int = 4):
    """Weighted rigid generalised Procrustes of frames X (N, K, 3): (reference (K, 3), R, t)."""
    ref = X[0].copy()
    for _ in range(iters):
        R, t = _fit(X, ref, w)
        ref = np.einsum("nji,nkj->nki", R, X - t[:, None]).mean(axis=0)  # R^T (X - t), averaged
    return ref, *_fit(X, ref, w)


def head_frame(trials: list[Trial], mmap: MarkerMap) -> HeadFrame:
    """The reference head shape and head frame of a session's trials (see module docstring)."""
    from scipy.spatial.transform import Rotation

    H = np.concatenate([t.get(mmap.head) for t in trials])
    full = np.all(np.isfinite(H.reshape(len(H), -1)), axis=1)
    if not full.any():
        raise AvstimError(f"{trials[0].path}: no frame of the {len(trials)} trial(s) has all head markers "
                          f"({', '.join(mmap.head)}) visible; fix the head markers' labels in {mmap.path}")
    Hf = H[full][np.unique(np.linspace(0, full.sum() - 1, MAX_GPA_FRAMES).astype(int))]
    K = len(mmap.head)
    ref, R, t = _gpa(Hf, np.ones(K))
    res = Hf - (np.einsum("nij,kj->nki", R, ref) + t[:, None])
    r = np.sqrt(np.mean(np.sum(res ** 2, axis=2), axis=0))
    w = 1.0 / np.maximum(r, max(np.median(r) / 2, 1e-6)) ** 2
    w /= w.sum()
    ref, R, t = _gpa(Hf, w)
    ref = Rotation.from_matrix(R).mean().apply(ref) + t.mean(axis=0)  # at the mean head pose
    R, t = _fit(Hf, ref, w)
    res = Hf - (np.einsum("nij,kj->nki", R, ref) + t[:, None])
    r = np.sqrt(np.mean(np.sum(res ** 2, axis=2), axis=0))
    # face markers at the reference pose (every full-head frame of every trial), for the axes and the origin
    F, pairs = [], []
    face = {**mmap.markers, **mmap.inner_lips}
    for tr in trials:
        h = tr.get(mmap.head)
        ok = np.all(np.isfinite(h.reshape(len(h), -1)), axis=1)
        if ok.any():
            Rt, tt = _fit(h[ok], ref, w)
            F.append(np.einsum("nji,nkj->nki", Rt, tr.get(list(face.values()))[ok] - tt[:, None]))
    Fm = np.nanmean(np.concatenate(F), axis=0)
    names = list(face)
    for n in names:
        if n.endswith("_left") and n[:-5] + "_right" in names:
            d = Fm[names.index(n[:-5] + "_right")] - Fm[names.index(n)]
            if np.all(np.isfinite(d)):
                pairs.append(d)
    if not pairs:
        raise AvstimError(f"{mmap.path}: no left/right pair of face markers (e.g. lc_left + lc_right) is mapped and "
                          "seen; the head frame's x axis (toward the subject's right) needs one")
    x = np.mean(pairs, axis=0)
    x /= np.linalg.norm(x)
    up = np.asarray(mmap.up, dtype=np.float64)
    y = up - (up @ x) * x
    if np.linalg.norm(y) < 0.3:
        raise AvstimError(f"{mmap.path}: field 'head.up' points along the subject's left-right axis; give the lab "
                          "axis that points up (e.g. \"+z\" for Qualisys/Vicon, \"+y\" for some OPTOTRAK set-ups)")
    y /= np.linalg.norm(y)
    axes = np.stack([x, y, np.cross(y, x)])  # rows: right, up, forward (left-handed as GRID's head frame)
    if mmap.origin is None:
        origin = w @ ref
        log.warning("%s: no head.origin; the head frame's origin is the head markers' centroid (GRID's is the "
                    "nose bridge)", mmap.path)
    elif mmap.origin in mmap.head:
        origin = ref[list(mmap.head).index(mmap.origin)]
    else:
        origin = Fm[list(face.values()).index(mmap.origin)]
    return HeadFrame(tuple(mmap.head), (ref - origin) @ axes.T, w, axes, origin, r, mmap.origin)


# --- one trial into the head frame, at the folder's rate ----------------------------------------------------------

def trial_motion(trial: Trial, frame: HeadFrame, mmap: MarkerMap):
    """(markers (T, M, 3), inner (T, L, 3) or None, pose (T, 6), fit_rms (T,)) of ``trial`` at its
    own rate: head-frame mm, GRID pose convention; NaN where a marker is missing or the head
    fit had fewer than 3 head markers."""
    from scipy.spatial.transform import Rotation

    from .rigid import rigid_pose

    H = frame.to_frame(trial.get(frame.labels))
    pose = rigid_pose(H, frame.reference, weights=frame.weights)
    ok = np.all(np.isfinite(pose), axis=1)
    rot = Rotation.from_euler("xyz", np.where(ok[:, None], pose[:, :3], 0.0), degrees=True)
    pred = np.einsum("nij,kj->nki", rot.as_matrix(), frame.reference) + np.where(ok[:, None], pose[:, 3:], 0)[:, None]
    seen = np.isfinite(H[..., 0])
    w = frame.weights[None] * seen
    err = np.sum(np.nan_to_num(H - pred) ** 2, axis=2)
    fit_rms = np.where(ok, np.sqrt(np.sum(w * err, axis=1) / np.maximum(w.sum(axis=1), 1e-12)), np.nan)

    def head(labels):
        P = frame.to_frame(trial.get(labels))
        out = np.einsum("nji,nkj->nki", rot.as_matrix(), P - np.where(ok[:, None], pose[:, 3:], 0)[:, None])
        out[~ok] = np.nan
        return out

    markers = head(list(mmap.markers.values()))
    inner = head(list(mmap.inner_lips.values())) if mmap.inner_lips else None
    return markers, inner, pose, fit_rms


def resample_frames(x: np.ndarray, rate: float, fps: float) -> np.ndarray:
    """Samples (T, G, D) at ``rate`` Hz -> (T', G, D) at ``fps`` (frame ``i`` at ``i / fps`` s,
    ``T' = floor((T - 1) fps / rate) + 1``): each group ``g`` (a marker: its D coordinates) is
    low-pass filtered when ``fps < rate`` (4th-order Butterworth at 0.4 fps, forward-backward,
    gaps bridged linearly for the filter) and interpolated linearly; an output frame within
    half an output frame of a gap (any NaN of the group) is NaN."""
    from scipy.signal import butter, sosfiltfilt

    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3:
        raise AvstimError(f"resample_frames: samples have shape {x.shape}; expected (T, G, D)")
    T, G, D = x.shape
    n_out = int(np.floor((T - 1) * fps / rate + 1e-9)) + 1
    s = np.arange(n_out) * (rate / fps)  # output frame -> fractional source index
    idx = np.arange(T)
    gap = ~np.all(np.isfinite(x), axis=2)  # (T, G)
    y = np.empty((T, G * D))
    flat = x.reshape(T, G * D)
    for j in range(G * D):
        ok = ~gap[:, j // D]
        y[:, j] = np.interp(idx, idx[ok], flat[ok, j]) if ok.any() else 0.0
    sos = butter(4, 0.4 * fps, fs=rate, output="sos") if fps < rate / 1.01 else None
    if sos is not None and T > 27:
        y = sosfiltfilt(sos, y, axis=0)
    out = np.stack([np.interp(s, idx, y[:, j]) for j in range(G * D)], axis=1).reshape(n_out, G, D)
    h = 0.5 * rate / fps
    lo = np.clip(np.floor(s - h).astype(int), 0, T - 1)
    hi = np.clip(np.ceil(s + h).astype(int), 0, T - 1)
    cg = np.concatenate([np.zeros((1, G)), np.cumsum(gap, axis=0)])
    bad = (cg[hi + 1] - cg[lo]) > 0  # (T', G)
    bad |= ~np.any(~gap, axis=0)[None]
    out[bad] = np.nan
    return out


# --- alignment, audio, tracks -----------------------------------------------------------------------------------

def _alignment(path: Path, mmap: MarkerMap):
    """(words, phones) from ``<trial>.TextGrid`` beside the C3D (each (labels, times) or None)."""
    from .textgrid import read_textgrid

    tgp = next((f for f in (path.with_suffix(".TextGrid"), path.with_suffix(".textgrid")) if f.is_file()), None)
    if tgp is None:
        return None, None, None
    tg = read_textgrid(tgp)
    words = tg.find(*mmap.word_tiers)
    if words is None:
        raise AvstimError(f"{tgp}: no interval tier named {' / '.join(mmap.word_tiers)} (tiers: "
                          f"{', '.join(t.name for t in tg.tiers) or 'none'}); name the word tier in the map's "
                          "[textgrid] words")
    phones = tg.find(*mmap.phone_tiers)
    return words.alignment(), None if phones is None else phones.alignment(), tgp


def _speech(trial: Trial, n_frames: int, fps: float) -> np.ndarray:
    """The trial's audio at :data:`SAMPLE_RATE`, cut or zero-padded to ``n_frames / fps`` s."""
    from .audio import resample

    x = resample(trial.audio, trial.audio_rate, SAMPLE_RATE)
    n = int(round(n_frames * SAMPLE_RATE / fps))
    return np.concatenate([x[:n], np.zeros(max(0, n - len(x)))])


def measured_track(markers: np.ndarray, names, valid: np.ndarray, pose: np.ndarray, fps: float, source: str):
    """A :class:`estimation.track.FaceTrack` of measured head-frame ``markers`` (T, M, 3) named
    ``names``: re-centred on the shipped face PCA's mean (:func:`estimation.train.centre_utterance`)
    and projected on it (+ the closure mode) by name; invalid frames interpolated; None when the
    shipped models are missing or no frame is valid."""
    from .closure import project_markers, track_basis
    from .models import MODELS_DIR, load_closure_model, load_pca, pca_path, pca_rest
    from .track import FaceTrack
    from .train import centre_utterance, inner_indices

    if not pca_path().is_file():
        log.warning("%s: no shipped face PCA, so no track written", MODELS_DIR)
        return None
    ok = np.asarray(valid, bool)
    if not ok.any():
        return None
    pca = load_pca()
    closure = load_closure_model(pca=pca)
    pnames = [str(n) for n in pca.meta.get("marker_names", [])]
    use = [i for i, n in enumerate(names) if n in pnames]
    sub = [names[i] for i in use]
    m = centre_utterance(markers[:, use], ok, pca.mean_[[pnames.index(n) for n in sub]], inner_indices(sub))
    t = np.arange(len(m))
    X, P = m.reshape(len(m), -1).copy(), np.array(pose, dtype=np.float64)
    for A in (X, P):
        for j in range(A.shape[1]):
            A[:, j] = np.interp(t, t[ok], A[ok, j])
    mean, basis = track_basis(pca, closure)
    return FaceTrack(fps=float(fps), face_pcs=project_markers(pca, X.reshape(m.shape), sub, closure), head_pose=P,
                     pca_mean=mean, pca_basis=basis, marker_names=tuple(pnames or sub),
                     source=f"measured: {source}", rest=pca_rest(pca))


# --- the import -------------------------------------------------------------------------------------------------

def find_trials(inputs) -> list[Path]:
    """C3D paths of ``inputs`` (files, or folders: their ``*.c3d``, sorted)."""
    out = []
    for p in map(Path, inputs):
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix.lower() == ".c3d" and f.is_file())
            if not found:
                raise AvstimError(f"{p}: folder holds no .c3d files; pass the trials' folder or the files")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise AvstimError(f"{p}: not found; pass .c3d files or a folder of them")
    return out


def import_c3d(inputs, map_path, out_dir, *, fps: float = 25.0, tracks: bool = True) -> Path:
    """Import C3D trials (files or folders ``inputs``) with the marker map ``map_path`` into the
    recording folder ``out_dir`` (see module docstring); returns its ``manifest.json``."""
    from render.atomic import save_npz

    from .recording import utterance_id, write_manifest, write_utterance

    mmap = load_marker_map(map_path)
    out_dir = Path(out_dir)
    if (out_dir / "manifest.json").exists():
        raise AvstimError(f"{out_dir}: already holds a recording folder (manifest.json); pass a new --out folder")
    paths = find_trials(inputs)
    ids = [utterance_id(p.stem) for p in paths]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise AvstimError(f"{paths[ids.index(dup[0])]}: two trials give the utterance id {dup[0]!r}; rename one")
    trials = [read_trial(p, mmap) for p in paths]  # every trial checked before anything is written
    aligns = [_alignment(p, mmap) for p in paths]
    frame = head_frame(trials, mmap)
    utts = []
    for uid, tr, (words, phones, tgp) in zip(ids, trials, aligns):
        markers, inner, pose, rms = trial_motion(tr, frame, mmap)
        m = resample_frames(markers, tr.rate, fps)
        il = None if inner is None else resample_frames(inner, tr.rate, fps)
        p = resample_frames(pose[:, None], tr.rate, fps)[:, 0]
        r = resample_frames(rms[:, None, None], tr.rate, fps)[:, 0, 0]
        T = len(m)
        audio = _speech(tr, T, fps)
        extra = {"head_scale": np.ones(T, np.float32), "fit_rms": r.astype(np.float32),
                 "marker_labels": np.array(list(mmap.markers.values())), "source_c3d": np.array(str(tr.path)),
                 "marker_rate": np.float64(tr.rate), "audio_gain": np.float64(tr.audio_gain)}
        write_utterance(out_dir, uid, audio=audio, sample_rate=SAMPLE_RATE, fps=fps, markers=m,
                        marker_names=list(mmap.markers), head_pose=p, inner_lips=il,
                        inner_lip_names=list(mmap.inner_lips), words=words, phones=phones, extra=extra)
        valid = np.isfinite(m.reshape(T, -1)).all(1) & np.isfinite(p).all(1)
        if il is not None:
            valid &= np.isfinite(il.reshape(T, -1)).all(1)
        if tracks:
            names = list(mmap.markers) + list(mmap.inner_lips)
            allm = m if il is None else np.concatenate([m, il], axis=1)
            track = measured_track(allm, names, valid, p, fps, str(tr.path))
            if track is not None:
                track.save(out_dir / "tracks" / f"{uid}.npz")
        utts.append({"id": uid, "n_frames": T, "duration_s": round(T / fps, 6), "valid_frames": int(valid.sum()),
                     "c3d": str(tr.path), "marker_rate_hz": tr.rate, "units": tr.units, "audio": tr.audio_source,
                     "textgrid": None if tgp is None else str(tgp)})
        log.info("%s -> %s: %d frames (%d valid)", tr.path, uid, T, int(valid.sum()))
    save_npz(out_dir / "head_reference.npz", {
        "head_marker_labels": np.array(frame.labels), "stable_weight": frame.weights,
        "reference_shape_mm": frame.reference, "residual_rms_mm": frame.residual_rms,
        "axes_lab": frame.axes, "origin_lab_mm": frame.origin, "origin_label": np.array(frame.origin_label or "")})
    return write_manifest(out_dir, utts, fps=fps, sample_rate=SAMPLE_RATE, source="avstim estimate import-c3d",
                          map=str(mmap.path), marker_names=list(mmap.markers), inner_lip_names=list(mmap.inner_lips))
