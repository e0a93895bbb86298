"""``avstim`` command line: demo, doctor, estimate, scans, render, farm, verify.

User errors (:class:`AvstimError`) print one line ``avstim: error: ...`` and exit 2;
``verify`` exits 1 when a check fails.  Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from estimation.cliargs import fps_arg
from render.errors import AvstimError

log = logging.getLogger("avstim")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {text!r}: expected WxH, e.g. 320x240") from None
    return w, h


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a non-negative integer, e.g. 0")
    return v
def _scene_kw(args) -> dict:
    """``--denoise`` / ``--texture-filter`` for render_stimulus (scene fields 'denoise',
    'texture_filter'); nothing for one left at the preset's."""
    kw = {"denoise": args.denoise, "texture_filter": args.texture_filter}
    return {k: v for k, v in kw.items() if v is not None}


def _add_scene_options(p) -> None:
    from scenes.presets import DENOISE_METHODS, MINIFIED_TEXELS, TEXTURE_FILTERS

    p.add_argument("--denoise", choices=DENOISE_METHODS,
                   help="denoiser: oidn (Intel Open Image Denoise, albedo + normal guides) | off (raw path-traced "
                        "frames); default: the scene preset's, oidn")
    p.add_argument("--texture-filter", choices=TEXTURE_FILTERS,
                   help=f"skin-map lookups: auto (the nearest texel where the frame minifies a map "
                        f"{MINIFIED_TEXELS:g}x or more, else bilinear) | bilinear | nearest; default: the scene "
                        "preset's, auto")


# ---------------------------------------------------------------------------- demo
def cmd_demo(args) -> int:
    from scans import assets
    from render.stimulus import render_stimulus

    audio = Path(args.audio) if args.audio else assets.arctic_audio()
    w, h = args.size
    out = Path(args.out)
    sidecar = render_stimulus(audio, out, stem="demo", face=args.face, scene=args.scene, width=w, height=h,
                              spp=args.spp, fps=args.fps, preset="playback", exr=True, progress=not args.quiet,
                              **_scene_kw(args))
    _report_verify(out / "demo.mp4", sidecar, out)
    print(f"wrote {out / 'demo.mp4'} ({sidecar['frame_count']} frames, {sidecar['variant']}, "
          f"{sidecar['seconds']['total']:.1f} s) and {out / 'demo.json'}")
    return 0


# ---------------------------------------------------------------------------- render
_STIMULUS_ONLY = ("audio", "track", "face", "size", "stem", "out", "no_exr", "preset", "display", "bits", "skin",
                  "fps", "scene", "eyes", "eye_seed", "head_seed", "denoise", "texture_filter", "exr_compression",
                  "exr_float32")
_CALIBRATION_ONLY = ("json", "variant", "image", "illuminant")


def _misplaced(args, names) -> list[str]:
    """The options among ``names`` given a value other than their default."""
    return ["--" + n.replace("_", "-") for n in names if getattr(args, n, None) != args.parser.get_default(n)]


def cmd_render(args) -> int:
    if args.target == "calibration":
        bad = _misplaced(args, _STIMULUS_ONLY)
        if bad:
            raise AvstimError(f"avstim render calibration: {', '.join(bad)} do(es) not apply to the ColorChecker "
                              "render (it has its own camera and size); leave them out")
        return cmd_calibration(args)
    bad = _misplaced(args, _CALIBRATION_ONLY)
    if bad:
        raise AvstimError(f"avstim render: {', '.join(bad)} apply only to 'avstim render calibration'; leave them out "
                          "(the stimulus's sidecar JSON is written next to the video)")
    from render.stimulus import render_stimulus
    from render.video import PRESETS

    if not args.audio:
        raise AvstimError("avstim render: --audio is required (or use 'avstim render calibration --json OUT')")
    if not args.out:
        raise AvstimError("avstim render: --out is required (the output folder)")
    if args.no_exr and (args.exr_float32 or args.exr_compression != args.parser.get_default("exr_compression")):
        raise AvstimError("avstim render: --exr-compression / --exr-float32 set how the EXR frames are stored; leave "
                          "them out with --no-exr")
    w, h = args.size if args.size else (None, None)
    out = Path(args.out)
    stem = args.stem or Path(args.audio).stem
    sidecar = render_stimulus(args.audio, out, stem=stem, track=args.track, face=args.face, scene=args.scene,
                              width=w, height=h, spp=args.spp, fps=args.fps, preset=args.preset,
                              display=args.display, bits=args.bits, materials_opts={"skin": args.skin},
                              exr=not args.no_exr, progress=not args.quiet, eyes=args.eyes, eye_seed=args.eye_seed,
                              head_seed=args.head_seed,
                              exr_compression=args.exr_compression, exr_half=not args.exr_float32,
                              **_scene_kw(args))
    video = out / f"{stem}.{PRESETS[args.preset].container}"
    _report_verify(video, sidecar, out)
    print(f"wrote {video} ({sidecar['frame_count']} frames, {args.preset}, display {sidecar['display']['profile']}, "
          f"{sidecar['bits']}-bit, {_clipping_text(sidecar)})")
    return 0


