"""Training and evaluation of the shipped estimators on a recording folder.

A recording folder is laid out like ``../shared/data/grid_s1``: ``manifest.json``
(``utterances[].id``; optional, see :func:`list_ids`) and per utterance ``<id>.flac`` (mono) + ``<id>.npz``
(``markers`` (T, M, 3) mm with NaN on invalid frames, ``valid`` (T,), ``head_pose``
(T, 6), ``fps``, ``marker_names``; optional ``inner_lips`` (T, 8, 3) with ``inner_lip_names``
and the word alignment ``word_labels`` / ``word_times``).  Frame ``i`` is at ``i / fps`` s.

Inner lips: where a recording has ``inner_lips``, they are appended after its markers, by
name (``marker_names`` + ``inner_lip_names``), so the PCA, the estimators and the tracks
cover them like any marker; recordings without them train and score on their markers alone.

Targets
-------
* face: markers with each utterance's mean shape (over its valid frames) removed and
  the global mean shape added back; a 7-component :class:`FacePCA` is fitted on them
  and gives the PCs.  So ``pca_mean`` is the dataset-mean face and the PCs describe
  within-utterance motion (the renderer animates motion about a neutral shape);
* head: ``head_pose`` minus the utterance's mean pose.

Held-out split (``split_ids``): ids sorted by their ``sha1`` hex digest; the last
``holdout`` fraction (default 20 %) is the test set.  ``evaluate`` scores the stored
(by default the shipped) models on every utterance of a folder; with ``holdout`` it
trains on the rest of the split and reports on the test set.

Scores: Pearson r pooled over frames, with each coordinate centred by its mean within
its utterance (invalid frames masked): ``r_T`` over all markers x axes, ``r_regions``
over the markers of each region, ``r_pc`` per face PC, ``r_head`` per pose component.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.errors import AvstimError

from .audio import load_audio, warn_clipping
from .analysis import CLOSED_MM, INNER_GAP_MARKERS, closure_scores, f0_head_correlation, has_inner_lips, inner_gap_mm
from .closure import (CLOSURE_METHOD, CLOSURE_PARAMS, close_lips, closure_direction, project_markers, rest_mask,
                      track_basis)
from .f0 import extract_f0
from .face import DEFAULT_FACE_METHOD, FACE_INPUTS, FACE_METHODS, face_inputs, make_face_estimator
from .features import acoustic_features
from .head import DEFAULT_HEAD_METHOD, HEAD_METHODS, head_features, make_head_estimator
from .models import (MODELS_DIR, closure_model_path, face_model_path, head_model_path, load_closure_model, load_model,
                     pca_path, save_model)
from .pca import FacePCA
from .spectral import DEFAULT_MEL, log_mel_features

log = logging.getLogger(__name__)

SAMPLE_RATE = 16000
WINDOW_S = 0.04
LPC_ORDER = 10
F0_RANGE = (60.0, 400.0)
N_COMPONENTS = 7
REGIONS = {
    "chin": ("chin_",),
    "upper_lip": ("ul_",),
    "lower_lip": ("ll_",),
    "lip_corner": ("lc_",),
    "cheek": ("cheek_",),
    "inner_lips": (),  # the names holding INNER_TAG (the other regions leave them out)
}
INNER_TAG = "_inner"


def region_indices(names) -> dict[str, list[int]]:
    """{region: marker indices} of :data:`REGIONS` for marker ``names``: the inner-lip points
    (names holding :data:`INNER_TAG`) form the region "inner_lips" only."""
    names = [str(n) for n in names]
    out = {}
    for r, pre in REGIONS.items():
        if r == "inner_lips":
            out[r] = [i for i, n in enumerate(names) if INNER_TAG in n]
        else:
            out[r] = [i for i, n in enumerate(names) if n.startswith(pre) and INNER_TAG not in n]
    return out


def feature_meta() -> dict:
    """Feature settings stored with every model (the pipeline reuses them)."""
    return {"sample_rate": SAMPLE_RATE, "window_s": WINDOW_S, "lpc_order": LPC_ORDER,
            "f0_min": F0_RANGE[0], "f0_max": F0_RANGE[1],
            "mel": {k: list(v) if isinstance(v, tuple) else v for k, v in DEFAULT_MEL.items()}}


def list_ids(data_dir, *, audio: bool = True) -> list[str]:
    """Utterance ids of a recording folder.

    From ``<data_dir>/manifest.json`` (``utterances[].id``) when it exists.  Without a
    manifest: the sorted stems of the folder's ``<id>.npz`` files - with ``audio`` (the
    speech path) only those with a matching ``<id>.flac`` / ``<id>.wav`` (the others are
    skipped with a warning); ``audio=False`` (EMG folders, which hold no audio) all of them.
    The rule used is logged.
    """
    data_dir = Path(data_dir)
    man = data_dir / "manifest.json"
    if not man.is_file():
        return _ids_from_files(data_dir, audio=audio)
    try:
        m = json.loads(man.read_text())
        ids = [str(u["id"]) for u in m["utterances"]]
    except Exception as exc:  # noqa: BLE001
        raise AvstimError(f"{man}: field 'utterances[].id' unreadable ({exc.__class__.__name__}); "
                          "the manifest must list the utterance ids (or remove it: the folder's "
                          "<id>.npz files are then the utterances)") from None
    if not ids:
        raise AvstimError(f"{man}: lists no utterances; pass a folder with recordings")
    log.info("%s: %d utterance ids from the manifest", man, len(ids))
    return ids


def _ids_from_files(data_dir: Path, *, audio: bool) -> list[str]:
    """Ids of a folder without manifest.json (see :func:`list_ids`)."""
    stems = sorted(p.stem for p in data_dir.glob("*.npz") if p.is_file() and not p.name.startswith("."))
    if not audio:
        if not stems:
            raise AvstimError(f"{data_dir}: no manifest.json and no <id>.npz recordings; pass --data a recording "
                              "folder such as ../shared/data/grid_s1_emg")
        log.info("%s: no manifest.json; the utterances are the %d <id>.npz files (sorted by id)", data_dir, len(stems))
        return stems
    ids = [s for s in stems if (data_dir / f"{s}.flac").is_file() or (data_dir / f"{s}.wav").is_file()]
    if not ids:
        found = (f"{len(stems)} .npz file(s) but none with a matching <id>.flac/<id>.wav" if stems
                 else "no <id>.npz files")
        raise AvstimError(f"{data_dir}: no manifest.json and {found}; pass --data a recording folder such as "
                          "../shared/data/grid_s1 (manifest.json, or <id>.flac + <id>.npz per utterance)")
    skipped = sorted(set(stems) - set(ids))
    if skipped:
        log.warning("%s: %d .npz file(s) without a matching <id>.flac/<id>.wav skipped (%s)", data_dir, len(skipped),
                    ", ".join(skipped[:5]) + (" ..." if len(skipped) > 5 else ""))
    log.info("%s: no manifest.json; the utterances are the %d <id>.npz files with a matching audio file "
             "(sorted by id)", data_dir, len(ids))
    return ids


def split_ids(ids, holdout: float = 0.2) -> tuple[list[str], list[str]]:
    """(train, test): ids sorted by sha1 hex digest, last ``holdout`` fraction = test."""
    order = sorted(ids, key=lambda i: hashlib.sha1(i.encode()).hexdigest())
    n_test = int(round(len(order) * holdout))
    return order[: len(order) - n_test], order[len(order) - n_test:]


@dataclass
class Utterance:
    id: str
    features: np.ndarray  # (T, 11)
    f0: np.ndarray  # (T,)
    markers: np.ndarray  # (T, M, 3), NaN on invalid
    head_pose: np.ndarray  # (T, 6), NaN on invalid
    valid: np.ndarray  # (T,) bool
    mel: np.ndarray | None = None  # (T, 160) log mel energies
    word_labels: tuple[str, ...] = ()  # (N,) alignment labels (incl. 'sil'), if the recording has them
    word_times: np.ndarray | None = None  # (N, 2) start, end (s)
    audio_path: str = ""  # the recording's audio file
    voice: tuple | None = None  # (formant ratio, pitch median Hz, pitch range) of a voice-changed copy

    def inputs(self, kind: str) -> np.ndarray:
        """Face-model inputs of ``kind`` (see :func:`estimation.face.face_inputs`)."""
        return face_inputs(kind, self.features, self.mel)

    @property
    def centred_markers(self) -> np.ndarray:
        """Markers (T, M, 3) minus the utterance's mean shape (every marker on its own)."""
        m = self.markers[self.valid]
        return self.markers - (m.mean(axis=0) if m.size else 0.0)

    def centred_to(self, mean: np.ndarray, inner=()) -> np.ndarray:
        """Markers (T, M, 3) re-centred on ``mean`` (M, 3): see :func:`centre_utterance`."""
        return centre_utterance(self.markers, self.valid, mean, inner)

    @property
    def centred_pose(self) -> np.ndarray:
        p = self.head_pose[self.valid]
        return self.head_pose - (p.mean(axis=0) if p.size else 0.0)

    @property
    def head_inputs(self) -> np.ndarray:
        return head_features(self.f0, self.features[:, -1])


