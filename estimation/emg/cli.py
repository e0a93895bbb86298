"""``avstim estimate`` subcommands of the EMG path (wired in by :mod:`estimation.cli`).

``add_commands(estimate_subparsers)`` adds

* ``evaluate-emg --data DIR --json OUT [--models DIR] [--plots DIR] [--methods M ...]``:
  score the stored EMG models (no training) on the utterances of DIR they were not
  trained on (see :func:`estimation.emg.train.evaluate_emg`);
* ``train-emg --data DIR [--out DIR]``: retrain the EMG model sets
  (:func:`estimation.emg.train.train_all_emg`, also called by ``estimate train``);
* ``run-emg --emg FILE --out track.npz [--fps F] [--method M]``: stand-in for
  ``estimate run --emg`` (:func:`estimation.emg.pipeline.track_from_emg`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from render.atomic import check_output_file
from render.atomic import write_text as _atomic_write_text
from render.errors import AvstimError

from ..cliargs import fps_arg, positive_fps
from .methods import DEFAULT_EMG_METHOD, EMG_METHODS
from .pipeline import track_from_emg  # noqa: F401  (public: used by 'estimate run --emg')
from .train import train_all_emg  # noqa: F401  (public: used by 'estimate train')

log = logging.getLogger(__name__)


def _data_dir(p: str) -> Path:
    d = Path(p)
    if not d.is_dir():
        raise AvstimError(f"--data {p}: not a folder; pass a recording folder such as ../shared/data/grid_s1_emg")
    return d


def cmd_evaluate_emg(args) -> int:
    from .train import evaluate_emg

    if args.plots:
        from .plots import require_matplotlib

        require_matplotlib()
    json_out = check_output_file(args.json, "--json", example="ev.json")  # before the evaluation
    res = evaluate_emg(_data_dir(args.data), models_dir=args.models, methods=tuple(args.methods),
                       plots_dir=args.plots)
    _atomic_write_text(json_out, json.dumps(res, indent=2) + "\n")
    for m, r in res["methods"].items():
        e = r["thresholds"]["5"]
        print(f"{m}: at 5 mm mean r_pc={sum(e['r_pc']) / len(e['r_pc']):.3f} r_T={e['r_T']:.3f} "
              f"resets/s={e['resets_per_s']:.2f}")
    return 0


def cmd_train_emg(args) -> int:
    out = train_all_emg(_data_dir(args.data), args.out)
    print("\n".join(str(p) for p in out.values()))
    return 0


def cmd_run_emg(args) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise AvstimError(f"--out {out}: track files are .npz; pass a path ending in .npz")
    check_output_file(out, "--out", example="track.npz")
    track = track_from_emg(args.emg, fps=positive_fps(args.fps, "--fps"), method=args.method)
    track.save(out)
    print(out)
    return 0


def add_commands(estimate_subparsers) -> None:
    """Add ``evaluate-emg``, ``train-emg`` and ``run-emg`` to the ``estimate`` subparsers."""
    e = estimate_subparsers.add_parser("evaluate-emg", help="held-out scores of the shipped EMG models as JSON")
    e.add_argument("--data", required=True, help="recording folder with EMG (layout of grid_s1_emg)")
    e.add_argument("--json", required=True, help="output JSON path")
    e.add_argument("--models", default=None, help="EMG model folder (default: the shipped ones)")
    e.add_argument("--plots", default=None, help="folder for Fig. 2-style PNGs (needs matplotlib)")
    e.add_argument("--methods", nargs="+", default=list(EMG_METHODS), choices=EMG_METHODS, help="methods to score")
    e.set_defaults(func=cmd_evaluate_emg)

    t = estimate_subparsers.add_parser("train-emg", help="retrain the EMG model sets")
    t.add_argument("--data", required=True, help="recording folder with EMG (layout of grid_s1_emg)")
    t.add_argument("--out", default=None, help="output folder (default: estimation/emg/models)")
    t.set_defaults(func=cmd_train_emg)

    r = estimate_subparsers.add_parser("run-emg", help="estimate a face track from an EMG recording")
    r.add_argument("--emg", required=True, help="EMG recording (.npz, .edf, .bdf, .c3d)")
    r.add_argument("--out", required=True, help="output track .npz")
    r.add_argument("--fps", type=fps_arg, default=None, help="frame rate (default: the file's, else 25)")
    r.add_argument("--method", default=DEFAULT_EMG_METHOD, choices=EMG_METHODS, help="EMG estimator")
    r.set_defaults(func=cmd_run_emg)