def _clipping_text(sidecar: dict) -> str:
    """'clipped <= X % of pixels at white, <= Y % at the display's black' (per frame, the worst frame)."""
    hi = 100 * sidecar["clipped_fraction_max"]
    lo = 100 * sidecar.get("shadow_clipped_fraction_max", 0.0)
    return f"clipped <= {hi:.2f} % of pixels at white (highlights), <= {lo:.2f} % at the display's black (shadows)"


def cmd_calibration(args) -> int:
    from render import calibration
    from render.atomic import check_output_file

    for opt, path, example in (("--json", args.json, "calibration.json"), ("--image", args.image, "chart.png")):
        if path:
            check_output_file(path, opt, example=example)
    variant = args.variant or "spectral"
    spp = 64 if args.spp is None else args.spp
    rep = calibration.run(variant, illuminant=args.illuminant, spp=spp, image=args.image)
    if variant == "spectral":
        rgb = calibration.run("rgb", illuminant=args.illuminant, spp=spp)
        rep["rgb_variant"] = {k: rgb[k] for k in ("variant", "mean_de2000", "max_de2000", "patches")}
    print(f"ColorChecker Classic, {rep['variant']}, {rep['illuminant']}, {rep['observer']}, {rep['spp']} spp")
    print(f"{'patch':<24}{'reference L*a*b*':>26}{'rendered L*a*b*':>26}{'dE2000':>9}")
    for p in rep["patches"]:
        r, x = p["reference_lab"], p["rendered_lab"]
        print(f"{p['name']:<24}{r[0]:8.2f}{r[1]:9.2f}{r[2]:9.2f}{x[0]:8.2f}{x[1]:9.2f}{x[2]:9.2f}{p['de2000']:9.3f}")
    print(f"mean dE2000 {rep['mean_de2000']:.3f}, max {rep['max_de2000']:.3f}")
    if "rgb_variant" in rep:
        print(f"({rep['rgb_variant']['variant']}: mean dE2000 {rep['rgb_variant']['mean_de2000']:.3f}, "
              f"max {rep['rgb_variant']['max_de2000']:.3f})")
    if args.json:
        from render.atomic import write_text

        write_text(args.json, json.dumps(rep, indent=1))
    return 0


