"""Training and evaluation of the EMG -> face estimators on a recording folder.

Held-out split: :func:`estimation.train.split_ids` (ids sorted by their sha1 hex
digest, last 20 % = test).  ``train_all_emg`` writes two model sets: ``out_dir`` (all
utterances; used by ``avstim estimate run --emg``) and ``out_dir/split`` (first 80 %
only; used by ``evaluate_emg`` so that the scores are on utterances the models never
saw).

Scores per method and reset threshold (``none``, 2, 5, 15 mm; see
:mod:`estimation.emg.resets`), over the scored frames n >= 2 of every test utterance
(frames 0 and 1 are the measured start):

* ``r_pc``: Pearson r per face PC, pooled over frames, each utterance's mean removed;
* ``r_T``: the same over all markers x axes, estimated markers (PCA reconstruction of
  the estimated PCs) vs the measured markers;
* ``resets_per_s``: resets / total duration of the test utterances (T / fps each).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from render.errors import AvstimError

from ..train import list_ids, split_ids
from .data import EMGDataset, fit_emg_pca, load_emg_dataset, pc_targets, preprocess_key
from .methods import EMG_METHODS, METHOD_PREPROCESS, make_emg_estimator
from .storage import EMG_MODELS_DIR, emg_model_path, emg_pca_path, load_emg_set, save_emg_model

log = logging.getLogger(__name__)

THRESHOLDS = ("none", "2", "5", "15")
HOLDOUT = 0.2
#: preprocessing settings used for the shipped models (stored in their meta)
PREPROCESS = {"band": [20.0, 450.0], "mains": [50.0, 60.0], "envelope_hz": 20.0, "samples_per_frame": 2,
              "compress": "sqrt"}


def preprocess_settings(meta_pp: dict | None = None) -> dict:
    """Keyword arguments for :func:`emg_features` from stored settings (default :data:`PREPROCESS`)."""
    pp = dict(meta_pp or PREPROCESS)
    return {**pp, "band": tuple(pp["band"]), "mains": tuple(pp["mains"])}


def method_settings(method: str, est=None, base: dict | None = None) -> dict | None:
    """A method's own preprocessing settings, or None where it uses the set's (``base``).

    Loaded models (with ``.meta``) carry theirs in ``meta["preprocess"]``; unsaved ones
    follow :data:`estimation.emg.methods.METHOD_PREPROCESS`.
    """
    meta = getattr(est, "meta", None)
    if meta is None:
        return METHOD_PREPROCESS.get(method)
    pp = meta.get("preprocess")
    if pp is None or (base is not None and preprocess_key(pp) == preprocess_key(base)):
        return None
    return pp


def extra_settings(models: dict) -> list[dict]:
    """The distinct own preprocessing settings of the methods of a model set."""
    base = getattr(models["pca"], "meta", {}).get("preprocess")
    out = {}
    for m, est in models["methods"].items():
        pp = method_settings(m, est, base)
        if pp is not None:
            out[preprocess_key(pp)] = pp
    return list(out.values())


def train_emg_models(ds: EMGDataset, methods=EMG_METHODS) -> dict:
    """Fit the face PCA and every method on ``ds`` (loaded with the methods' own settings as ``extra``)."""
    pca = fit_emg_pca(ds)
    Y = pc_targets(ds, pca)
    out = {"pca": pca, "methods": {}}
    for m in methods:
        E = [u.features(METHOD_PREPROCESS.get(m)) for u in ds.utterances]
        log.info("training EMG method %s on %d utterances", m, len(E))
        t0 = time.perf_counter()
        out["methods"][m] = make_emg_estimator(m).fit(E, Y)
        log.info("trained EMG method %s in %.1f s", m, time.perf_counter() - t0)
    return out


def _meta(ds: EMGDataset, data_dir, holdout: float) -> dict:
    return {"preprocess": PREPROCESS, "channels": list(ds.channels), "fps": ds.fps, "emg_rate": ds.emg_rate,
            "marker_names": list(ds.marker_names), "data": Path(data_dir).name, "holdout": holdout,
            "n_utterances": len(ds.utterances), "train_ids": sorted(ds.ids)}


def _write_set(models: dict, out_dir, meta: dict) -> dict:
    out = {"pca": save_emg_model(models["pca"], emg_pca_path(out_dir), meta=meta)}
    for m, est in models["methods"].items():
        own = {"preprocess": METHOD_PREPROCESS[m]} if m in METHOD_PREPROCESS else {}
        out[m] = save_emg_model(est, emg_model_path(m, out_dir), meta={**meta, "method": m, **own})
    return out


def train_all_emg(data_dir, out_dir=None, *, methods=EMG_METHODS, progress: bool = True) -> dict[str, Path]:
    """Train the shipped EMG model sets on ``data_dir`` (layout of grid_s1_emg).

    Writes ``out_dir`` (default ``estimation/emg/models``; all utterances) and
    ``out_dir/split`` (first 80 % of the sha1-sorted ids).  Returns name -> path.
    """
    out_dir = Path(out_dir or EMG_MODELS_DIR)
    ids = list_ids(data_dir, audio=False)
    ds = load_emg_dataset(data_dir, ids, progress=progress, preprocess=preprocess_settings(PREPROCESS),
                          extra=[METHOD_PREPROCESS[m] for m in methods if m in METHOD_PREPROCESS])
    train_ids, _ = split_ids(ids, HOLDOUT)
    paths = {}
    for sub, part, hold in (("split", ds.subset(train_ids), HOLDOUT), (None, ds, 0.0)):
        models = train_emg_models(part, methods)
        d = out_dir / sub if sub else out_dir
        for name, p in _write_set(models, d, _meta(part, data_dir, hold)).items():
            paths[f"{sub}/{name}" if sub else name] = p
    return paths


def _pooled_r(a_list, b_list) -> float:
    a = np.concatenate([x.ravel() for x in a_list])
    b = np.concatenate([x.ravel() for x in b_list])
    den = np.sqrt(np.sum(a * a) * np.sum(b * b))
    return float(np.sum(a * b) / den) if den > 0 else float("nan")


def _centre(x):
    return x - x.mean(axis=0)


def simulate_utterance(est, pca, E, Y, threshold):
    """Closed-loop run on one utterance from its measured frames 0, 1 -> (yhat (T, K), resets)."""
    thr = None if threshold in (None, "none") else float(threshold)
    return est.simulate(E, Y[:2], measured=Y, threshold_mm=thr, basis=pca.components_)


def score_emg(ds: EMGDataset, models: dict, thresholds=THRESHOLDS, *, keep_runs=()) -> dict:
    """Scores (module docstring) of fitted ``models`` on every utterance of ``ds``.

    Utterances whose frames 0 and 1 are not both measured are skipped (no start).
    ``keep_runs``: utterance ids whose runs are returned under ``"runs"`` (for plots).
    """
    pca = models["pca"]
    Y = pc_targets(ds, pca)
    K = pca.components_.shape[0]
    out = {"methods": {}}
    runs = {}
    used = [(u, y) for u, y in zip(ds.utterances, Y) if u.valid[:2].all() and u.valid[2:].sum() >= 2]
    if not used:
        raise AvstimError("score_emg: no utterance with measured frames 0 and 1 and >= 2 later frames to score")
    dur = sum(u.valid.size / ds.fps for u, _ in used)
    base = getattr(pca, "meta", {}).get("preprocess")
    for m, est in models["methods"].items():
        res = {}
        pp = method_settings(m, est, base)
        for thr in thresholds:
            pa, pb, ma, mb, n_res = [], [], [], [], 0
            for u, y in used:
                yh, rs = simulate_utterance(est, pca, u.features(pp), y, thr)
                v = u.valid.copy()
                v[:2] = False
                n_res += rs.size
                pa.append(_centre(y[v]))
                pb.append(_centre(yh[v]))
                ma.append(_centre(u.markers[v]))
                mb.append(_centre(pca.inverse_transform(yh[v])))
                if u.id in keep_runs:
                    runs.setdefault(u.id, {})[(m, str(thr))] = (y, yh, rs)
            res[str(thr)] = {"r_pc": [_pooled_r([a[:, k] for a in pa], [b[:, k] for b in pb]) for k in range(K)],
                             "r_T": _pooled_r(ma, mb), "resets_per_s": n_res / dur}
        out["methods"][m] = {"thresholds": res}
    out["n_utterances"] = len(used)
    if keep_runs:
        out["runs"] = runs
    return out


def evaluate_emg(data_dir, *, models_dir=None, methods=EMG_METHODS, plots_dir=None, plot_ids=None,
                 progress: bool = True) -> dict:
    """Score stored EMG models (no training) on the utterances of ``data_dir`` they were not trained on.

    ``models_dir`` default: the shipped sets.  The all-data set is used if none of the
    folder's ids are among its training ids (e.g. a separate held-out folder);
    otherwise the ``split`` set, scored on the folder's ids outside its training ids
    (for grid_s1_emg: the last 20 % of the sha1-sorted ids).  Returns the JSON dict
    ``{"methods": {m: {"thresholds": {"none"|"2"|"5"|"15": {"r_pc", "r_T",
    "resets_per_s"}}}}, "split", "models", "n_utterances"}``.
    """
    ids = list_ids(data_dir, audio=False)
    base = Path(models_dir or EMG_MODELS_DIR)
    chosen = None
    for d in (base, base / "split"):
        if not emg_pca_path(d).is_file():
            continue
        s = load_emg_set(methods, d)
        trained = set(s["pca"].meta.get("train_ids", []))
        test = [i for i in ids if i not in trained]
        if test and (d == base / "split" or len(test) == len(ids)):
            chosen = (d, s, test, trained)
            break
    if chosen is None and not any(emg_pca_path(d).is_file() for d in (base, base / "split")):
        raise AvstimError(f"{base}: holds no EMG models ({emg_pca_path(base).name} missing there and in "
                          f"{base / 'split'}); pass --models a folder written by 'avstim estimate train-emg' or "
                          "leave it out for the shipped models")
    if chosen is None:
        raise AvstimError(f"{data_dir}: every utterance was used to train the EMG models in {base} (and "
                          f"{base / 'split'} is missing or covers them too); pass a folder with other utterances "
                          "or retrain the split set with 'avstim estimate train-emg'")
    d, models, test, trained = chosen
    pp = preprocess_settings(models["pca"].meta.get("preprocess"))
    _check_compatible(models, data_dir, test[0], pp)
    ds = load_emg_dataset(data_dir, test, progress=progress, preprocess=pp, extra=extra_settings(models))
    keep = tuple(plot_ids or test[:3]) if plots_dir else ()
    res = score_emg(ds, models, keep_runs=keep)
    res["split"] = (f"models in {d} (trained on {len(trained)} utterances); scored on the {len(test)} utterances "
                    f"of {Path(data_dir).name} not among them"
                    + (" (ids sorted by sha1 hex digest, last 20 %)" if d.name == "split" else ""))
    res["models"] = str(d)
    runs = res.pop("runs", {})
    if plots_dir:
        from .plots import plot_runs

        res["plots"] = [str(p) for p in plot_runs(runs, Path(plots_dir), fps=ds.fps)]
    return res


def _check_compatible(models, data_dir, uid, pp) -> None:
    """The folder's channels and fps must match the models'."""
    meta = models["pca"].meta
    npz = Path(data_dir) / f"{uid}.npz"
    if not npz.is_file():
        return
    with np.load(npz, allow_pickle=False) as z:
        ch = tuple(str(c) for c in z["emg_channels"].tolist()) if "emg_channels" in z.files else ()
        fps = float(z["fps"]) if "fps" in z.files else None
    want = tuple(meta.get("channels", ()))
    if ch != want:
        raise AvstimError(f"{npz}: field 'emg_channels' is {', '.join(ch) or 'missing'} ({len(ch)} channels); the EMG "
                          f"models need {len(want)}: {', '.join(want)}; record/rename those or retrain the models")
    if fps is not None and abs(fps - float(meta.get("fps", fps))) > 1e-9:
        raise AvstimError(f"{npz}: field 'fps' is {fps:g}; the EMG models were trained at {meta['fps']:g} fps; "
                          "retrain them on this folder")
