"""Face estimators: acoustic features (T, 11) -> face PCs (T, K).

``make_face_estimator(method, **kw)`` builds an unfitted estimator by name:

* ``"linear"``: the paper's linear LSP -> PC map (:class:`estimation.linear.LinearFaceEstimator`);
* ``"context-ridge"`` (default): ridge on LSP + log RMS over +-5 frames
  (:class:`estimation.context.ContextRidge`);
* ``"context-ridge-quad"``: the same with the squared standardised features added and
  +-12 frames of context (:class:`estimation.context.QuadContextRidge`);
* ``"paper-nn"``: the paper's nonlinear estimator, one net per PC with 10 sigmoid
  hidden units (:class:`estimation.nn.PaperNN`).
"""

from __future__ import annotations

from render.errors import AvstimError

DEFAULT_FACE_METHOD = "context-ridge-quad"


def _registry() -> dict:
    from .context import ContextRidge, QuadContextRidge
    from .linear import LinearFaceEstimator
    from .nn import PaperNN

    return {"linear": LinearFaceEstimator, "context-ridge": ContextRidge,
            "context-ridge-quad": QuadContextRidge, "paper-nn": PaperNN}


FACE_METHODS = ("linear", "context-ridge", "context-ridge-quad", "paper-nn")


def make_face_estimator(method: str | None = None, **kw):
    """Unfitted face estimator for ``method`` (default :data:`DEFAULT_FACE_METHOD`)."""
    method = DEFAULT_FACE_METHOD if method is None else method
    reg = _registry()
    if method not in reg:
        raise AvstimError(f"face method '{method}' is unknown; choose one of: {', '.join(reg)}")
    return reg[method](**kw)