# ---------------------------------------------------------------------------- verify
def _verify_expectations(path: Path, sidecar_path: Path | None, audio: str | None, *, explicit: bool = False):
    """(kwargs for render.video.verify, description of the bit-exactness reference, problems with the
    sidecar's own records of this video, what was not checked)."""
    expect, ref_desc, problems, unchecked = {}, None, [], []
    if explicit and not sidecar_path.is_file():
        raise AvstimError(f"--sidecar {sidecar_path}: file not found; pass the stimulus's .json sidecar "
                          "(written next to the video) or leave --sidecar out")
    if sidecar_path is not None and sidecar_path.is_file():
        from render.sidecar import read_sidecar

        sc = read_sidecar(sidecar_path, fix="pass the stimulus's own sidecar" if explicit else
                          "pass --sidecar with the right one, or remove it")
        expect = {"audio_samples": sc["audio_samples"], "sample_rate": sc["audio_sample_rate"], "fps": sc["fps"]}
        problems += _table_problems(sc, sidecar_path)
        if sc.get("video") not in (None, path.name):
            problems.append(f"the sidecar {sidecar_path.name} describes {sc['video']}, not {path.name}")
        elif sc.get("outputs") and path.name not in sc["outputs"]:
            listed = ", ".join(k for k in sc["outputs"] if "/" not in k) or "none"
            problems.append(f"the sidecar {sidecar_path.name} does not list {path.name} among the outputs it "
                            f"describes ({listed}): a stale file from another render")
        elif path.name in sc.get("outputs", {}):
            from render.atomic import sha256_file

            if sha256_file(path) != sc["outputs"][path.name]:
                problems.append(f"its sha256 differs from the one {sidecar_path.name} recorded when it was written "
                                "(re-encoded, replaced or damaged)")
        if sc.get("video_preset") == "archive":
            exrs = [k for k in sc.get("outputs", {}) if k.endswith(".exr")]
            if exrs and all((sidecar_path.parent / k).is_file() for k in exrs):
                from render.frameout import display_frames_from_exr

                expect["reference"] = display_frames_from_exr(sc, sidecar_path.parent)
                ref_desc = f"display frames re-derived from {len(exrs)} EXR frames"
            elif sc.get("frame_sha256"):
                expect["reference"] = sc["frame_sha256"]
                ref_desc = f"{len(sc['frame_sha256'])} display-frame hashes in {sidecar_path.name}"
    elif audio:
        from estimation.audio import load_audio

        x, sr = load_audio(audio)
        expect = {"audio_samples": len(x), "sample_rate": sr}
    else:
        unchecked.append("the audio length and frame count against the source (no sidecar; pass --sidecar or "
                         "--audio)")
    return expect, ref_desc, problems, unchecked


def _table_problems(sc: dict, sidecar_path: Path) -> list[str]:
    """Per-frame tables the sidecar lists (e.g. ``<stem>_mouth.csv``): present, one row per frame."""
    from render.frameout import table_rows

    problems = []
    for name, info in (sc.get("tables") or {}).items():
        p = sidecar_path.parent / name
        if not p.is_file():
            problems.append(f"the per-frame table {name} that {sidecar_path.name} lists is missing")
        elif table_rows(p) != int(sc.get("frame_count", info.get("rows", -1))):
            problems.append(f"{name} has {table_rows(p)} rows, the stimulus {sc.get('frame_count')} frames "
                            "(a table from another render)")
        elif name in (sc.get("outputs") or {}):
            from render.atomic import sha256_file

            if sha256_file(p) != sc["outputs"][name]:
                problems.append(f"{name} differs from the table {sidecar_path.name} lists (sha256): it was edited "
                                "or comes from another render; render the stimulus again")
    return problems


def _report_verify(path: Path, sidecar: dict, out: Path | None = None) -> None:
    from render.video import verify

    expect = {"audio_samples": sidecar["audio_samples"], "sample_rate": sidecar["audio_sample_rate"],
              "fps": sidecar["fps"]}
    if sidecar.get("video_preset") == "archive":
        expect["reference"] = sidecar["frame_sha256"]
    problems, _ = verify(path, **expect)
    if problems:
        raise AvstimError(f"{path}: the written stimulus fails verification: {problems[0]}")


def cmd_verify(args) -> int:
    from render.video import verify

    path = Path(args.video)
    if not path.is_file():
        raise AvstimError(f"{path}: file not found; pass a stimulus video made by 'avstim render' or 'avstim demo'")
    sidecar_path = Path(args.sidecar) if args.sidecar else path.with_suffix(".json")
    expect, ref_desc, problems, unchecked = _verify_expectations(path, sidecar_path, args.audio,
                                                                 explicit=bool(args.sidecar))
    found, facts = verify(path, **expect)
    problems = found + problems
    if unchecked:
        facts["not_checked"] = unchecked
    if ref_desc:
        facts["bit_exact_reference"] = ref_desc
    if args.json:
        print(json.dumps({"file": str(path), "ok": not problems, "problems": problems, "facts": facts}, indent=1))
    if problems:
        for p in problems:
            print(f"FAIL {path}: {p}", file=sys.stderr)
        return 1
    if not args.json:
        exact = f", bit-exact to the {ref_desc}" if facts.get("bit_exact") else ""
        print(f"OK {path}: {facts['frames']} frames at {facts['fps']:g} fps, {facts['audio_samples']} audio samples "
              f"at {facts['sample_rate']} Hz, both from 0 s, "
              f"BT.709-tagged ({facts['vcodec']}/{facts['acodec']}){exact}")
        for u in unchecked:
            print(f"  not checked: {u}")
    return 0


