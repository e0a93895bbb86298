"""``avstim scans ...``: face models from scans and templates."""

from __future__ import annotations

from pathlib import Path


def cmd_build(args) -> int:
    from scans.default_face import build_makehuman, default_face_path

    out = Path(args.out) if args.out else default_face_path()
    face = build_makehuman(out)
    print(f"wrote {out}: {len(face.vertices)} vertices, {face.n_modes} modes")
    return 0


def register(subparsers):
    s = subparsers.add_parser("scans", help="face models from 3D scans and templates")
    sub = s.add_subparsers(dest="scans_command", required=True, metavar="SUBCOMMAND")
    b = sub.add_parser("build", help="build the default MakeHuman face model (registry assets)")
    b.add_argument("--out", help="face model .npz (default: the cache)")
    b.set_defaults(func=cmd_build)
    return s