@dataclass
class Dataset:
    utterances: list[Utterance]
    marker_names: tuple[str, ...]
    fps: float
    meta: dict = field(default_factory=dict)

    def subset(self, ids) -> "Dataset":
        keep = set(ids)
        return Dataset([u for u in self.utterances if u.id in keep], self.marker_names, self.fps, self.meta)


def speech_inputs(audio: np.ndarray, sr: float, times: np.ndarray):
    """(features (T, 11), log mel (T, 160), F0 (T,)) of mono ``audio`` at ``sr`` Hz for frame ``times`` (T,) s,
    with the shipped settings (:func:`feature_meta`)."""
    feats = acoustic_features(audio, sr, times, window_s=WINDOW_S, order=LPC_ORDER)
    mel = log_mel_features(audio, sr, times, **DEFAULT_MEL)
    f0 = extract_f0(audio, sr, times, fmin=F0_RANGE[0], fmax=F0_RANGE[1])
    return feats, mel, f0


def load_utterance(data_dir, uid: str) -> tuple[Utterance, tuple[str, ...], float]:
    """One recording: ``<uid>.npz`` (motion) + ``<uid>.flac`` (audio) of ``data_dir``.

    Frames whose markers or head pose hold NaN/inf are marked invalid (masked in
    training and scoring).  Raises :class:`AvstimError` for missing fields, arrays
    whose frame counts disagree, or audio much shorter than the motion (a voice-changed copy:
    :func:`voice_copy`).
    """
    data_dir = Path(data_dir)
    npz = data_dir / f"{uid}.npz"
    if not npz.is_file():
        raise AvstimError(f"{npz}: motion file of utterance {uid!r} is missing; restore it or drop the id from "
                          "the manifest")
    try:
        z = np.load(npz, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001
        raise AvstimError(f"{npz}: not a readable .npz ({exc.__class__.__name__}); "
                          "regenerate the motion file") from None
    with z:
        for key in ("markers", "head_pose", "fps", "marker_names"):
            if key not in z.files:
                raise AvstimError(f"{npz}: missing field '{key}'; the file must follow the grid_s1 layout")
        markers = z["markers"].astype(np.float64)
        pose = z["head_pose"].astype(np.float64)
        fps = float(z["fps"])
        names = tuple(str(n) for n in np.atleast_1d(z["marker_names"]).tolist())
        valid = z["valid"].astype(bool) if "valid" in z.files else None
        inner = z["inner_lips"].astype(np.float64) if "inner_lips" in z.files else None
        inner_names = (tuple(str(n) for n in np.atleast_1d(z["inner_lip_names"]).tolist())
                       if "inner_lip_names" in z.files else None)
        words = tuple(str(w) for w in np.atleast_1d(z["word_labels"]).tolist()) if "word_labels" in z.files else ()
        word_times = np.asarray(z["word_times"], np.float64).reshape(-1, 2) if "word_times" in z.files else None
    if markers.ndim != 3 or markers.shape[2] != 3 or markers.shape[1] != len(names):
        raise AvstimError(f"{npz}: field 'markers' has shape {markers.shape} for {len(names)} marker_names; "
                          "expected (T, M, 3) with M = len(marker_names)")
    T = markers.shape[0]
    if inner is not None:
        if inner_names is None:
            raise AvstimError(f"{npz}: field 'inner_lips' comes without 'inner_lip_names'; store the point names "
                              "(grid_s1 layout) or drop 'inner_lips'")
        if inner.shape != (T, len(inner_names), 3):
            raise AvstimError(f"{npz}: field 'inner_lips' has shape {inner.shape}; expected ({T}, "
                              f"{len(inner_names)}, 3) to match 'markers' and 'inner_lip_names'")
        markers = np.concatenate([markers, inner], axis=1)
        names = names + inner_names
    if word_times is not None and word_times.shape[0] != len(words):
        raise AvstimError(f"{npz}: field 'word_times' has {word_times.shape[0]} rows for {len(words)} "
                          "'word_labels'; store one (start, end) per label")
    if pose.shape != (T, 6):
        raise AvstimError(f"{npz}: field 'head_pose' has shape {pose.shape}; expected ({T}, 6) to match "
                          f"'markers' ({T} frames) - write one pose per marker frame")
    if valid is None:
        valid = np.ones(T, bool)
    if valid.shape != (T,):
        raise AvstimError(f"{npz}: field 'valid' has shape {valid.shape}; expected ({T},) to match 'markers'")
    if not (np.isfinite(fps) and fps > 0):
        raise AvstimError(f"{npz}: field 'fps' is {fps}; store the motion frame rate in Hz")
    finite = np.all(np.isfinite(markers.reshape(T, -1)), axis=1) & np.all(np.isfinite(pose), axis=1)
    if np.any(valid & ~finite):
        log.info("%s: %d frame(s) with NaN/inf markers or pose masked", npz, int(np.sum(valid & ~finite)))
    valid = valid & finite
    flac = data_dir / f"{uid}.flac"
    if not flac.is_file() and (data_dir / f"{uid}.wav").is_file():
        flac = data_dir / f"{uid}.wav"
    audio, sr = load_audio(flac, target_rate=SAMPLE_RATE)
    duration = audio.shape[0] / sr
    if duration < (T - 1) / fps:
        raise AvstimError(f"{flac}: audio is {duration:.3f} s but '{npz.name}' has {T} frames at {fps:g} fps "
                          f"({(T - 1) / fps:.3f} s); audio and motion must cover the same time - trim the motion "
                          "or supply the full recording")
    warn_clipping(audio, str(flac))
    feats, mel, f0 = speech_inputs(audio, sr, np.arange(T) / fps)
    return Utterance(uid, feats, f0, markers, pose, valid, mel, words, word_times, str(flac)), names, fps


def load_dataset(data_dir, ids=None, *, progress: bool = True, augment: int = 0, seed: int = 0) -> Dataset:
    """Features + targets for ``ids`` (default: all in the manifest).

    ``augment`` > 0 adds that many voice-changed copies of every utterance (:func:`voice_copies`, ids
    ``<id>~voice<k>``, after the originals); ``meta["augment"]`` then says how they were made."""
    from tqdm import tqdm

    ids = list_ids(data_dir) if ids is None else list(ids)
    utts, copies, names, fps = [], [], None, None
    for uid in tqdm(ids, desc="features" + (f" (+{augment} voices)" if augment else ""), unit="utt",
                    disable=not progress, leave=False):
        u, n, f = load_utterance(data_dir, uid)
        if names is None:
            names, fps = n, f
        elif n != names or f != fps:
            raise AvstimError(f"{Path(data_dir) / (uid + '.npz')}: marker layout/fps differs from the first "
                              "utterance; one folder must hold one speaker's layout")
        utts.append(u)
        if augment:
            copies.extend(voice_copies(u, augment, seed=seed, fps=f))
    meta = {"data_dir": str(data_dir)}
    if augment:
        from .voice import AUGMENT_FORMANT, AUGMENT_PITCH_HZ, AUGMENT_RANGE

        meta["augment"] = {"copies": int(augment), "seed": int(seed), "formant_ratio": list(AUGMENT_FORMANT),
                           "pitch_median_hz": list(AUGMENT_PITCH_HZ), "pitch_range": list(AUGMENT_RANGE),
                           "method": "Praat 'Change gender' (parselmouth), uniform in log ratio / log pitch"}
        log.info("%s: %d utterances + %d voice-changed copies", data_dir, len(utts), len(copies))
    return Dataset(utts + copies, names, fps, meta)


def voice_copy(u: Utterance, voice: tuple, *, fps: float = 25.0, suffix: str = "voice",
               audio: np.ndarray | None = None) -> tuple[Utterance, np.ndarray]:
    """Utterance ``u`` with its audio voice-changed to ``voice`` = (formant ratio, pitch median Hz (0: keep),
    pitch range) (:func:`estimation.voice.change_gender`, needs parselmouth): id ``<id>~<suffix>``, the
    features from the changed audio, the motion ``u``'s.  ``audio``: ``u``'s audio at :data:`SAMPLE_RATE`
    (default: read from ``u.audio_path``).  Returns (the copy, its audio)."""
    import dataclasses

    from .voice import change_gender

    if audio is None:
        audio = load_audio(u.audio_path, target_rate=SAMPLE_RATE)[0]
    y = change_gender(audio, SAMPLE_RATE, *voice)
    feats, mel, f0 = speech_inputs(y, SAMPLE_RATE, np.arange(u.markers.shape[0]) / fps)
    return dataclasses.replace(u, id=f"{u.id}~{suffix}", features=feats, mel=mel, f0=f0, voice=tuple(voice)), y


def voice_copies(u: Utterance, n: int, *, seed: int = 0, fps: float = 25.0) -> list[Utterance]:
    """``n`` :func:`voice_copy` s of utterance ``u`` (ids ``<id>~voice<k>``) to voices drawn by
    :func:`estimation.voice.random_voice` from a generator seeded by ``seed`` and the utterance id (the same
    copies on every run)."""
    import zlib

    from .voice import random_voice

    rng = np.random.default_rng([int(seed), zlib.crc32(u.id.encode())])
    audio = load_audio(u.audio_path, target_rate=SAMPLE_RATE)[0]
    return [voice_copy(u, random_voice(rng), fps=fps, suffix=f"voice{k}", audio=audio)[0] for k in range(int(n))]


def inner_indices(names) -> tuple[int, ...]:
    """Indices of the inner-lip points (names holding :data:`INNER_TAG`) in ``names``."""
    return tuple(i for i, n in enumerate(names) if INNER_TAG in str(n))


def centre_utterance(markers, valid, mean, inner=()) -> np.ndarray:
    """One utterance's markers (T, M, 3) with its between-session offset replaced by ``mean`` (M, 3).

    Every marker ``i`` not in ``inner`` becomes ``m_i - mean_u(m_i) + mean_i`` (its own utterance
    mean over the ``valid`` (T,) finite frames removed).  The inner-lip points ``inner`` move by
    one common vector, the shift of their centroid from ``mean``'s: ``m_i - (c_u - c)``, so
    their distances, the inner gap above all, stay the recording's own (per-point centring
    would replace each utterance's closed gap of ~0.3 mm by gap - its mean + the global mean,
    and the lips would no longer meet at /p b m/ or in silence).
    """
    m = np.asarray(markers, dtype=np.float64)
    mean = np.asarray(mean, dtype=np.float64)
    if m.ndim != 3 or mean.shape != m.shape[1:]:
        raise AvstimError(f"centre_utterance: markers {m.shape} and mean {mean.shape}; expected (T, M, 3), (M, 3)")
    ok = np.asarray(valid, bool) & np.all(np.isfinite(m.reshape(len(m), -1)), axis=1)
    if not ok.any():  # nothing to centre on (as before: the mean added to the raw markers)
        return m + mean
    um = m[ok].mean(axis=0)
    off = um - mean
    inner = list(inner)
    if inner:
        off[inner] = um[inner].mean(axis=0) - mean[inner].mean(axis=0)
    return m - off


def fit_pca(ds: Dataset, n_components: int = N_COMPONENTS) -> FacePCA:
    gmean = np.concatenate([u.markers[u.valid] for u in ds.utterances]).mean(axis=0)
    inner = inner_indices(ds.marker_names)
    cm = np.concatenate([centre_utterance(u.markers, u.valid, gmean, inner)[u.valid] for u in ds.utterances])
    return FacePCA(n_components=n_components).fit(cm)


LIP_MARKERS = ("ul_mid", "ll_mid")  # upper / lower lip, midline (GRID / OPTOTRAK layout)
REST_QUANTILE = 0.05


def rest_shape(markers, valid, marker_names, mean, *, lips=LIP_MARKERS, quantile: float = REST_QUANTILE):
    """The speaker's lips-closed posture (M, 3) in the PCA's frame, or None.

    markers : list of (T, M, 3) per utterance; valid : list of (T,) bool; mean : (M, 3) the
    PCA mean.  Each utterance is centred as for the PCA (its own mean removed, ``mean``
    added; the inner-lip points by one common shift, :func:`centre_utterance`); the frames
    whose lip aperture (distance of the two ``lips`` markers) lies in the lowest ``quantile``
    of all frames are averaged.  Retargeting measures marker offsets
    from this shape, so a closed mouth in the track maps to the face model's closed
    neutral (offsets from the mean face would leave the lips apart there)."""
    names = list(marker_names)
    if not all(n in names for n in lips):
        log.warning("no %s markers: the rest shape is the PCA mean (lips may not close on the face)", lips)
        return None
    a, b = names.index(lips[0]), names.index(lips[1])
    frames = []
    inner = inner_indices(names)
    for m, v in zip(markers, valid):
        m = np.asarray(m, dtype=np.float64)
        m = m[np.asarray(v, bool) & np.all(np.isfinite(m.reshape(len(m), -1)), axis=1)]
        if len(m):
            frames.append(centre_utterance(m, np.ones(len(m), bool), mean, inner))
    if not frames:
        return None
    allf = np.concatenate(frames)
    ap = np.linalg.norm(allf[:, a] - allf[:, b], axis=1)
    closed = allf[ap <= np.quantile(ap, quantile)]
    return closed.mean(axis=0)


def face_targets(ds: Dataset, pca: FacePCA) -> list[np.ndarray]:
    """Per utterance (T, K) PCs of the centred markers (+ PCA mean); NaN on invalid frames."""
    inner = inner_indices(ds.marker_names)
    return [pca.transform(centre_utterance(u.markers, u.valid, pca.mean_, inner)) for u in ds.utterances]


def closure_targets(ds: Dataset) -> list[np.ndarray]:
    """Per utterance (T, 1): 1 where the recording's inner lips are closed (midline gap <=
    :data:`estimation.analysis.CLOSED_MM`), 0 where apart, NaN on invalid frames."""
    out = []
    for u in ds.utterances:
        g = inner_gap_mm(u.markers, ds.marker_names)
        y = (g <= CLOSED_MM).astype(np.float64)
        y[~u.valid | ~np.isfinite(g)] = np.nan
        out.append(y[:, None])
    return out


def _closure_minima(gap: np.ndarray, closed_mm: float = CLOSED_MM) -> list[float]:
    """The smallest gap of each run of closed frames (gap <= ``closed_mm``) of one utterance (T,)."""
    closed = np.isfinite(gap) & (gap <= closed_mm)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], closed.astype(np.int8), [0]])))
    return [float(gap[s:e].min()) for s, e in zip(edges[::2], edges[1::2])]