# ---------------------------------------------------------------------------- doctor
def cmd_doctor(args) -> int:
    from render import backend

    info = backend.init("rgb")
    import importlib.metadata as md

    versions = dict(info.versions)
    for pkg in ("numpy", "scipy", "OpenEXR", "colour-science", "pymeshlab", "av", "soundfile", "dask",
                "distributed", "tqdm"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = "not installed"
    report = {"variant": info.variant, "backend": info.backend, "llvm_path": info.llvm_path,
              "llvm_version": info.llvm_version, "llvm_source": info.llvm_source, "threads": info.threads,
              "warnings": info.warnings, "versions": versions}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"variant:  {info.variant}")
        print(f"backend:  {info.backend}")
        print(f"libLLVM:  {info.llvm_path or 'none'} (version {info.llvm_version}, {info.llvm_source})")
        print(f"threads:  {info.threads}")
        for k, v in versions.items():
            print(f"{k + ':':<15}{v}")
        for w in info.warnings:
            print(f"warning:  {w}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avstim", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="render the demo stimulus (no ../shared needed)")
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument("--audio", help="speech file (default: CMU ARCTIC arctic_a0007.wav from the registry)")
    d.add_argument("--size", type=_size, default=(320, 240), help="WxH (default 320x240)")
    d.add_argument("--spp", type=int, help="samples per pixel (default: the scene preset's, 12)")
    d.add_argument("--fps", type=fps_arg, default=25.0,
                   help="video frame rate: a number or an exact fraction such as 30000/1001 (default 25)")
    d.add_argument("--scene", default="perception", help="scene preset: perception | studio (default perception)")
    d.add_argument("--face", help="a shipped face (lee-perry-smith (default), makehuman) or a face model .npz")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_scene_options(d)
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("render", help="render a stimulus from audio (+ optional track and face), or the "
                                      "ColorChecker calibration target ('avstim render calibration --json OUT')")
    r.add_argument("target", nargs="?", choices=["calibration"],
                   help="'calibration': render the ColorChecker target and report CIEDE2000")
    r.add_argument("--audio", help="speech file (WAV/FLAC/...): the stimulus's sound track and length")
    r.add_argument("--track", help="face track .npz (default: estimated from the audio)")
    r.add_argument("--face", help="face model .npz, or a shipped face by name: lee-perry-smith (the default: "
                                  "textured Lee Perry-Smith scan, CC BY 3.0) or makehuman (untextured, CC0)")
    r.add_argument("--scene", default="perception", help="scene preset: perception | studio")
    r.add_argument("--preset", default="playback", help="video preset: archive | playback | prores")
    r.add_argument("--display", default="srgb",
                   help="display profile: srgb | bt1886[:L_W=100,L_B=0.1] | gamma:a=..,b=..,k=..,gamma=.. | "
                        "lut:FILE | FILE.json (default srgb)")
    r.add_argument("--bits", type=int, default=8, help="display bit depth 8 | 10 | 16 (default 8)")
    r.add_argument("--skin", default="surface", help="skin material: surface | subsurface (volpath)")
    r.add_argument("--eyes", default="speech", choices=["speech", "open"],
                   help="speech: blinks timed to the speech and gaze on the camera with microsaccades (a track's own "
                        "eye state when it has one); open: no blinks, eyes still on the camera (default speech)")
    r.add_argument("--eye-seed", type=_nonneg_int, default=0, help="seed of the eye model (default 0)")
    r.add_argument("--head-seed", type=_nonneg_int, default=0, help="seed of the estimated head motion's residual "
                   "(without --track; default 0, as 'avstim estimate run --head-seed')")
    r.add_argument("--size", type=_size, help="WxH (default: the scene preset's, 320x240)")
    r.add_argument("--spp", type=int, help="samples per pixel (default: the scene preset's, 12; calibration 64)")
    r.add_argument("--fps", type=fps_arg, default=25.0,
                   help="video frame rate: a number or an exact fraction such as 30000/1001; a --track at another "
                        "rate is resampled to it (default 25)")
    r.add_argument("--stem", help="output file stem (default: the audio's)")
    r.add_argument("--no-exr", action="store_true", help="skip the linear EXR frames")
    r.add_argument("--exr-compression", default="zip", help="EXR frames' compression, all lossless: zip (default) | "
                                                            "piz | zips | rle | none")
    r.add_argument("--exr-float32", action="store_true", help="store the EXR frames as 32-bit floats, about 4x larger "
                   "(default: 16-bit half floats, relative error <= 0.05 %%, the video made from the stored frames)")
    r.add_argument("--out", help="output folder (required for a stimulus)")
    r.add_argument("--json", help="calibration: write the report here")
    r.add_argument("--variant", choices=["spectral", "rgb"], help="calibration: Mitsuba variant (default spectral, "
                                                                    "the rgb variant is reported alongside)")
    r.add_argument("--illuminant", default="D65", help="calibration: D65 | D50 | A | E")
    r.add_argument("--image", help="calibration: also write the rendered chart as an sRGB PNG")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_scene_options(r)
    r.set_defaults(func=cmd_render, parser=r)

    v = sub.add_parser("verify", help="check a stimulus's streams, frame count, sync and colour tags")
    v.add_argument("video", help="stimulus video file")
    v.add_argument("--sidecar", help="sidecar JSON (default: VIDEO with .json)")
    v.add_argument("--audio", help="source audio, when there is no sidecar")
    v.add_argument("--json", action="store_true", help="print the result as JSON")
    v.set_defaults(func=cmd_verify)

    doc = sub.add_parser("doctor", help="show the Mitsuba variant, libLLVM, threads and versions")
    doc.add_argument("--json", action="store_true", help="print the report as JSON")
    doc.set_defaults(func=cmd_doctor)

    from estimation.cli import register as register_estimate

    register_estimate(sub)

    from render.farm.cli import register as register_farm
    from scans.cli import register as register_scans

    from render.sheet import contact_sheet

    register_scans(sub, contact_sheet=contact_sheet)
    register_farm(sub)
    return p


