"""``avstim estimate ...`` subcommands.

``register(subparsers)`` adds ``estimate`` with:

* ``train --data DIR --out DIR [--holdout F]``: train and write every shipped model;
* ``evaluate --data DIR --json OUT [--models DIR] [--holdout F]``: held-out scores as JSON;
* ``run --audio X.wav --out track.npz [--fps F] [--face-method M] [--head-method M]``.

Handlers are ``(args) -> int`` stored as ``args.func``; user errors raise
:class:`AvstimError` (the main CLI prints it and exits 2).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
from pathlib import Path

from render.errors import AvstimError

log = logging.getLogger(__name__)


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix, dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _data_dir(p: str) -> Path:
    d = Path(p)
    if not d.is_dir():
        raise AvstimError(f"--data {p}: not a folder; pass a recording folder such as ../shared/data/grid_s1")
    return d


def cmd_train(args) -> int:
    from .train import train_all

    out = train_all(_data_dir(args.data), Path(args.out), holdout=args.holdout)
    for name, path in out.items():
        log.info("wrote %s: %s", name, path)
    print("\n".join(str(p) for p in out.values()))
    return 0


def cmd_evaluate(args) -> int:
    from .train import evaluate

    res = evaluate(_data_dir(args.data), models_dir=args.models, holdout=args.holdout)
    _atomic_write_text(Path(args.json), json.dumps(res, indent=2) + "\n")
    for m, r in res["methods"].items():
        print(f"{m}: r_T={r['r_T']:.3f}")
    for m, r in res["head"].items():
        print(f"head {m}: r_head={', '.join(f'{x:.2f}' for x in r['r_head'])}")
    return 0


def cmd_run(args) -> int:
    from .audio import load_audio
    from .pipeline import estimate_track

    audio, sr = load_audio(args.audio)
    track = estimate_track(audio, sr, fps=args.fps, face_method=args.face_method,
                           head_method=args.head_method, source=str(args.audio))
    out = Path(args.out)
    if out.suffix != ".npz":
        raise AvstimError(f"--out {out}: track files are .npz; pass a path ending in .npz")
    track.save(out)
    print(out)
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``estimate`` command (with ``train``, ``evaluate``, ``run``) to ``subparsers``."""
    from .face import FACE_METHODS
    from .head import HEAD_METHODS

    p = subparsers.add_parser("estimate", help="estimate face tracks from speech; train/evaluate the estimators")
    sub = p.add_subparsers(dest="estimate_command", metavar="{train,evaluate,run}")
    sub.required = True

    t = sub.add_parser("train", help="train every shipped model from a recording folder")
    t.add_argument("--data", required=True, help="recording folder (manifest.json, <id>.flac, <id>.npz)")
    t.add_argument("--out", required=True, help="output folder for the .npz models (e.g. estimation/models)")
    t.add_argument("--holdout", type=float, default=0.0,
                   help="fraction of sha1-sorted ids left out of training (default 0: all)")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="held-out correlation scores as JSON")
    e.add_argument("--data", required=True, help="recording folder")
    e.add_argument("--json", required=True, help="output JSON path")
    e.add_argument("--models", default=None,
                   help="score stored models from this folder on all utterances (default: train on a split)")
    e.add_argument("--holdout", type=float, default=0.2, help="test fraction of the sha1-sorted ids (default 0.2)")
    e.set_defaults(func=cmd_evaluate)

    r = sub.add_parser("run", help="estimate a face track from an audio file")
    r.add_argument("--audio", required=True, help="speech audio (wav/flac), any rate, mixed to mono")
    r.add_argument("--out", required=True, help="output track .npz")
    r.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    r.add_argument("--face-method", default=None, choices=FACE_METHODS, help="face estimator")
    r.add_argument("--head-method", default=None, choices=HEAD_METHODS, help="head estimator")
    r.set_defaults(func=cmd_run)
    return p


def main(argv=None) -> int:
    """Stand-alone entry (``python -m estimation.cli estimate ...``) until the main CLI exists."""
    import sys

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="avstim")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except AvstimError as exc:
        print(f"avstim: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