def fit_closure(ds: Dataset, mean: np.ndarray, **params):
    """The closure head (:mod:`estimation.closure`) fitted on ``ds`` (which must hold inner lips):
    a :class:`estimation.mlp.ContextMLP` (``CLOSURE_PARAMS`` updated by ``params``) from the
    default face method's inputs to :func:`closure_targets`.  Its ``meta`` holds
    ``closed_gap_mm`` (the median over the training closures of each closure's smallest gap: the
    gap :func:`estimation.closure.close_lips` draws the lips to) and ``direction`` (M, 3), the
    closure mode of the markers centred on ``mean`` (M, 3) as for the PCA."""
    from .mlp import ContextMLP

    kind = FACE_INPUTS[DEFAULT_FACE_METHOD]
    y = closure_targets(ds)
    est = ContextMLP(**{**CLOSURE_PARAMS, **params}).fit([u.inputs(kind) for u in ds.utterances], y)
    inner = inner_indices(ds.marker_names)
    centred = np.concatenate([centre_utterance(u.markers, u.valid, mean, inner)[u.valid] for u in ds.utterances])
    minima = [g for u in ds.utterances for g in _closure_minima(inner_gap_mm(np.where(u.valid[:, None, None],
                                                                                      u.markers, np.nan),
                                                                             ds.marker_names))]
    closed = np.concatenate([t[:, 0] for t in y])
    est.meta = {"inputs": kind, "closed_mm": CLOSED_MM,
                "closed_gap_mm": float(np.median(minima)) if minima else 0.0,
                "closed_share": float(np.nanmean(closed)),
                "direction": closure_direction(centred, ds.marker_names).tolist()}
    log.info("closure head: lips closed on %.1f %% of the training frames, median closure gap %.2f mm",
             100 * est.meta["closed_share"], est.meta["closed_gap_mm"])
    return est


