"""``avstim farm ...``: experiment stimulus sets as batch jobs."""

from __future__ import annotations

from render.errors import AvstimError


def cmd_run(args) -> int:
    raise AvstimError("'avstim farm run' is not implemented yet; render stimuli one by one with "
                      "'avstim render' meanwhile")


def register(subparsers):
    f = subparsers.add_parser("farm", help="batch stimulus jobs on Dask")
    sub = f.add_subparsers(dest="farm_command", required=True, metavar="SUBCOMMAND")
    r = sub.add_parser("run", help="run a job file")
    r.add_argument("job", help="job .toml")
    r.set_defaults(func=cmd_run)
    return f
