"""Storage of fitted estimators as small ``.npz`` files (no pickle).

Each file holds ``format`` (``"avstim-estimator/1"``), ``class`` (estimator class
name), ``params`` (json of ``get_params()``), ``meta`` (json: method name, feature
settings such as sample rate and window, training data summary) and one array per
learned attribute, keyed ``state__<name>``.

Shipped files (in ``estimation/models/``): ``face_pca.npz``, ``face_<method>.npz``
for each face method, ``face_closure.npz`` (the lip-closure head, :mod:`estimation.closure`;
only for PCAs that cover the inner lips), ``head_<method>.npz`` for each head method.  Retrain with
``avstim estimate train --data ../shared/data/grid_s1 --out estimation/models`` (with parselmouth
installed, ``pip install 'avstim[voice]'``, every utterance also trains in 3 voice-changed copies,
:func:`estimation.train.load_dataset`; ``meta["augment"]`` says how).  The face PCA's ``meta["voice"]``
holds the training talker's voice (:func:`estimation.voice.training_profile`), against which
``estimate run`` reports how far an input voice lies (a track's ``meta["voice"]``).
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

from render.atomic import load_npz, save_npz
from render.errors import AvstimError

MODEL_FORMAT = "avstim-estimator/1"
MODELS_DIR = Path(__file__).resolve().parent / "models"
RETRAIN_HINT = "retrain with 'avstim estimate train --data ../shared/data/grid_s1 --out estimation/models'"


def _classes() -> dict:
    from .context import ContextRidge, QuadContextRidge
    from .head import HeadContextMLP, HeadContextRidge, HeadLinear
    from .linear import LinearFaceEstimator
    from .mlp import ContextMLP
    from .nn import PaperNN
    from .pca import FacePCA

    return {c.__name__: c for c in (FacePCA, LinearFaceEstimator, ContextRidge, QuadContextRidge, HeadContextRidge,
                                    HeadLinear, PaperNN, ContextMLP, HeadContextMLP)}


def _jsonable(v):
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def save_model(estimator, path: str | os.PathLike, *, meta: dict | None = None,
               fmt: str = MODEL_FORMAT) -> Path:
    """Write a fitted estimator to ``path`` (.npz) atomically; ``fmt`` names the file family."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"state__{k}": np.asarray(v) for k, v in estimator.state().items()}
    arrays["format"] = np.array(fmt)
    arrays["class"] = np.array(type(estimator).__name__)
    arrays["params"] = np.array(json.dumps({k: _jsonable(v) for k, v in estimator.get_params().items()}))
    arrays["meta"] = np.array(json.dumps(_jsonable(meta or {})))
    return save_npz(path, arrays, compressed=True)


def load_model(path: str | os.PathLike, *, fmt: str = MODEL_FORMAT, classes: dict | None = None,
               what: str = "model file", hint: str = RETRAIN_HINT):
    """Read an estimator written by :func:`save_model` with format ``fmt``, instantiating one of
    ``classes`` (name -> class; default: the acoustic estimators); ``.meta`` is set."""
    path = Path(path)
    data = load_npz(path, what=what, fix=hint)
    if str(data.get("format", "")) != fmt:
        raise AvstimError(f"{path}: field 'format' is {str(data.get('format', 'missing'))!r}, "
                          f"expected {fmt!r}; {hint}")
    cls_name = str(data["class"])
    classes = _classes() if classes is None else classes
    if cls_name not in classes:
        raise AvstimError(f"{path}: field 'class' names unknown estimator {cls_name!r}; {hint}")
    params = json.loads(str(data["params"]))
    params = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}
    est = classes[cls_name](**params)
    est.set_state({k[len("state__"):]: v for k, v in data.items() if k.startswith("state__")})
    est.meta = json.loads(str(data["meta"]))
    return est


def pca_rest(pca):
    """(M, 3) the lips-closed rest shape stored with a face PCA (``meta['rest_markers']``,
    :func:`estimation.train.rest_shape`), or None for models trained without one."""
    rest = getattr(pca, "meta", {}).get("rest_markers")
    return None if rest is None else np.asarray(rest, dtype=np.float64)


def face_model_path(method: str, models_dir=None) -> Path:
    return Path(models_dir or MODELS_DIR) / f"face_{method}.npz"


def closure_model_path(models_dir=None) -> Path:
    return Path(models_dir or MODELS_DIR) / "face_closure.npz"


def load_closure_model(*, models_dir=None, pca=None):
    """The lip-closure head (:mod:`estimation.closure`) of a model set, or None when the set has
    none (models trained before the inner lips, or on recordings without them).  With ``pca``,
    a head whose ``marker_names`` differ from the PCA's is refused (retrain both together)."""
    path = closure_model_path(models_dir)
    if not path.is_file():
        return None
    est = _load(path)
    if pca is not None and list(est.meta.get("marker_names", [])) != list(pca.meta.get("marker_names", [])):
        raise AvstimError(f"{path}: the closure head was trained with another marker layout than "
                          f"{pca_path(models_dir)}; {RETRAIN_HINT}")
    return est


def head_model_path(method: str, models_dir=None) -> Path:
    return Path(models_dir or MODELS_DIR) / f"head_{method}.npz"


def pca_path(models_dir=None) -> Path:
    return Path(models_dir or MODELS_DIR) / "face_pca.npz"


@functools.lru_cache(maxsize=16)
def _cached(path: str, mtime: float):
    return load_model(path)


def _load(path: Path):
    if not path.is_file():
        raise AvstimError(f"{path}: model file not found; {RETRAIN_HINT}")
    return _cached(str(path), path.stat().st_mtime)


def load_face_model(method: str | None = None, *, models_dir=None):
    """Fitted face estimator (features (T, 11) -> PCs (T, K)) for ``method``."""
    from .face import DEFAULT_FACE_METHOD, check_method

    method = check_method(method or DEFAULT_FACE_METHOD)
    return _load(face_model_path(method, models_dir))


def load_head_model(method: str | None = None, *, models_dir=None):
    """Fitted head estimator (head features (T, 3) -> pose (T, 6)) for ``method``."""
    from .head import DEFAULT_HEAD_METHOD, check_head_method

    method = check_head_method(method or DEFAULT_HEAD_METHOD)
    return _load(head_model_path(method, models_dir))


def load_pca(*, models_dir=None):
    """The face PCA (mean (M, 3), components (K, M, 3)) the face models predict."""
    return _load(pca_path(models_dir))
