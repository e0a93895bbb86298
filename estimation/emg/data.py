"""Recording folders with EMG (layout of ``../shared/data/grid_s1_emg``) -> training data.

Per utterance ``<id>.npz``: ``markers`` (T, M, 3) mm (NaN on invalid frames), ``valid``
(T,), ``fps``, ``marker_names`` (M,), ``emg`` (N, C), ``emg_rate``, ``emg_channels`` (C,);
``manifest.json`` lists ``utterances[].id`` (optional: without it every ``<id>.npz`` is an
utterance, no audio needed; :func:`estimation.train.list_ids`).  Frame ``i`` is at ``i / fps`` s, EMG sample
``k`` at ``k / emg_rate`` s on the same clock.

Face targets follow :mod:`estimation.train`: each utterance's mean marker shape (over
its valid frames) is removed and the folder's mean shape added back; the EMG models'
own 7-component :class:`estimation.pca.FacePCA` is fitted on those markers (the
shipped one on the 400 grid_s1_emg utterances) and stored with the EMG models.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.errors import AvstimError

from ..train import face_targets, fit_pca, list_ids, split_ids  # noqa: F401  (shared split rule and PCA convention)
from .preprocess import emg_features

log = logging.getLogger(__name__)



@dataclass
class EMGUtterance:
    id: str
    emg_env: np.ndarray  # (T, C) envelopes at the frame times
    markers: np.ndarray  # (T, M, 3) mm, NaN on invalid
    valid: np.ndarray  # (T,) bool
    extra: dict = field(default_factory=dict)  # preprocess_key(settings) -> (T, F') features of other settings

    def features(self, settings: dict | None = None) -> np.ndarray:
        """``emg_env``, or the features of other preprocessing ``settings`` loaded as ``extra``."""
        if settings is None:
            return self.emg_env
        key = preprocess_key(settings)
        if key not in self.extra:
            raise AvstimError(f"utterance {self.id}: EMG features for preprocessing {key} were not loaded; "
                              "pass those settings to load_emg_dataset(extra=...)")
        return self.extra[key]

    @property
    def centred_markers(self) -> np.ndarray:
        m = self.markers[self.valid]
        return self.markers - (m.mean(axis=0) if m.size else 0.0)


@dataclass
class EMGDataset:
    utterances: list[EMGUtterance]
    marker_names: tuple[str, ...]
    channels: tuple[str, ...]
    fps: float
    emg_rate: float

    def subset(self, ids) -> "EMGDataset":
        keep = set(ids)
        return EMGDataset([u for u in self.utterances if u.id in keep], self.marker_names, self.channels,
                          self.fps, self.emg_rate)

    @property
    def ids(self) -> list[str]:
        return [u.id for u in self.utterances]


def preprocess_key(settings: dict) -> str:
    """Canonical text of preprocessing settings (json, sorted keys, tuples as lists)."""
    return json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()}, sort_keys=True)


def load_emg_utterance(data_dir, uid: str, *, preprocess: dict | None = None, extra=()):
    """One utterance -> (EMGUtterance, marker_names, channels, fps, emg_rate).

    ``extra``: further preprocessing settings (dicts of ``emg_features`` keywords) whose
    features are stored in ``EMGUtterance.extra`` (see :meth:`EMGUtterance.features`).
    """
    npz = Path(data_dir) / f"{uid}.npz"
    if not npz.is_file():
        raise AvstimError(f"{npz}: file of utterance {uid!r} is missing; restore it or drop the id from the manifest")
    with np.load(npz, allow_pickle=False) as z:
        for key in ("markers", "fps", "marker_names", "emg", "emg_rate", "emg_channels"):
            if key not in z.files:
                raise AvstimError(f"{npz}: missing field '{key}'; the file must follow the grid_s1_emg layout")
        markers = z["markers"].astype(np.float64)
        fps = float(z["fps"])
        names = tuple(str(n) for n in z["marker_names"].tolist())
        valid = z["valid"].astype(bool) if "valid" in z.files else np.ones(markers.shape[0], bool)
        emg = z["emg"]
        rate = float(z["emg_rate"])
        channels = tuple(str(c) for c in z["emg_channels"].tolist())
    T = markers.shape[0]
    valid = valid & np.all(np.isfinite(markers.reshape(T, -1)), axis=1)
    env = emg_features(emg, rate, np.arange(T) / fps, channels=channels, where=str(npz), **(preprocess or {}))
    more = {preprocess_key(pp): emg_features(emg, rate, np.arange(T) / fps, channels=channels, where=str(npz), **pp)
            for pp in extra}
    return EMGUtterance(uid, env, markers, valid, more), names, channels, fps, rate


def load_emg_dataset(data_dir, ids=None, *, progress: bool = True, preprocess: dict | None = None,
                     extra=()) -> EMGDataset:
    """Envelopes + markers for ``ids`` (default: all in the manifest); ``extra``: see
    :func:`load_emg_utterance`."""
    from tqdm import tqdm

    ids = list_ids(data_dir, audio=False) if ids is None else list(ids)
    utts, first = [], None
    for uid in tqdm(ids, desc="emg", unit="utt", disable=not progress, leave=False):
        u, names, ch, fps, rate = load_emg_utterance(data_dir, uid, preprocess=preprocess, extra=extra)
        if first is None:
            first = (names, ch, fps, rate)
        elif (names, ch, fps) != first[:3]:
            raise AvstimError(f"{Path(data_dir) / (uid + '.npz')}: marker layout, EMG channels or fps differ from "
                              "the first utterance; one folder must hold one speaker's layout")
        utts.append(u)
    return EMGDataset(utts, first[0], first[1], first[2], first[3])


# The EMG face PCA and its targets follow the acoustic path's convention exactly
# (per-utterance-centred markers + the folder's mean shape): the same functions serve.
fit_emg_pca = fit_pca
pc_targets = face_targets