_SIGNAL: dict = {"received": None}


def _on_signal(signum, frame):
    """SIGTERM (what SLURM's scancel / walltime sends) and SIGINT: unwind like Ctrl-C, so the
    temp files of a half-written stimulus are removed on the way out."""
    _SIGNAL["received"] = signum
    raise KeyboardInterrupt


def main(argv=None) -> int:
    """The ``avstim`` command; returns the exit status.  Run as a program (the ``avstim``
    script, ``python -m render.cli``) an interrupted run (SIGTERM / SIGINT, temp files already
    removed) ends the process at once with 128 + the signal: letting the interpreter finalise
    after an interrupted Dr.Jit / OIDN computation sometimes ended it by SIGINT instead (exit
    status -2 rather than 143 for scancel)."""
    code = _main(argv)
    if argv is None and _SIGNAL["received"] is not None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="avstim: %(levelname)s: %(message)s")
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            if signal.getsignal(sig) is not signal.SIG_IGN:  # a parent's 'ignore' (nohup, trap '' TERM) stays
                handlers[sig] = signal.signal(sig, _on_signal)
    _SIGNAL["received"] = None
    try:
        return int(args.func(args) or 0)
    except AvstimError as exc:
        print(f"avstim: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return _interrupted()
    except RuntimeError:
        if _SIGNAL["received"] is not None:  # raised inside a Dr.Jit callback, which wraps it
            return _interrupted()
        raise
    except OSError as exc:  # a path the user gave that cannot be written / read
        if args.verbose:
            import traceback

            traceback.print_exc()
        if exc.filename is None:
            print(f"avstim: error: {exc.__class__.__name__}: {exc}", file=sys.stderr)
        else:
            print(f"avstim: error: {exc.filename}: {exc.strerror or exc}; check the path (a file where a folder is "
                  "needed, a missing folder, or no permission)", file=sys.stderr)
        return AvstimError.exit_code
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)


def _interrupted() -> int:
    sig = _SIGNAL["received"] or signal.SIGINT
    print(f"avstim: interrupted ({signal.Signals(sig).name})", file=sys.stderr)
    return 128 + int(sig)


if __name__ == "__main__":
    sys.exit(main())
