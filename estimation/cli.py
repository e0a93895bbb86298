"""``avstim estimate ...`` subcommands.

``register(subparsers)`` adds ``estimate`` with:

* ``train --data DIR --out DIR [--holdout F] [--only face|head] [--augment N] [--augment-face on|off]``: train
  and write every shipped model (the head models and the default face network also on N voice-changed copies
  of every utterance, default 3 where parselmouth is installed);
* ``adapt --data DIR --out DIR [--models DIR] [--n N]``: the stored models with the default face model
  fine-tuned on a new talker's recordings (:mod:`estimation.adapt`);
* ``evaluate --data DIR --json OUT [--plots DIR] [--models DIR] [--holdout F | --test-split F]``: scores of
  the shipped (or ``--models``) models on every utterance of DIR (``--test-split F``: on its
  sha1 test part only) as JSON, no training, with the inner-lip closure checks where the
  recordings have inner lips; ``--holdout F`` instead trains on the sha1 split of DIR and scores its test part;
* ``run --audio X.wav --out track.npz [--fps F] [--face-method M] [--head-method M]
  [--head-seed N] [--eyes speech|open|none] [--eye-seed N] [--scene S] [--rest pauses|off]``
  (the models run at their own rate, the track is resampled to ``--fps``: 25, 50, 30000/1001, ...);
  ``run --markers REC.npz --out track.npz [--fps F]``: a track from a GRID-style marker recording
  (:mod:`estimation.markers`); ``run --emg ...``: from EMG.
* ``import-c3d C3D|DIR ... --map MAP --out DIR [--fps F] [--no-tracks]``: a recording folder (for ``train
  --data``) and measured tracks (for ``render --track``) from a lab's C3D trials (:mod:`estimation.c3d`).

Handlers are ``(args) -> int`` stored as ``args.func``; user errors raise
:class:`AvstimError` (the main CLI prints it and exits 2).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from render.atomic import check_output_file
from render.atomic import write_text as _atomic_write_text
from render.errors import AvstimError

from .cliargs import fps_arg, positive_fps

log = logging.getLogger(__name__)


def _data_dir(p: str) -> Path:
    d = Path(p)
    if not d.is_dir():
        raise AvstimError(f"--data {p}: not a folder; pass a recording folder such as ../shared/data/grid_s1")
    return d


def cmd_train(args) -> int:
    from .train import train_all

    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise AvstimError(f"--out {out_dir}: exists and is not a folder; pass the models folder (created if missing)")
    check_output_file(out_dir / "models.npz", "--out")  # its parent chain must be writable, checked before training
    from .face import FACE_METHODS
    from .head import HEAD_METHODS

    parts = {"all": ("face", "head", "emg"), "face": ("face",), "head": ("head",)}[args.only]
    if args.augment is not None and args.augment < 0:
        raise AvstimError(f"--augment {args.augment}: give the number of voice-changed copies (0: none)")
    if args.augment:
        from .voice import require_parselmouth

        require_parselmouth()
    out = train_all(_data_dir(args.data), out_dir, holdout=args.holdout,
                    face_methods=FACE_METHODS if "face" in parts else (),
                    head_methods=HEAD_METHODS if "head" in parts else (), augment=args.augment,
                    augment_face=args.augment_face == "on")
    emg_dir = Path(args.emg_data) if args.emg_data else Path(args.data).parent / "grid_s1_emg"
    if "emg" in parts and (args.emg_data or emg_dir.is_dir()):
        from .emg.train import train_all_emg

        out.update({f"emg:{k}": v for k, v in train_all_emg(_data_dir(str(emg_dir))).items()})
    for name, path in out.items():
        log.info("wrote %s: %s", name, path)
    print("\n".join(str(p) for p in out.values()))
    return 0


def cmd_adapt(args) -> int:
    from .adapt import adapt_all

    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise AvstimError(f"--out {out_dir}: exists and is not a folder; pass a folder for the adapted models")
    check_output_file(out_dir / "models.npz", "--out")
    if args.models is not None and not Path(args.models).is_dir():
        raise AvstimError(f"--models {args.models}: not a folder; pass a folder of trained models "
                          "(or leave it out to adapt the shipped ones)")
    if args.n is not None and args.n < 1:
        raise AvstimError(f"--n {args.n}: give a positive number of utterances")
    out = adapt_all(_data_dir(args.data), out_dir, models_dir=args.models, n_utterances=args.n)
    print("\n".join(str(p) for p in out.values()))
    print(f"adapted models in {out_dir} (use them with: avstim estimate run --models {out_dir} ...)")
    return 0


def cmd_evaluate(args) -> int:
    from .train import evaluate

    data = _data_dir(args.data)
    json_out = check_output_file(args.json, "--json", example="ev.json")  # before the (long) evaluation
    if args.plots:
        from .plots import require_matplotlib

        require_matplotlib()  # fail before the (long) evaluation, not after
    if args.models is not None and not Path(args.models).is_dir():
        raise AvstimError(f"--models {args.models}: not a folder; pass a folder of trained models "
                          "(or leave it out to use the shipped ones)")
    if args.holdout is not None and args.test_split is not None:
        raise AvstimError("--holdout trains and scores, --test-split scores the stored models: pass one of them")
    res = evaluate(data, models_dir=args.models, holdout=args.holdout, test_split=args.test_split,
                   plot_dir=Path(args.plots) if args.plots else None, n_plots=args.n_plots)
    _atomic_write_text(json_out, json.dumps(res, indent=2) + "\n")
    for m, r in res["methods"].items():
        print(f"{m}: r_T={r['r_T']:.3f} (markers {r['r_T_markers']:.3f})  "
              + " ".join(f"{k}={v:.3f}" for k, v in r["r_regions"].items()))
    for who, lp in [(f"{m}", r["lips"]) for m, r in res["methods"].items() if "lips" in r] + \
            [(f"({k})", v) for k, v in res.get("lips", {}).items()]:
        print(f"lips {who}: bilabial closed {lp['bilabial_closure_rate']:.1%} (min median "
              f"{lp['bilabial_min_median_mm']:.2f} mm), velar-bilabial {lp['bilabial_velar_contrast_mm']:.2f} mm, "
              f"silence closed {lp['silence_rest_share']:.1%}, envelope r {lp['envelope_r']:.2f} at "
              f"{lp['envelope_lag_ms']:+.0f} ms")
    for m, r in res["head"].items():
        print(f"head {m}: r_head={', '.join(f'{x:.2f}' for x in r['r_head'])}; at the talker's amplitude "
              f"r={', '.join(f'{x:.2f}' for x in r['r_head_sampled'])}, median range / measured="
              + ", ".join(f"{a / b:.2f}" if b else "nan" for a, b in zip(r["range_sampled"], r["range_measured"])))
    c = res.get("f0_head_correlation", {})
    if c.get("n_sentences"):
        print(f"F0-head per-sentence r ({c['n_sentences']} sentences): "
              + ", ".join(f"{n}={x:.2f}" for n, x in zip(c["components"], c["mean_r"]))
              + f"; multiple R mean {c['multiple_r_mean']:.2f} (adjusted {c['multiple_r_adj_mean']:.2f})")
    return 0


_AUDIO_ONLY = ("--face-method", "--head-method", "--head-seed", "--eyes", "--eye-seed", "--scene", "--rest", "--models")


def cmd_run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise AvstimError(f"--out {out}: track files are .npz; pass a path ending in .npz")
    check_output_file(out, "--out", example="track.npz")
    fps = positive_fps(args.fps, "--fps")
    source = "--emg" if args.emg else "--markers" if args.markers else "--audio"
    wrong = {"--emg": _AUDIO_ONLY, "--markers": _AUDIO_ONLY + ("--emg-method",), "--audio": ("--emg-method",)}[source]
    wrong = [o for o in wrong if getattr(args, o[2:].replace("-", "_")) is not None]
    if wrong:
        raise AvstimError(f"--out {out}: {', '.join(wrong)} do(es) not apply to a track from "
                          + {"--emg": "EMG (use --emg-method)", "--markers": "measured markers (only --fps does)",
                             "--audio": "audio (use --face-method / --head-method)"}[source])
    if args.emg:
        from .emg.pipeline import track_from_emg

        track = track_from_emg(args.emg, fps=fps, method=args.emg_method)
    elif args.markers:
        track = _markers_track(args.markers, fps)
    else:
        track = _audio_track(args, fps)
    track.save(out)
    print(out)
    return 0


def _markers_track(path: str, fps: float | None):
    """``--markers``: a GRID-style recording's track (:func:`estimation.markers.track_from_recording`),
    resampled to ``fps`` when given."""
    from .markers import load_motion, motion_file_kind

    try:
        kind = motion_file_kind(path)
    except ValueError as exc:
        raise AvstimError(f"--markers {path}: not a marker recording ({exc}); pass a GRID-style motion .npz "
                          "(markers, head_pose, marker_names, fps), e.g. ../shared/data/grid_s1/<id>.npz") from None
    if kind != "grid":
        raise AvstimError(f"--markers {path}: this is already a face track (it has pca_basis); pass a marker "
                          "recording, or use the track as it is ('avstim render --track')")
    return load_motion(path, fps=fps, where="--markers")


def _audio_track(args, fps: float | None):
    from .audio import load_audio
    from .pipeline import estimate_track

    if args.eye_seed is not None and args.eye_seed < 0:
        raise AvstimError(f"--eye-seed {args.eye_seed}: give a non-negative integer")
    if args.scene is not None:
        from scenes import presets

        if args.scene not in presets.PRESETS:
            raise AvstimError(f"--scene {args.scene!r} is not known; valid: {', '.join(sorted(presets.PRESETS))}")
    if args.models is not None and not Path(args.models).is_dir():
        raise AvstimError(f"--models {args.models}: not a folder; pass a folder of trained models")
    audio, sr = load_audio(args.audio)
    eyes = args.eyes or "speech"
    return estimate_track(audio, sr, fps=25.0 if fps is None else fps, face_method=args.face_method,
                          models_dir=args.models, head_method=args.head_method, source=str(args.audio),
                          head_seed=args.head_seed or 0,
                          eyes=None if eyes == "none" else eyes, eye_seed=args.eye_seed or 0,
                          scene=args.scene or "perception", rest=(args.rest or "pauses") == "pauses")


def cmd_import_c3d(args) -> int:
    from .c3d import import_c3d

    fps = positive_fps(args.fps, "--fps")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise AvstimError(f"--out {out}: exists and is not a folder; pass a new folder for the recordings")
    manifest = import_c3d(args.inputs, args.map, out, fps=25.0 if fps is None else fps, tracks=not args.no_tracks)
    n = len(json.loads(manifest.read_text())["utterances"])
    print(f"{n} trial(s) imported: {out} (train with: avstim estimate train --data {out} --out MODELS)")
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``estimate`` command (with ``train``, ``evaluate``, ``run``) to ``subparsers``."""
    from .emg.methods import DEFAULT_EMG_METHOD, EMG_METHODS
    from .face import FACE_METHODS
    from .head import HEAD_METHODS

    p = subparsers.add_parser("estimate", help="estimate face tracks from speech; train/evaluate the estimators")
    sub = p.add_subparsers(dest="estimate_command",
                           metavar="{train,adapt,evaluate,run,import-c3d,evaluate-emg,train-emg,run-emg}")
    sub.required = True

    t = sub.add_parser("train", help="train every shipped model from a recording folder")
    t.add_argument("--data", required=True, help="recording folder (manifest.json, <id>.flac, <id>.npz)")
    t.add_argument("--out", required=True, help="output folder for the .npz models (e.g. estimation/models)")
    t.add_argument("--holdout", type=float, default=0.0,
                   help="fraction of sha1-sorted ids left out of training (default 0: all)")
    t.add_argument("--only", choices=("all", "face", "head"), default="all",
                   help="train only the face models (face_*.npz, face_pca.npz) or only the head models "
                        "(default all, EMG models included)")
    t.add_argument("--emg-data", default=None,
                   help="EMG recording folder for the EMG models (default: DATA/../grid_s1_emg when it exists)")
    t.add_argument("--augment", type=int, default=None,
                   help="voice-changed copies of every training utterance (Praat 'Change gender', needs parselmouth; "
                        "default 3 where it is installed, 0: none); the head models train on them")
    t.add_argument("--augment-face", choices=("on", "off"), default="on",
                   help="on (default): the default face network also trains on the voice copies, then is fine-tuned "
                        "on the recordings' own voice; off: the face models train on the recordings only")
    t.set_defaults(func=cmd_train)

    a = sub.add_parser("adapt", help="fine-tune the shipped face models on a new talker's recording folder")
    a.add_argument("--data", required=True, help="the new talker's recording folder (as for train)")
    a.add_argument("--out", required=True, help="output folder: the whole model set, the default face model adapted")
    a.add_argument("--models", default=None, help="models to adapt (default: the shipped ones)")
    a.add_argument("--n", type=int, default=None, help="use the first N utterances of --data (default all)")
    a.set_defaults(func=cmd_adapt)

    e = sub.add_parser("evaluate", help="score the shipped models on a recording folder (JSON)")
    e.add_argument("--data", required=True, help="recording folder (manifest.json, <id>.flac, <id>.npz)")
    e.add_argument("--json", required=True, help="output JSON path")
    e.add_argument("--plots", default=None, help="folder for measured-vs-estimated figures (needs matplotlib)")
    e.add_argument("--n-plots", type=int, default=3, help="utterances to plot (default 3, the first ones)")
    e.add_argument("--models", default=None, help="score the models in this folder (default: the shipped ones)")
    e.add_argument("--holdout", type=float, default=None,
                   help="instead: train on the sha1-sorted ids of --data and score the last fraction F (e.g. 0.2)")
    e.add_argument("--test-split", type=float, default=None,
                   help="score the stored models on the last fraction F of the sha1-sorted ids only (the part "
                        "'estimate train --holdout F' left out)")
    e.set_defaults(func=cmd_evaluate)

    r = sub.add_parser("run", help="estimate a face track from speech audio or from orofacial EMG, or make one from "
                                   "measured markers")
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--audio", help="speech audio (wav/flac), any rate, mixed to mono")
    src.add_argument("--emg", help="EMG recording (.npz recording file, .edf/.bdf, .c3d analog channels)")
    src.add_argument("--markers", help="measured markers: a GRID-style motion .npz (markers, head_pose, marker_names, "
                                       "fps; inner_lips used where present), projected on the shipped face PCA, "
                                       "gaps interpolated, head pose as recorded")
    r.add_argument("--out", required=True, help="output track .npz")
    r.add_argument("--fps", type=fps_arg, default=None,
                   help="frame rate, a number or an exact fraction such as 30000/1001 (default 25; for EMG and "
                        "--markers the file's); the models run at their own rate and the track is resampled to it")
    r.add_argument("--emg-method", default=None, choices=EMG_METHODS,
                   help=f"EMG estimator (default {DEFAULT_EMG_METHOD})")
    r.add_argument("--face-method", default=None, choices=FACE_METHODS, help="face estimator")
    r.add_argument("--models", default=None, help="model folder (default: the shipped models; e.g. from 'adapt')")
    r.add_argument("--head-method", default=None, choices=HEAD_METHODS, help="head estimator")
    r.add_argument("--head-seed", type=int, default=None,
                   help="seed of the head motion's random residual (default 0; same seed, same motion)")
    r.add_argument("--eyes", default=None, choices=["speech", "open", "none"],
                   help="eye state: speech (blinks timed to the speech, gaze on the camera with microsaccades; "
                        "default), open (no blinks, gaze still on the camera), none (no eye_state field)")
    r.add_argument("--eye-seed", type=int, default=None, help="seed of the eye model (default 0)")
    r.add_argument("--rest", default=None, choices=["pauses", "off"],
                   help="pauses (default): the lips also rest closed in silent stretches of 0.3 s or more; off: where "
                        "the closure head says so only (closer to the training talker's motion near speech onsets)")
    r.add_argument("--scene", default=None,
                   help="scene preset whose camera the eyes look at (default perception; render with the same)")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("import-c3d", help="build a recording folder (and measured tracks) from a lab's C3D trials")
    c.add_argument("inputs", nargs="+", help="C3D trial files or folders of them (a <trial>.wav and a "
                   "<trial>.TextGrid beside each are used where present)")
    c.add_argument("--map", required=True, help="marker-map file (.toml/.json): the lab's marker labels on the avstim "
                   "layout, the head markers, the audio channel (see examples/c3d/)")
    c.add_argument("--out", required=True, help="new recording folder (manifest.json, <id>.flac, <id>.npz, tracks/)")
    c.add_argument("--fps", type=float, default=None, help="frame rate of the folder (default 25, the shipped models')")
    c.add_argument("--no-tracks", action="store_true", help="do not write tracks/<id>.npz (measured face tracks)")
    c.set_defaults(func=cmd_import_c3d)

    from .emg.cli import add_commands

    add_commands(sub)
    return p