def apply_closure(pcs: np.ndarray, closure, inputs: np.ndarray, pca, names, rest=None) -> np.ndarray:
    """Face PCs (T, K) -> track coefficients (T, K + 1) on :func:`estimation.closure.track_basis`:
    the closure mode's coefficient appended, closing the lips where the closure head ``closure``
    (inputs (T, F)) says the talker's are closed (:func:`estimation.closure.close_lips`) and on
    the frames of ``rest`` (T,) bool (:func:`estimation.closure.rest_mask`: the pauses)."""
    prob = closure.predict(inputs)[:, 0]
    if rest is not None:
        prob = np.where(np.asarray(rest, bool), 1.0, prob)
    dy = close_lips(pca.inverse_transform(pcs), prob, names, direction=np.asarray(closure.meta["direction"]),
                    closed_gap_mm=float(closure.meta["closed_gap_mm"]))
    return np.hstack([pcs, dy[:, None]])


def train_models(ds: Dataset, *, face_methods=FACE_METHODS, head_methods=HEAD_METHODS,
                 progress: bool = False, closure: bool = True, augment_face: bool = True) -> dict:
    """Fit the PCA, every face method and every head method on ``ds``; with ``closure`` and
    inner lips in the recordings also the closure head (``models["closure"]``).

    The head methods train on every utterance of ``ds``, its voice-changed copies
    (:func:`load_dataset` with ``augment``) included; the PCA, the closure head and the face methods
    on the original recordings, except, with ``augment_face``, the networks (:data:`AUGMENTED_FACE_METHODS`):
    they train on the copies too and are then fine-tuned on the originals
    (:func:`estimation.finetune.fine_tune` with :data:`OWN_VOICE_TUNING`).  Measured on the grid_s1 held-out
    split (``benchmarks/voice_robustness.py``): the copies alone lift r_T under the issue's four Praat voices
    from 0.780-0.868 to 0.859-0.869 but lower the talker's own /b/-/g/ contrast from 0.80x to 0.68x of the
    measured one (bilabial closures 95.5 -> 91.4 % with the closure head on them too); the fine-tuning on
    the own voice brings the contrast back to 0.80x and keeps 0.853-0.872 under the four voices."""
    from tqdm import tqdm

    head_ds, aug_ds = ds, ds
    ds = Dataset([u for u in ds.utterances if u.voice is None], ds.marker_names, ds.fps, ds.meta)
    pca = fit_pca(ds)
    y = face_targets(ds, pca)
    models = {"pca": pca, "face": {}, "head": {}}
    H = [u.head_inputs for u in head_ds.utterances]
    P = [u.centred_pose for u in head_ds.utterances]
    jobs = [("face", m) for m in face_methods] + [("head", m) for m in head_methods]
    if closure and face_methods and has_inner_lips(ds.marker_names):
        jobs.append(("closure", CLOSURE_METHOD))
    bar = tqdm(jobs, desc="train", unit="model", disable=not progress, leave=False)
    for part, m in bar:
        bar.set_postfix_str(f"{part} {m}")
        log.info("training %s method %s on %d utterances", part, m, len(H if part == "head" else y))
        if part == "closure":
            models["closure"] = fit_closure(ds, pca.mean_)
        elif part == "face" and augment_face and m in AUGMENTED_FACE_METHODS and len(aug_ds.utterances) > len(y):
            models["face"][m] = _augmented_face(m, aug_ds, ds, pca)
        elif part == "face":
            X = [u.inputs(FACE_INPUTS[m]) for u in ds.utterances]
            models["face"][m] = make_face_estimator(m).fit(X, y)
        else:
            models["head"][m] = make_head_estimator(m, fps=ds.fps).fit(H, P)
    return models


