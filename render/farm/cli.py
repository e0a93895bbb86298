"""``avstim farm ...``: experiment stimulus sets as batch jobs on Dask (see docs/jobs.md).

``avstim farm run JOB.toml``   render (or resume) a job; ``--scheduler tcp://HOST:PORT`` to
                               use a running Dask cluster, ``--slurm`` for SLURM workers
``avstim farm check JOB.toml`` validate a job file and list what it would make
"""

from __future__ import annotations

import sys

from render.errors import AvstimError


def _progress_printer(quiet: bool):
    def on_event(kind, info):
        if kind == "start" and not quiet:
            print(f"avstim farm: {info['cluster']}; Dask dashboard: {info['dashboard']}", file=sys.stderr)
    return on_event


def cmd_run(args) -> int:
    from render.errors import AvstimError
    from render.farm.runner import run_job

    if args.workers is not None and args.workers < 1:
        raise AvstimError(f"--workers {args.workers}: give 1 or more worker processes (or leave it out)")
    slurm_options = {"queue": args.slurm_queue, "account": args.slurm_account, "qos": args.slurm_qos,
                     "memory": args.slurm_memory, "walltime": args.slurm_walltime, "cores": args.slurm_cores,
                     "processes": args.slurm_processes, "job_extra_directives": args.slurm_directive}
    summary = run_job(args.job, scheduler=args.scheduler, workers=args.workers, slurm=args.slurm,
                      slurm_options=slurm_options, chunk_frames=args.chunk_frames, progress=not args.quiet,
                      on_event=_progress_printer(args.quiet), summary_path=args.json)
    fps = summary["rendered_frames"] / summary["seconds"] if summary["seconds"] > 0 else 0.0
    print(f"avstim farm: {summary['stimuli']} stimuli ({summary['muxed_stimuli']} muxed now, the others kept); "
          f"frames rendered {summary['rendered_frames']}, "
          f"skipped {summary['skipped_frames']} (verified); retried {summary['retried']}; failed {summary['failed']}; "
          f"{summary['seconds']:.1f} s ({fps:.2f} frames/s)")
    if summary["failed"]:
        print(f"avstim: error: {summary['failed']} stimuli failed ({', '.join(summary['failed_stimuli'][:5])}); "
              "see the log above, fix the cause and run the job again (finished work is kept)", file=sys.stderr)
        return 1
    return 0


def cmd_check(args) -> int:
    from render.farm import plan as planmod
    from render.farm.spec import design_summary, load_job

    job = load_job(args.job)
    if not args.quick:
        planmod.build(job)  # what 'farm run' does before rendering: reads every input, mixes the audio
    units = {(c.stimulus, c.head, c.blinks, c.gaze) for c in job.conditions}
    print(f"{job.path}: OK: {len(job.stimuli)} utterances, {len(job.conditions)} stimuli "
          f"({' x '.join(f'{k} {len(v)}' for k, v in job.axes.items()) or 'no condition axes'}), "
          f"{len(units)} videos to render; output {job.out}")
    for line in design_summary(job):
        print(line)
    stale = planmod.stale_stimuli(job)
    if stale:
        print(f"stale: {len(stale)} file(s) in {job.out / 'stimuli'} belong to no stimulus of this design "
              "(not in stimuli.csv; left in place):")
        for name in stale:
            print(f"  {name}")
    print("stimuli:")
    for c in job.conditions:
        print(f"  {c.id}")
    return 0


def register(subparsers):
    f = subparsers.add_parser("farm", help="batch stimulus jobs on Dask")
    sub = f.add_subparsers(dest="farm_command", required=True, metavar="SUBCOMMAND")
    r = sub.add_parser("run", help="run (or resume) a job file")
    r.add_argument("job", help="job .toml (see docs/jobs.md)")
    r.add_argument("--workers", type=int, help="worker processes (local cluster: default min(2, cores); "
                   "--slurm: SLURM jobs, default 2)")
    r.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://HOST:8786")
    r.add_argument("--slurm", action="store_true", help="start workers as SLURM jobs (needs dask-jobqueue)")
    site = "default: [job.slurm], else the site's dask-jobqueue config"
    r.add_argument("--slurm-queue", help=f"SLURM partition ({site}, jobqueue.slurm.queue)")
    r.add_argument("--slurm-account", help=f"SLURM account ({site})")
    r.add_argument("--slurm-qos", help=f"SLURM QOS, passed as the directive --qos=QOS ({site})")
    r.add_argument("--slurm-memory", help=f"memory per SLURM job, e.g. 4GB ({site}, jobqueue.slurm.memory)")
    r.add_argument("--slurm-walltime", help=f"time limit per SLURM job, e.g. 01:00:00 ({site})")
    r.add_argument("--slurm-cores", type=int, help=f"cores per SLURM job ({site}; else 1)")
    r.add_argument("--slurm-processes", type=int, help="single-threaded worker processes per SLURM job "
                   "(default: the cores per job)")
    r.add_argument("--slurm-directive", action="append", metavar="OPTION",
                   help="an extra sbatch option for the worker jobs, written as '#SBATCH OPTION' (repeatable; "
                        "added after [job.slurm] job_extra_directives); give it with '=', e.g. "
                        "--slurm-directive=--gres=gpu:1")
    r.add_argument("--chunk-frames", type=int, help="frames per task (default: [job] chunk_frames, 8)")
    r.add_argument("--json", metavar="SUMMARY", help="also write the summary as JSON to this file")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_run)
    c = sub.add_parser("check", help="validate a job file and list its stimuli")
    c.add_argument("job", help="job .toml")
    c.add_argument("--quick", action="store_true",
                   help="check the job file and that its paths exist only; by default the job is also planned "
                        "as 'farm run' does first (every audio/EMG/track/face/noise file read, motion estimated, "
                        "audio mixed), so content errors show here")
    c.set_defaults(func=cmd_check)
    return f


__all__ = ["register", "cmd_run", "cmd_check", "AvstimError"]
