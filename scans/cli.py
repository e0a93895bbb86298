"""``avstim scans ...``: face models from scans and templates.

* ``build``    the default MakeHuman face model, or (``--registered``) a face model from ``fit``'s output
* ``fit``      register a template to every posture scan of one subject -> registered postures .npz
* ``evaluate`` fit + errors against ground truth (scan-sim layout) -> JSON
"""

from __future__ import annotations

import sys
from pathlib import Path


def cmd_build(args) -> int:
    if args.registered:
        from scans.fit import build_from_registered

        if not args.out:
            from render.errors import AvstimError

            raise AvstimError("scans build --registered needs --out FACE.npz")
        face = build_from_registered(args.registered, variance=args.variance)
        out = Path(args.out)
        face.save(out)
    else:
        from scans.default_face import build_makehuman, default_face_path

        out = Path(args.out) if args.out else default_face_path()
        face = build_makehuman(out)
    print(f"wrote {out}: {len(face.vertices)} vertices, {face.n_modes} modes")
    return 0


def _template(args):
    from scans.template import load_template

    fit_region = args.fit_region.split(",") if args.fit_region else None
    return load_template(args.template, args.template_landmarks, units=args.template_units, fit_region=fit_region)


def _progress(args, folder):
    from tqdm import tqdm

    from scans.evaluate import subject_postures

    names = args.postures.split(",") if args.postures else subject_postures(Path(folder))
    bar = tqdm(total=len(names), desc="registering", unit="scan", file=sys.stderr)

    def step(name):
        bar.set_postfix_str(name)
        bar.update(1)

    return names, bar, step


def _nicp_factory(args):
    if not args.fast:
        return None
    from scans.nicp import NonRigidICP

    return lambda: NonRigidICP(stiffness=(50.0, 10.0, 2.0), max_dist_mm=(15.0, 6.0, 3.0), n_inner=1, backward_weight=0.0)


def cmd_fit(args) -> int:
    from scans.fit import fit_subject

    tpl = _template(args)
    names, bar, step = _progress(args, args.scans)
    out = fit_subject(tpl, args.scans, args.out, postures=names, nicp_factory=_nicp_factory(args), progress=step)
    bar.close()
    print(f"wrote {out}: {len(names)} registered postures")
    return 0


def cmd_evaluate(args) -> int:
    from scans.evaluate import evaluate_subject, write_json

    tpl = _template(args)
    names, bar, step = _progress(args, args.scans)
    res = evaluate_subject(tpl, args.scans, postures=names, nicp_factory=_nicp_factory(args), progress=step)
    bar.close()
    write_json(Path(args.json), res)
    keys = ("registration_mean_mm", "registration_p95_mm", "rigid_only_mean_mm", "loo_basis_mean_mm",
            "marker_map_mean_mm")
    print(" ".join(f"{k}={res[k]:.3f}" for k in keys if res[k] is not None) + f" -> {args.json}")
    return 0


def _template_args(p):
    p.add_argument("--scans", required=True, help="folder of <posture>.ply + <posture>.landmarks.json (neutral.ply required)")
    p.add_argument("--template", required=True, help="template mesh (OBJ/PLY), e.g. ICT-FaceKit neutral.obj")
    p.add_argument("--template-landmarks", required=True, help='JSON {"landmarks": {name: vertex index}}')
    p.add_argument("--template-units", default="auto", help="mm, cm, m, ... or auto (from the size)")
    p.add_argument("--fit-region", help="comma-separated geometry names of the template's regions.json to fit")
    p.add_argument("--postures", help="comma-separated subset of postures (neutral is always included)")
    p.add_argument("--fast", action="store_true", help="fewer non-rigid stages (quick checks, less accurate)")


def register(subparsers):
    s = subparsers.add_parser("scans", help="face models from 3D scans and templates")
    sub = s.add_subparsers(dest="scans_command", required=True, metavar="SUBCOMMAND")
    b = sub.add_parser("build", help="build a face model: the default MakeHuman one, or from 'scans fit' output")
    b.add_argument("--out", help="face model .npz (default: the cache, for the MakeHuman face)")
    b.add_argument("--registered", help="registered postures .npz from 'avstim scans fit'")
    b.add_argument("--variance", type=float, default=0.99, help="explained variance that picks K modes")
    b.set_defaults(func=cmd_build)
    f = sub.add_parser("fit", help="register a template to one subject's posture scans")
    _template_args(f)
    f.add_argument("--out", required=True, help="registered postures .npz")
    f.set_defaults(func=cmd_fit)
    e = sub.add_parser("evaluate", help="fit + errors against ground truth (scan-sim layout), JSON out")
    _template_args(e)
    e.add_argument("--json", required=True, help="output JSON")
    e.set_defaults(func=cmd_evaluate)
    return s