AUGMENT_COPIES = 3  # voice-changed copies of every training utterance (estimate train --augment)
AUGMENTED_FACE_METHODS = ("context-mlp",)  # the face methods trained on the voice copies (train_models)
#: the own-voice fine-tuning after the voice copies (estimation.finetune.fine_tune's arguments)
OWN_VOICE_TUNING = {"max_epochs": 16, "pull": 1e-2, "learning_rate": 3e-4, "val_fraction": 0.1, "patience": 4}


def _augmented_face(method: str, aug_ds: Dataset, own_ds: Dataset, pca: FacePCA):
    """Face method ``method`` trained on ``aug_ds`` (recordings + voice copies), then fine-tuned on the
    recordings ``own_ds`` (:data:`OWN_VOICE_TUNING`)."""
    from .finetune import fine_tune

    kind = FACE_INPUTS[method]
    est = make_face_estimator(method).fit([u.inputs(kind) for u in aug_ds.utterances], face_targets(aug_ds, pca))
    tuned = fine_tune(est, [u.inputs(kind) for u in own_ds.utterances], face_targets(own_ds, pca),
                      **OWN_VOICE_TUNING)
    tuned.own_voice_epochs_ = tuned.adapt_epochs_
    log.info("face %s: trained on %d utterances with voice copies, fine-tuned on the %d recordings (epochs %s)",
             method, len(aug_ds.utterances), len(own_ds.utterances), tuned.adapt_epochs_)
    return tuned


def default_augment() -> int:
    """:data:`AUGMENT_COPIES` where parselmouth is installed, else 0 with a warning saying how to get it."""
    try:
        import parselmouth  # noqa: F401
    except ImportError:
        log.warning("parselmouth is not installed: training without voice augmentation (the models will hold up "
                    "less well for other voices); pip install 'avstim[voice]' to train the shipped models")
        return 0
    return AUGMENT_COPIES


