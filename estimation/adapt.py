"""Adaptation of the shipped face models to a new talker (``avstim estimate adapt``).

A few minutes of a lab's own talker (a recording folder as for ``estimate train``) fine-tune the
stored networks instead of training new ones from a handful of utterances:

* the face PCA stays the stored one: the new talker's markers, each utterance centred on the PCA
  mean as in training (:func:`estimation.train.face_targets`), are projected on it, so tracks keep
  the basis the renderer retargets;
* the default face method's network (:class:`estimation.mlp.ContextMLP`, every ensemble member)
  and, where the recordings have inner lips, the closure head continue Adam training from their
  stored weights with a pull towards them (L2 of ``W - W_stored``, ``pull``) instead of the weight
  decay towards zero, at ``learning_rate`` for at most ``max_epochs`` epochs;
* early stopping on the new talker's validation utterances (``val_fraction``, at least one; none
  with fewer than 4 utterances: then all epochs run) keeps the best epoch, the stored weights
  (epoch 0) included, so adapting never scores worse than the stored model on those utterances;
* the other methods, the head models and the input standardisation are kept; the set written to
  ``out_dir`` is complete (every stored model copied) and the adapted files record ``meta["adapted"]``.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

from render.errors import AvstimError

from .finetune import ADAPT_PARAMS, fine_tune

log = logging.getLogger(__name__)


def adapt_models(ds, models_dir=None, *, seed: int = 0, **params) -> dict:
    """Fine-tuned copies of the stored default face model (and closure head) on the dataset ``ds``
    (:class:`estimation.train.Dataset`, the new talker): ``{"face": {method: est}, "closure": est | None,
    "pca": the stored PCA}``.  ``params`` update :data:`ADAPT_PARAMS`."""
    from .analysis import has_inner_lips
    from .face import DEFAULT_FACE_METHOD, FACE_INPUTS
    from .models import load_closure_model, load_face_model, load_pca
    from .train import _on_pca_markers, _pca_names, closure_targets, face_targets

    cfg = {**ADAPT_PARAMS, **params}
    pca = load_pca(models_dir=models_dir)
    pnames = _pca_names(pca, ds.marker_names)
    missing = [n for n in pnames if n not in ds.marker_names]
    if missing:
        raise AvstimError(f"{ds.meta.get('data_dir', 'data')}: the recordings lack the models' markers "
                          f"{', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}; adapt needs the layout the "
                          "models were trained on (import with the marker map onto it)")
    ds = _on_pca_markers(ds, pnames)
    order = [ds.marker_names.index(n) for n in pnames]
    if order != list(range(len(order))):
        import dataclasses

        from .train import Dataset
        ds = Dataset([dataclasses.replace(u, markers=u.markers[:, order]) for u in ds.utterances], tuple(pnames),
                     ds.fps, ds.meta)
    method = DEFAULT_FACE_METHOD
    face = load_face_model(method, models_dir=models_dir)
    if not hasattr(face, "W0_"):
        raise AvstimError(f"adapt: the face method {method} is not a network; only context-mlp models fine-tune")
    kind = FACE_INPUTS[method]
    X = [u.inputs(kind) for u in ds.utterances]
    out = {"pca": pca, "face": {method: fine_tune(face, X, face_targets(ds, pca), seed=seed, **cfg)}, "closure": None}
    closer = load_closure_model(models_dir=models_dir, pca=pca)
    if closer is not None and has_inner_lips(ds.marker_names):
        ck = closer.meta.get("inputs", kind)
        out["closure"] = fine_tune(closer, [u.inputs(ck) for u in ds.utterances], closure_targets(ds), seed=seed,
                                   **cfg)
        out["closure"].meta = dict(closer.meta)
    return out


def adapt_all(data_dir, out_dir, *, models_dir=None, n_utterances: int | None = None, seed: int = 0,
              progress: bool = True, **params) -> dict[str, Path]:
    """``avstim estimate adapt``: the stored model set of ``models_dir`` (default the shipped one) copied to
    ``out_dir`` with the default face model (and closure head) fine-tuned on the first ``n_utterances``
    (default all) utterances of the recording folder ``data_dir``.  Returns name -> path of the adapted files."""
    from .models import MODELS_DIR, closure_model_path, face_model_path, save_model
    from .train import list_ids, load_dataset

    src = Path(models_dir) if models_dir is not None else MODELS_DIR
    out_dir = Path(out_dir)
    if out_dir.resolve() == src.resolve():
        raise AvstimError(f"--out {out_dir}: is the folder of the models being adapted; pass a new folder")
    ids = list_ids(data_dir)
    if n_utterances is not None:
        if n_utterances < 1:
            raise AvstimError(f"adapt: n_utterances={n_utterances}; pass a positive number (e.g. --n 25)")
        ids = ids[: int(n_utterances)]
    ds = load_dataset(data_dir, ids, progress=progress)
    adapted = adapt_models(ds, src, seed=seed, **params)
    out_dir.mkdir(parents=True, exist_ok=True)
    for f in sorted(src.glob("*.npz")):
        shutil.copyfile(f, out_dir / f".{f.name}.part")
        (out_dir / f".{f.name}.part").replace(out_dir / f.name)
    info = {"data": str(Path(data_dir).name), "n_utterances": len(ds.utterances), "from": str(src),
            "params": {**ADAPT_PARAMS, **params}}
    written = {}
    for m, est in adapted["face"].items():
        meta = {**est.meta, "adapted": {**info, "best_epochs": est.adapt_epochs_}}
        written[f"face_{m}"] = save_model(est, face_model_path(m, out_dir), meta=meta)
    if adapted["closure"] is not None:
        est = adapted["closure"]
        written["face_closure"] = save_model(est, closure_model_path(out_dir),
                                             meta={**est.meta, "adapted": {**info, "best_epochs": est.adapt_epochs_}})
    return written