def train_all(data_dir, out_dir, *, holdout: float = 0.0, face_methods=FACE_METHODS,
              head_methods=HEAD_METHODS, progress: bool = True, augment: int | None = None,
              seed: int = 0, augment_face: bool = True) -> dict[str, Path]:
    """Train every shipped model on ``data_dir`` and write them to ``out_dir``.

    ``holdout`` > 0 leaves out the last fraction of the sha1-sorted ids (see
    :func:`split_ids`); the default 0 trains on all utterances.  ``augment`` voice-changed copies
    of every training utterance are added (:func:`load_dataset`; default :func:`default_augment`:
    :data:`AUGMENT_COPIES` with parselmouth installed): the head models and, with ``augment_face``, the
    default face network train on them (:func:`train_models`); the face PCA's ``meta["voice"]`` stores the
    training talker's voice (:func:`estimation.voice.training_profile`, with the augmentation's ranges
    where the face network trained on it) for the run-time report.
    Returns name -> path.
    """
    ids = list_ids(data_dir)
    train_ids, _ = split_ids(ids, holdout)
    augment = default_augment() if augment is None else int(augment)
    ds = load_dataset(data_dir, train_ids, progress=progress, augment=augment, seed=seed)
    models = train_models(ds, face_methods=face_methods, head_methods=head_methods, progress=progress,
                          augment_face=augment_face)
    originals = [u for u in ds.utterances if u.voice is None]
    meta = {**feature_meta(), "fps": ds.fps, "n_utterances": len(originals),
            "marker_names": list(ds.marker_names), "data": Path(data_dir).name, "holdout": holdout}
    face_aug = ds.meta.get("augment") if augment_face and set(AUGMENTED_FACE_METHODS) & set(models["face"]) else None
    out = {}
    if face_methods:  # the PCA and closure head belong to the face models
        lips = INNER_GAP_MARKERS if has_inner_lips(ds.marker_names) else LIP_MARKERS
        rest = rest_shape([u.markers for u in ds.utterances], [u.valid for u in ds.utterances], ds.marker_names,
                          models["pca"].mean_, lips=lips)
        pca_meta = {**meta, "augment": face_aug, "voice": _voice_profile(originals, face_aug)}
        if rest is not None:
            pca_meta["rest_markers"] = rest.tolist()
            pca_meta["rest_rule"] = f"mean of the frames with the lowest {REST_QUANTILE:.0%} lip aperture {lips}"
        out["pca"] = save_model(models["pca"], pca_path(out_dir), meta=pca_meta)
        if "closure" in models:
            out["face_closure"] = save_model(models["closure"], closure_model_path(out_dir),
                                             meta={**meta, **models["closure"].meta, "method": CLOSURE_METHOD})
        else:
            stale = closure_model_path(out_dir)
            if stale.is_file():  # a closure head from another PCA must not be paired with this one
                stale.unlink()
                log.warning("%s: removed (no inner lips in %s, so no closure head was trained)", stale, data_dir)
    for m, est in models["face"].items():
        aug_m = ({**face_aug, "own_voice_tuning": {**OWN_VOICE_TUNING, "best_epochs": est.own_voice_epochs_}}
                 if face_aug and hasattr(est, "own_voice_epochs_") else None)
        out[f"face_{m}"] = save_model(est, face_model_path(m, out_dir),
                                      meta={**meta, "augment": aug_m, "method": m, "inputs": FACE_INPUTS[m]})
    for m, est in models["head"].items():
        out[f"head_{m}"] = save_model(est, head_model_path(m, out_dir),
                                      meta={**meta, "augment": ds.meta.get("augment"), "method": m})
    return out


def _voice_profile(utts: list[Utterance], augment: dict | None) -> dict:
    """:func:`estimation.voice.training_profile` of the original (not voice-changed) training utterances."""
    from .voice import ltas, training_profile

    spectra = [ltas(load_audio(u.audio_path, target_rate=SAMPLE_RATE)[0], SAMPLE_RATE) for u in utts if u.audio_path]
    return training_profile(spectra, [u.f0 for u in utts], augment)


def _pooled_r(pairs) -> float:
    """Pearson r of concatenated (measured, predicted) arrays, each already centred."""
    a = np.concatenate([p[0].ravel() for p in pairs])
    b = np.concatenate([p[1].ravel() for p in pairs])
    den = np.sqrt(np.sum(a * a) * np.sum(b * b))
    return float(np.sum(a * b) / den) if den > 0 else float("nan")


def _centre(x: np.ndarray) -> np.ndarray:
    return x - x.mean(axis=0)


def predictions(u: Utterance, models: dict, names=None, *, seed: int = 0, fps: float = 25.0) -> dict:
    """Per-method predictions for one utterance: ``{"face": {m: (T, K)}, "head": {m: (T, 6)},
    "head_sampled": {m: (T, 6)}}`` (``head``: the least-squares estimate; ``head_sampled``: the
    motion restored to the talker's amplitude with ``seed``, what tracks carry); with a closure
    head in ``models`` (and the PCA's marker ``names``) the face PCs are those with the lips
    closed (:func:`apply_closure`, as :func:`estimation.pipeline.estimate_track` gives them) and
    ``"face_without_closure"`` holds the face methods' own."""
    face = {m: est.predict(u.inputs(FACE_INPUTS[m])) for m, est in models["face"].items()}
    out = {"face": face, "head": {m: est.predict(u.head_inputs) for m, est in models["head"].items()},
           "head_sampled": {m: est.sample(u.head_inputs, seed=seed) for m, est in models["head"].items()}}
    closure = models.get("closure")
    if closure is not None and names is not None and face:
        x = u.inputs(closure.meta.get("inputs", FACE_INPUTS[DEFAULT_FACE_METHOD]))
        out["face_without_closure"] = face
        rest = rest_mask(u.features[:, -1], fps)
        out["face"] = {m: apply_closure(p, closure, x, models["pca"], names, rest) for m, p in face.items()}
    return out


def _pca_names(pca, fallback) -> list[str]:
    names = [str(n) for n in getattr(pca, "meta", {}).get("marker_names", [])]
    return names if len(names) == pca.mean_.shape[0] else [str(n) for n in fallback]


def _median_range(seqs) -> list[float]:
    """Median over utterances of each column's range (max - min); seqs: list of (T_v, K)."""
    return np.median(np.stack([np.ptp(s, axis=0) for s in seqs]), axis=0).tolist() if seqs else []


def score_models(ds: Dataset, models: dict, *, plot_dir=None, n_plots: int = 3) -> dict:
    """Scores of fitted ``models`` (``{"pca", "face": {m: est}, "head": {m: est}}``, optionally
    ``"closure"``) on ``ds``.

    Returns ``{"default", "n_utterances", "methods": {m: {"r_T", "r_T_markers", "r_regions",
    "r_pc", "lips", "lips_without_closure"}}, "lips": {"measured", "measured_pca"},
    "head_default", "head": {m: {"r_head", "r_head_sampled", "range_measured", "range_estimate",
    "range_sampled"}}, "f0_head_correlation": {...}}`` (``r_head``: of the least-squares estimate;
    ``r_head_sampled``: of the motion at the talker's amplitude (seed 0); ``range_*``: median
    per-utterance range (max - min over valid frames) of each pose component).  ``r_T`` pools
    every marker the recordings share with the PCA, ``r_T_markers`` leaves the inner-lip points
    out (comparable with models trained before them); ``lips`` are
    :func:`estimation.analysis.closure_scores` of the estimated inner gap (as the pipeline gives
    it), ``lips_without_closure`` the same before the closure head, ``lips.measured`` of the
    recording, ``lips.measured_pca`` of its projection on the PCA
    (:func:`estimation.closure.project_markers`, what ``motion = "measured"`` renders); the lips
    entries need recordings with inner lips and word alignments.  The recordings' markers may be
    a subset of the PCA's (matched by name).  With ``plot_dir``, figures of measured vs estimated
    components for the first ``n_plots`` utterances are written there (needs matplotlib).
    """
    pca = models["pca"]
    pnames = _pca_names(pca, ds.marker_names)
    ds = _on_pca_markers(ds, pnames)
    sc = _Scoring(ds, pca, pnames, models.get("closure"))
    pairs = _ScorePairs(list(models["face"]), list(models["head"]))
    plotted = 0
    for u, yt in zip(ds.utterances, _pc_targets(ds, pca, sc.sel, pnames)):
        if u.valid.sum() < 2:
            continue
        pred = predictions(u, models, pnames, fps=ds.fps)
        _score_utterance(pairs, sc, u, yt, pred)
        if plot_dir is not None and plotted < n_plots:
            from .plots import plot_utterance

            plot_utterance(plot_dir, u, yt, pred, fps=ds.fps)
            plotted += 1
    return _score_report(pairs, sc, ds)


def _on_pca_markers(ds: Dataset, pnames: list[str]) -> Dataset:
    """``ds`` with the recordings' markers the face PCA lacks left out (a warning), or an error where fewer
    than 3 remain."""
    names = ds.marker_names
    missing = [n for n in names if n not in pnames]
    if not missing:
        return ds
    keep = [i for i, n in enumerate(names) if n in pnames]
    if len(keep) < 3:
        raise AvstimError(f"{ds.meta.get('data_dir', 'data')}: recordings have markers {', '.join(missing[:4])} "
                          f"... that the face PCA ({len(pnames)} markers) lacks; evaluate on data with the models' "
                          "marker layout")
    log.warning("score_models: the models' PCA lacks %d of the recordings' markers (%s); scored on the other %d "
                "(models trained before the inner lips? retrain with 'avstim estimate train')", len(missing),
                ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else ""), len(keep))
    import dataclasses

    return Dataset([dataclasses.replace(u, markers=u.markers[:, keep]) for u in ds.utterances],
                   tuple(names[i] for i in keep), ds.fps, ds.meta)


def _pc_targets(ds: Dataset, pca, sel: list[int], pnames: list[str]) -> list[np.ndarray]:
    """Measured face PCs per utterance: :func:`face_targets`, or, where the recordings hold a subset of the
    PCA's markers (rows ``sel`` of ``pnames``), the least-squares PCs of their centred markers."""
    if len(sel) == len(pnames):
        return face_targets(ds, pca)
    names = ds.marker_names
    return [project_markers(pca, centre_utterance(u.markers, u.valid, pca.mean_[sel], inner_indices(names)), names)
            for u in ds.utterances]


class _Scoring:
    """What :func:`score_models` scores with: the recordings' markers (``names``) and their rows ``sel`` in
    the PCA's (``pnames``), the outer (not inner-lip) markers, the regions, whether the lips are scored, and
    the track basis (PCs -> markers, closure mode included)."""

    def __init__(self, ds: Dataset, pca, pnames: list[str], closure):
        self.names, self.pnames, self.fps, self.pca, self.closure = ds.marker_names, pnames, ds.fps, pca, closure
        self.sel = [pnames.index(n) for n in self.names]
        self.region_idx = region_indices(self.names)
        self.outer = [i for i, n in enumerate(self.names) if INNER_TAG not in n]
        self.lips = has_inner_lips(self.names) and all(u.word_times is not None for u in ds.utterances)
        self.K = pca.components_.shape[0]
        self.mean, self.basis = track_basis(pca, closure)

    def recon(self, c: np.ndarray) -> np.ndarray:
        """(T, K') PCs -> (T, M, 3) markers of the PCA."""
        return self.mean[None] + np.einsum("tk,kmc->tmc", c, self.basis[: c.shape[1]])


class _ScorePairs:
    """The (measured, estimated) arrays that :func:`score_models` pools over the utterances, per method (lips:
    the inner gap's :func:`estimation.analysis.closure_scores` entries)."""

    def __init__(self, face_methods: list[str], head_methods: list[str]):
        self.all = {m: [] for m in face_methods}
        self.outer = {m: [] for m in face_methods}
        self.raw = {m: [] for m in face_methods}
        self.regions = {m: {r: [] for r in REGIONS} for m in face_methods}
        self.pc = {m: [] for m in face_methods}
        self.head = {m: [] for m in head_methods}
        self.sampled = {m: [] for m in head_methods}
        self.lips = {m: [] for m in face_methods}
        self.lips_raw = {m: [] for m in face_methods}
        self.lips_meas, self.lips_proj = [], []


def _score_utterance(pairs: _ScorePairs, sc: _Scoring, u: Utterance, yt: np.ndarray, pred: dict) -> None:
    """Add one utterance's measured and estimated face, lips and head to ``pairs``."""
    v = u.valid
    cm = _centre(u.markers[v])
    lip_ctx = None
    if sc.lips:  # (envelope, valid, word labels, word times) of closure_scores' entries
        lip_ctx = (u.features[:, -1], v, u.word_labels, u.word_times)
        pairs.lips_meas.append((inner_gap_mm(u.markers, sc.names), *lip_ctx))
        proj = project_markers(sc.pca, u.markers, sc.names, sc.closure)
        pairs.lips_proj.append((inner_gap_mm(sc.recon(np.nan_to_num(proj)), sc.pnames), *lip_ctx))
    for m in pairs.all:
        rec = sc.recon(pred["face"][m])
        _score_face(pairs, sc, m, pred, rec, cm, yt, v)
        if lip_ctx is not None:
            _score_lips(pairs, sc, m, pred, rec, lip_ctx)
    for m in pairs.head:
        pairs.head[m].append((_centre(u.head_pose[v]), _centre(pred["head"][m][v])))
        pairs.sampled[m].append((_centre(u.head_pose[v]), _centre(pred["head_sampled"][m][v])))


def _score_face(pairs: _ScorePairs, sc: _Scoring, m: str, pred: dict, rec: np.ndarray, cm: np.ndarray,
                yt: np.ndarray, v: np.ndarray) -> None:
    """Face method ``m``'s markers (``rec``: all, outer, per region; before the closure head) and PCs against
    the measured ones of an utterance (``cm``: its centred valid markers, ``yt``: its PCs)."""
    pred_pc = pred["face"][m]
    cp = _centre(rec[:, sc.sel][v])
    pairs.all[m].append((cm, cp))
    pairs.outer[m].append((cm[:, sc.outer], cp[:, sc.outer]))
    for r, idx in sc.region_idx.items():
        if idx:
            pairs.regions[m][r].append((cm[:, idx], cp[:, idx]))
    pairs.pc[m].append((_centre(yt[v]), _centre(pred_pc[v, :sc.K])))
    if "face_without_closure" in pred:
        own = pred["face_without_closure"][m]
        pairs.raw[m].append((cm, _centre(sc.recon(own)[:, sc.sel][v])))


def _score_lips(pairs: _ScorePairs, sc: _Scoring, m: str, pred: dict, rec: np.ndarray, lip_ctx: tuple) -> None:
    """Face method ``m``'s estimated inner gap (``rec``: its markers), with and without the closure head, as
    closure_scores entries (``lip_ctx``: envelope, valid frames, word labels and times)."""
    own = pred.get("face_without_closure", pred["face"])[m]
    pairs.lips[m].append((inner_gap_mm(rec, sc.pnames), *lip_ctx))
    pairs.lips_raw[m].append((inner_gap_mm(sc.recon(own), sc.pnames), *lip_ctx))


def _pooled_r_columns(pairs, n: int) -> list[float]:
    """:func:`_pooled_r` of each of the ``n`` columns of (measured, estimated) ``pairs`` (NaN without pairs)."""
    return [_pooled_r([(a[:, k], b[:, k]) for a, b in pairs]) if pairs else float("nan") for k in range(n)]


def _score_report(pairs: _ScorePairs, sc: _Scoring, ds: Dataset) -> dict:
    """The dict :func:`score_models` returns, from the pooled ``pairs``."""
    out = {"default": DEFAULT_FACE_METHOD, "n_utterances": len(ds.utterances), "methods": {},
           "head_default": DEFAULT_HEAD_METHOD, "head": {}}
    if sc.lips:
        out["lips"] = {"measured": closure_scores(pairs.lips_meas, ds.fps),
                       "measured_pca": closure_scores(pairs.lips_proj, ds.fps)}
    for m in pairs.all:
        out["methods"][m] = {
            "r_T": _pooled_r(pairs.all[m]) if pairs.all[m] else float("nan"),
            "r_T_markers": _pooled_r(pairs.outer[m]) if pairs.outer[m] else float("nan"),
            "r_regions": {r: _pooled_r(p) if p else float("nan") for r, p in pairs.regions[m].items()},
            "r_pc": _pooled_r_columns(pairs.pc[m], sc.K),
        }
        if pairs.raw[m]:
            out["methods"][m]["r_T_without_closure"] = _pooled_r(pairs.raw[m])
        if sc.lips:
            out["methods"][m]["lips"] = closure_scores(pairs.lips[m], ds.fps)
            out["methods"][m]["lips_without_closure"] = closure_scores(pairs.lips_raw[m], ds.fps)
    for m in pairs.head:
        out["head"][m] = {"r_head": _pooled_r_columns(pairs.head[m], 6),
                          "r_head_sampled": _pooled_r_columns(pairs.sampled[m], 6),
                          "range_measured": _median_range([a for a, _ in pairs.head[m]]),
                          "range_estimate": _median_range([b for _, b in pairs.head[m]]),
                          "range_sampled": _median_range([b for _, b in pairs.sampled[m]])}
    corr = f0_head_correlation((u.f0, u.head_pose, u.valid) for u in ds.utterances)
    corr.pop("per_sentence")
    out["f0_head_correlation"] = corr
    return out


def load_models(models_dir=None, *, face_methods=FACE_METHODS, head_methods=HEAD_METHODS,
                closure: bool = True) -> dict:
    """Stored models from ``models_dir`` (default: the shipped ``estimation/models``), with the
    closure head (``"closure"``) where the set has one and ``closure`` is true."""
    d = Path(models_dir) if models_dir is not None else MODELS_DIR
    pca = load_model(pca_path(d))
    out = {"pca": pca,
           "face": {m: load_model(face_model_path(m, d)) for m in face_methods},
           "head": {m: load_model(head_model_path(m, d)) for m in head_methods}}
    closure = load_closure_model(models_dir=d, pca=pca) if closure else None
    if closure is not None:
        out["closure"] = closure
    return out


def evaluate(data_dir, *, models_dir=None, holdout: float | None = None, face_methods=FACE_METHODS,
             head_methods=HEAD_METHODS, plot_dir=None, n_plots: int = 3, progress: bool = True,
             test_split: float | None = None) -> dict:
    """Scores on a recording folder.

    Default (``holdout=None``): the stored models of ``models_dir`` (default: the
    shipped ones) are scored on *every* utterance of ``data_dir``; nothing is trained.
    With ``test_split`` in (0, 1) they are scored on the last ``test_split`` of the sha1-sorted
    ids only: the part that ``train_all(..., holdout=test_split)`` (``estimate train --holdout``)
    left out; a warning says so when the models' own ``holdout`` differs (they saw those ids).
    With ``holdout`` in (0, 1): train on the first ``1 - holdout`` of the sha1-sorted ids
    of ``data_dir`` and score on the rest (:func:`split_ids`).  Returns the dict of
    :func:`score_models` plus ``"split"`` (a sentence saying which data were scored).
    """
    ids = list_ids(data_dir)
    if holdout is None:
        models = load_models(models_dir, face_methods=face_methods, head_methods=head_methods)
        what = f"all {len(ids)} utterances"
        if test_split is not None:
            if not 0 < test_split < 1:
                raise AvstimError(f"evaluate: test_split={test_split} must be in (0, 1); pass e.g. --test-split 0.2")
            _, ids = split_ids(ids, test_split)
            trained = float(models["pca"].meta.get("holdout", 0.0) or 0.0)
            if abs(trained - test_split) > 1e-9:
                log.warning("evaluate: the models were trained with holdout %g, so the %d test ids of split %g were "
                            "%s in their training data", trained, len(ids), test_split,
                            "partly" if trained > 0 else "all")
            what = f"the last {len(ids)} sha1-sorted ids ({test_split:.0%}; models trained with holdout {trained:g})"
        ds = load_dataset(data_dir, ids, progress=progress)
        res = score_models(ds, models, plot_dir=plot_dir, n_plots=n_plots)
        res["split"] = (f"stored models from {Path(models_dir) if models_dir else MODELS_DIR} scored on {what} "
                        f"of {Path(data_dir).name}")
        return res
    if test_split is not None:
        raise AvstimError("evaluate: pass holdout (train and score) or test_split (score stored models), not both")
    if not 0 < holdout < 1:
        raise AvstimError(f"evaluate: holdout={holdout} must be in (0, 1); pass e.g. --holdout 0.2")
    train_ids, test_ids = split_ids(ids, holdout)
    ds = load_dataset(data_dir, progress=progress)
    models = train_models(ds.subset(train_ids), face_methods=face_methods, head_methods=head_methods,
                          progress=progress)
    res = score_models(ds.subset(test_ids), models, plot_dir=plot_dir, n_plots=n_plots)
    res["split"] = (f"ids sorted by sha1 hex; trained on first {len(train_ids)}, "
                    f"tested on last {len(test_ids)} ({holdout:.0%})")
    return res
