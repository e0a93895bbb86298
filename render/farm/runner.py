"""Run a job on Dask: frame chunks, then one mux per stimulus, with a manifest to resume.

Layout of ``[job] out``::

    manifest.jsonl              finished frames and stimuli, sha256 each
    frames/<unit>/000000.exr    linear frames (one file each; ``[job] exr = false``: removed once
                                the unit's stimuli are muxed)
    stimuli/<id>.mp4, .json     the stimuli and their sidecars (``avstim verify`` reads them)
    stimuli.csv, stimuli.json   the stimulus list (PsychoPy conditions file)

A rerun reads the manifest, re-hashes the files it lists and renders only the frames that
are missing, changed or made from other inputs; a stimulus is muxed again only if its
video, sidecar or inputs (frames' sha256, audio, settings) changed.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import logging
import math
import os
import time
import uuid
import warnings
from pathlib import Path

from render.atomic import check_output_file
from render.errors import AvstimError
from render.farm import plan as planmod
from render.farm.manifest import Manifest
from render.farm.spec import load_job

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("stimuli", "muxed_stimuli", "rendered_frames", "skipped_frames", "retried", "failed", "seconds")


def _atomic_write(path: Path, text: str) -> None:
    from render.atomic import write_bytes

    write_bytes(path, text.encode("utf-8"))  # bytes: no newline translation (CSV keeps its \r\n)


def write_summary(path, summary: dict) -> None:
    _atomic_write(Path(path), json.dumps({k: summary[k] for k in SUMMARY_KEYS}, indent=1) + "\n")


def _clean_temp(out: Path) -> int:
    n = 0
    for p in out.rglob(".tmp-*"):
        with contextlib.suppress(OSError):
            if p.is_dir():
                import shutil

                shutil.rmtree(p)
            else:
                p.unlink()
            n += 1
    return n


@contextlib.contextmanager
def _lock(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    f = open(out / ".lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise AvstimError(f"{out}: another 'avstim farm run' is using this output folder; wait for it to "
                          "finish or stop it") from None
    try:
        yield
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


@contextlib.contextmanager
def open_client(*, scheduler: str | None = None, workers: int | None = None, slurm: bool = False,
                slurm_options: dict | None = None, threads: int = 1):
    """A ``distributed.Client``: an in-process LocalCluster (default), an existing
    scheduler, or SLURM workers via dask-jobqueue (their jobs submitted before this yields: a
    refused ``sbatch`` is an :class:`AvstimError` here).  Yields (client, description).

    An interrupt (KeyboardInterrupt: Ctrl-C, or SIGTERM through ``render.cli``) closes the
    client and cluster with distributed's loggers silenced; the local cluster's workers ignore
    the signals themselves (:mod:`render.farm.worker_signals`), so no worker prints a traceback."""
    from distributed import Client

    if logging.getLogger().getEffectiveLevel() > logging.INFO:
        logging.getLogger("distributed").setLevel(logging.WARNING)
    env = {"AVSTIM_THREADS": str(threads), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    if scheduler and slurm:
        raise AvstimError("--scheduler and --slurm exclude each other; pass one of them")
    if scheduler:
        check_scheduler_address(scheduler)
        try:
            client = Client(scheduler, timeout="20s")
        except ValueError as exc:
            raise AvstimError(f"--scheduler {scheduler}: not a scheduler address ({exc}); give it as "
                              "tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786") from None
        except (OSError, TimeoutError) as exc:
            raise AvstimError(f"--scheduler {scheduler}: cannot connect ({exc.__class__.__name__}: {exc}); "
                              "start one with 'dask scheduler' or leave --scheduler out for a local cluster") from None
        with _closing(client):
            yield client, f"scheduler {scheduler}"
        return
    if slurm:
        cluster, desc = start_slurm_cluster(slurm_options, workers or 2, env)
    else:
        cluster, desc = _local_cluster(workers, env)
    nanny = logging.getLogger("distributed.nanny")
    nanny.addFilter(_quiet_shutdown)
    try:
        with _closing(cluster):
            client = Client(cluster)
            with _closing(client):
                yield client, desc
    finally:
        nanny.removeFilter(_quiet_shutdown)


def _local_cluster(workers: int | None, env: dict):
    from distributed import LocalCluster

    from render.farm import worker_signals

    n = workers or max(1, min(2, os.cpu_count() or 1))
    # the workers' own logs (a failed task's full Task(...) dump) only with --verbose; the
    # driver logs one line per failed task
    quiet = logging.getLogger().getEffectiveLevel() > logging.INFO
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=env, dashboard_address=":0",
                           silence_logs=logging.CRITICAL if quiet else logging.ERROR,
                           preload=[worker_signals.PRELOAD])
    return cluster, f"local cluster ({n} worker processes x 1 thread)"


@contextlib.contextmanager
def _closing(thing):
    """``thing.close()`` on the way out; after an interrupt with distributed's loggers silenced
    (the cancelled tasks and closing comms of an expected stop would log errors and tracebacks)."""
    try:
        yield thing
    except KeyboardInterrupt:
        with _silenced():
            thing.close()
        raise
    except BaseException:
        thing.close()
        raise
    else:
        thing.close()


@contextlib.contextmanager
def _silenced():
    """All logging off for a moment (``logging.disable``): a child logger such as
    ``distributed.nanny`` logs through its own level, so silencing ``distributed`` alone is not enough."""
    before = logging.root.manager.disable
    logging.disable(logging.CRITICAL)
    try:
        yield
    finally:
        logging.disable(before)


def _quiet_shutdown(record: logging.LogRecord) -> bool:
    """Drop the nanny's "Worker process still alive after 4.0 seconds, killing" while the farm
    closes its own cluster after the work is done (seen on a loaded machine): the kill is
    expected then and the warning would read as a failure."""
    return not str(record.msg).startswith("Worker process still alive after")


# -- SLURM -------------------------------------------------------------------------------------

SLURM_TOOLS = ("sbatch", "squeue", "scancel")  # submit, reach the controller, cancel on close
SLURM_FLAGS = {"queue": "--slurm-queue", "account": "--slurm-account", "qos": "--slurm-qos",
               "memory": "--slurm-memory", "walltime": "--slurm-walltime", "cores": "--slurm-cores",
               "processes": "--slurm-processes", "job_extra_directives": "--slurm-directive"}
_NO_SLURM = "or leave --slurm out for a local cluster"


def slurm_preflight(timeout: float = 30.0) -> None:
    """What ``--slurm`` needs, checked before anything is planned or written: dask-jobqueue,
    ``sbatch`` / ``squeue`` / ``scancel`` on PATH and a SLURM controller that answers ``squeue``."""
    import getpass
    import shutil
    import subprocess

    _slurm_cluster_class()
    missing = [c for c in SLURM_TOOLS if shutil.which(c) is None]
    if missing:
        raise AvstimError(f"--slurm: {', '.join(repr(c) for c in missing)} not found on PATH "
                          f"(PATH={os.environ.get('PATH', '')}); run it on a SLURM login node or load the site's "
                          f"slurm module, {_NO_SLURM}")
    try:
        who = ["-u", getpass.getuser()]
    except (KeyError, OSError):
        who = ["--me"]
    try:
        p = subprocess.run(["squeue", "-h", "-o", "%i", *who], capture_output=True, text=True, timeout=timeout,
                           stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise AvstimError(f"--slurm: 'squeue' gave no answer in {timeout:g} s: the SLURM controller is unreachable "
                          f"from this host; check 'sinfo' here or ask the site's admins, {_NO_SLURM}") from None
    except OSError as exc:
        raise AvstimError(f"--slurm: cannot run 'squeue' ({exc.strerror or exc}); check the slurm installation, "
                          f"{_NO_SLURM}") from None
    if p.returncode != 0:
        raise AvstimError(f"--slurm: the SLURM controller did not answer ('squeue' exited {p.returncode}: "
                          f"{_last_line(p.stderr)}); check 'sinfo' here or ask the site's admins, {_NO_SLURM}")


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in (text or "").splitlines() if ln.strip()]
    return lines[-1] if lines else "no message"


def slurm_settings(job_slurm: dict | None, cli: dict | None) -> dict:
    """``[job.slurm]`` with the CLI's ``--slurm-*`` flags over it (``--slurm-directive`` options
    are added after the file's ``job_extra_directives``); the flags' values are checked here."""
    from render.farm.spec import slurm_problem

    opts = dict(job_slurm or {})
    for key, value in (cli or {}).items():
        if value is None or value == []:
            continue
        why = slurm_problem(key, value)
        if why:
            raise AvstimError(f"{SLURM_FLAGS.get(key, key)}: {why}")
        opts[key] = [*opts.get(key, []), *value] if key == "job_extra_directives" else value
    return opts


def slurm_kwargs(options: dict | None) -> dict:
    """dask-jobqueue ``SLURMCluster`` keywords from :func:`slurm_settings`: the options that were
    set; the rest is left to the site's dask-jobqueue config (``jobqueue.slurm.*``).

    ``qos`` becomes the directive ``--qos=QOS``; given directives come after the site's
    ``job-extra-directives`` (for sbatch the last of a repeated option wins).  The farm's workers
    are single-threaded (one render at a time per process: bit-identical frames, see
    render.farm.worker), so ``processes`` is ``cores`` (given or the site's; 1 where neither
    says) and a ``cores`` / ``processes`` pair that would make threaded workers is refused."""
    import dask

    opts = {k: v for k, v in (options or {}).items() if v is not None}
    kw = {k: opts[k] for k in ("queue", "account", "memory", "walltime") if k in opts}
    extra = list(opts.get("job_extra_directives", []))
    if "qos" in opts:
        extra.append(f"--qos={opts['qos']}")
    if extra:
        kw["job_extra_directives"] = [*(dask.config.get("jobqueue.slurm.job-extra-directives", None) or []), *extra]
    site = {k: dask.config.get(f"jobqueue.slurm.{k}", None) for k in ("cores", "processes")}
    cores = opts.get("cores", site["cores"] if "processes" not in opts else None)
    procs = opts.get("processes", site["processes"] if "cores" not in opts else None)
    cores, procs = cores or procs or 1, procs or cores or 1
    if cores != procs:
        src = ", ".join(f"{k} = {v}" for k, v in (("cores", cores), ("processes", procs)))
        raise AvstimError(f"SLURM workers: {src} (from [job.slurm], the --slurm-* flags or the site's "
                          f"jobqueue.slurm config) gives each Dask worker {cores / procs:g} threads, but the farm's "
                          "workers render one frame at a time (bit-identical frames); set [job.slurm] processes = "
                          f"{cores} (or --slurm-processes {cores}), one worker per core")
    kw["cores"], kw["processes"] = cores, procs
    return kw


def _check_slurm_memory(job, kw: dict) -> None:
    """dask-jobqueue needs the memory per job (given or in the site's config): said before planning."""
    import dask

    if kw.get("memory") is None and dask.config.get("jobqueue.slurm.memory", None) is None:
        raise AvstimError(f"{job.path}: --slurm: no memory per SLURM job is set; add memory = \"8GB\" under "
                          "[job.slurm], pass --slurm-memory 8GB, or set jobqueue.slurm.memory in the site's dask "
                          "config")


def start_slurm_cluster(options: dict | None, jobs: int, env: dict):
    """A dask-jobqueue SLURMCluster with ``jobs`` worker jobs, submitted before this returns:
    an ``sbatch`` that fails or refuses the job (bad account, partition, QOS, directive) is one
    :class:`AvstimError` line, the jobs already submitted are cancelled.  Returns (cluster, desc)."""
    import dask

    SLURMCluster = _slurm_cluster_class()
    kw = slurm_kwargs(options)
    prologue = [*(dask.config.get("jobqueue.slurm.job-script-prologue", None) or []),
                *(f"export {k}={v}" for k, v in env.items())]
    try:
        cluster = SLURMCluster(**kw, job_script_prologue=prologue)
    except ValueError as exc:  # dask-jobqueue: a setting neither given nor in the site's config
        raise AvstimError(f"SLURM cluster: {' '.join(str(exc).split())}; pass it ([job.slurm] memory / walltime, "
                          "--slurm-memory, ...) or set it under jobqueue.slurm in the site's dask config") from None
    try:
        # the jobs' specs, then submit them here and now rather than through scale()'s loop callback,
        # whose failure is only logged (a traceback per job) while the run would wait for workers forever
        while len(cluster.worker_spec) < jobs:
            cluster.worker_spec.update(cluster.new_worker_spec())
        with _silenced():
            cluster.sync(cluster._correct_state)
    except BaseException as exc:
        with _silenced(), contextlib.suppress(Exception):
            cluster.close()
        if isinstance(exc, (RuntimeError, OSError, ValueError)):
            raise AvstimError(f"--slurm: the worker job was not submitted ({_sbatch_reason(exc)}); fix the SLURM "
                              "settings ([job.slurm] or the --slurm-* flags: account, queue, qos, directives) "
                              f"or check 'sbatch' by hand, {_NO_SLURM}") from None
        raise
    n = kw["processes"]
    return cluster, f"SLURM ({jobs} jobs x {n} worker process{'es' if n > 1 else ''})"


def _sbatch_reason(exc: BaseException) -> str:
    """One line from dask-jobqueue's submission error (its RuntimeError quotes sbatch's output)."""
    import re

    msg = str(exc)
    m = re.search(r"Exit code: (-?\d+).*?stderr:\n(.*)", msg, re.S)
    if m:
        return f"sbatch exited {m.group(1)}: {_last_line(m.group(2))}"
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.filename}: {exc.strerror or exc}"
    return f"{exc.__class__.__name__}: {' '.join(msg.split())[:300]}"


def check_scheduler_address(address: str) -> None:
    """``--scheduler`` must look like ``tcp://HOST:PORT`` (or another Dask comm scheme)."""
    from distributed.comm.addressing import parse_address, parse_host_port

    fix = "give the scheduler's address as tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786"
    if not address:
        raise AvstimError(f"--scheduler {address!r}: empty; {fix}")
    try:
        scheme, loc = parse_address(address if "://" in address else f"tcp://{address}", strict=True)
        if scheme in ("tcp", "tls", "ws", "wss", "ucx"):
            host, port = parse_host_port(loc)
            if not host or not port:
                raise ValueError("missing host or port")
    except (ValueError, TypeError) as exc:
        raise AvstimError(f"--scheduler {address!r}: not a scheduler address ({exc}); {fix}") from None


def check_resources(job, client=None, desc: str = "") -> None:
    """``[job] resources`` need workers that declare them, else every task waits forever.
    The workers the farm starts (local cluster, SLURM) declare none; for an existing
    cluster, some connected worker must offer them."""
    if not job.resources:
        return
    from render.farm.tomlpos import Locator

    where = f"{job.path}:{Locator(job.path.read_text(encoding='utf-8')).line('job', 'resources')}"
    want = ", ".join(f"{k}={v:g}" for k, v in job.resources.items())
    fix = (f"start workers with 'dask worker tcp://HOST:8786 --nthreads 1 --resources {want.replace(', ', ',')}' "
           "and pass --scheduler tcp://HOST:8786, or remove [job] resources")
    if client is None:
        raise AvstimError(f"{where}: [job] resources = {{{want}}}: the workers of the {desc} declare no "
                          f"resources, so no task could ever run; {fix}")
    workers = client.scheduler_info().get("workers", {})
    have = [w for w in workers.values()
            if all(float((w.get("resources") or {}).get(k, 0)) >= float(v) for k, v in job.resources.items())]
    if not have:
        offered = sorted({f"{k}={v:g}" for w in workers.values() for k, v in (w.get("resources") or {}).items()})
        raise AvstimError(f"{where}: [job] resources = {{{want}}}: none of the {len(workers)} workers of the "
                          f"{desc} offers them (they offer: {', '.join(offered) or 'no resources'}), so no task "
                          f"could run; {fix}")


def _slurm_cluster_class():
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError:
        raise AvstimError("--slurm needs the optional package dask-jobqueue, which is not installed; "
                          "'pip install dask-jobqueue' or use --scheduler tcp://HOST:PORT") from None
    return SLURMCluster


def dashboard(client) -> str:
    try:
        link = str(client.dashboard_link)
    except Exception:  # noqa: BLE001 - no dashboard configured
        return "none"
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return f"{link} (install bokeh for its plots)"
    return link


def _chunks(frames: list[int], size: int) -> list[list[int]]:
    return [frames[i:i + size] for i in range(0, len(frames), size)]


def run_job(job_path, *, scheduler: str | None = None, workers: int | None = None, slurm: bool = False,
            slurm_options: dict | None = None, chunk_frames: int | None = None, progress: bool = False,
            client=None, on_event=None, summary_path=None) -> dict:
    """Run (or resume) a job; returns the summary dict (keys :data:`SUMMARY_KEYS` and more).

    client : an existing ``distributed.Client`` to use instead of starting a cluster.
    on_event : ``callable(kind, info)`` called in the driver after each manifest entry
        (kind 'frames' or 'stimulus') — for progress displays and tests.
    summary_path : also write the summary as JSON there (checked before anything is rendered).
    """
    t0 = time.perf_counter()
    job = load_job(job_path)
    if slurm and scheduler:
        raise AvstimError("--scheduler and --slurm exclude each other; pass one of them")
    if scheduler is not None:
        check_scheduler_address(scheduler)
    if slurm:  # before anything is planned or written
        _slurm_cluster_class()
        slurm_options = slurm_settings(job.slurm, slurm_options)
        _check_slurm_memory(job, slurm_kwargs(slurm_options))
        slurm_preflight()
    if chunk_frames is not None and chunk_frames < 1:
        raise AvstimError(f"--chunk-frames {chunk_frames}: must be a positive integer")
    if summary_path is not None:
        check_output_file(summary_path, "--json", example="summary.json")
    if client is None and not scheduler:
        check_resources(job, None, "SLURM cluster this run starts" if slurm else "local cluster this run starts")
    chunk = chunk_frames or job.chunk_frames
    plan = planmod.build(job)  # everything is checked before the first write
    with contextlib.ExitStack() as stack:
        if client is not None:
            c, d = client, "given client"
        else:
            c, d = stack.enter_context(open_client(scheduler=scheduler, workers=workers, slurm=slurm,
                                                   slurm_options=slurm_options))
        if client is not None or scheduler:
            check_resources(job, c, d)
        with _lock(job.out):
            n_tmp = _clean_temp(job.out)
            if n_tmp:
                log.info("removed %d temporary file(s) left by an interrupted run", n_tmp)
            manifest = Manifest(job.out / "manifest.jsonl")
            try:
                summary = JobRun(job, plan, manifest, c, d, chunk, progress, on_event, t0).run()
            finally:
                manifest.close()
            # every task has finished: temp files still here belong to workers that died mid-write
            n_tmp = _clean_temp(job.out)
            if n_tmp:
                log.info("removed %d temporary file(s) left by lost workers", n_tmp)
    if summary_path is not None:
        write_summary(summary_path, summary)
    return summary


class JobRun:
    """One run of a planned job on a Dask client: frames that the manifest does not vouch for
    are rendered in chunks (:class:`render.farm.tasks.FrameTask`), each stimulus is muxed
    (:class:`render.farm.tasks.MuxTask`) once all of its unit's frames are there, the manifest
    records every finished file; :meth:`run` returns the summary."""

    def __init__(self, job, plan, manifest, client, desc: str, chunk: int, progress: bool, on_event, t0: float):
        from render.video import PRESETS as VIDEO_PRESETS

        self.job, self.plan, self.manifest, self.client, self.desc = job, plan, manifest, client, desc
        self.chunk, self.progress, self.t0 = chunk, progress, t0
        self.event = on_event or (lambda kind, info: None)
        self.out = job.out
        self.run_id = uuid.uuid4().hex[:8]
        self.ext = VIDEO_PRESETS[job.video_preset].container
        # a LUT / JSON display profile: its files' content, not only its name, decides the video
        self.display_key = job.display if not job.display_files else [
            job.display, [planmod.sha256_file(p) for p in job.display_files]]
        self.frame_sha: dict[str, dict[int, str]] = {u: {} for u in plan.units}
        self.variants: dict[str, set] = {u: set() for u in plan.units}
        self.by_unit: dict[str, list] = {}
        for s in plan.stimuli:
            self.by_unit.setdefault(s.unit, []).append(s)
        self.futures: dict = {}
        self.done_stims: dict[str, dict] = {}
        self.failed_units: set[str] = set()
        self.failed_stims: set[str] = set()
        self.rendered = self.loads = self.skipped = 0
        self.timings: list = []
        self.mux_timings: list = []
        self.counting = True

    # -- set-up ------------------------------------------------------------------------
    def register_plugins(self) -> None:
        from render.farm import worker as W

        try:
            self.client.register_plugin(W.ThreadsPlugin(1))
        except Exception as exc:  # noqa: BLE001 - an external cluster may refuse plugins
            log.warning("could not register the worker thread plugin (%s); set AVSTIM_THREADS=1 on the workers", exc)
        try:
            with warnings.catch_warnings():  # a previous run's counter on the same scheduler is replaced
                warnings.simplefilter("ignore", UserWarning)
                self.client.register_plugin(W.AttemptCounter())
        except Exception as exc:  # noqa: BLE001
            self.counting = False
            log.warning("could not register the attempt counter on the scheduler (%s); 'retried' will be 0", exc)

    def missing_frames(self) -> dict[str, list[int]]:
        """Per unit, the frames the manifest does not vouch for (the others are counted as skipped)."""
        todo = {}
        for uid, unit in self.plan.units.items():
            miss = []
            for i in range(unit.n_frames):
                sha = self.manifest.frame_ok(self.out, uid, i, unit.inputs_sha256)
                if sha is None:
                    miss.append(i)
                else:
                    self.frame_sha[uid][i] = sha
                    self.variants[uid].add(self.manifest.records[("frame", uid, i)].get("variant"))
            if miss and not self.job.exr and self.muxed_without_frames(uid):
                miss = []
            self.skipped += unit.n_frames - len(miss)
            todo[uid] = miss
        return todo

    def muxed_without_frames(self, uid: str) -> bool:
        """``[job] exr = false``: a unit's frames are removed once its stimuli are muxed, so the unit
        is done when the manifest still records all its frames for these inputs and every stimulus
        of the unit verifies against those frames' hashes (then ``frame_sha`` holds them); else
        its missing frames are rendered again."""
        unit = self.plan.units[uid]
        recs = [self.manifest.records.get(("frame", uid, i)) for i in range(unit.n_frames)]
        if any(r is None or r.get("inputs") != unit.inputs_sha256 for r in recs):
            return False
        saved = dict(self.frame_sha[uid]), set(self.variants[uid])
        self.frame_sha[uid] = {i: r["sha256"] for i, r in enumerate(recs)}
        self.variants[uid] = {r.get("variant") for r in recs}
        for s in self.by_unit.get(uid, []):
            meta = _sidecar_meta(self.job, self.plan, s, sorted(v for v in self.variants[uid] if v))
            if self.manifest.stimulus_ok(self.out, s.id, self.stim_inputs(s, meta)) is None:
                self.frame_sha[uid], self.variants[uid] = saved
                return False
        return True

    def discard_frames(self, uid: str) -> None:
        """``[job] exr = false``: remove unit ``uid``'s EXR frames once all of its stimuli are done
        (the manifest keeps their hashes, for the stimuli's inputs on a rerun)."""
        if self.job.exr or any(s.id not in self.done_stims for s in self.by_unit.get(uid, [])):
            return
        d = self.out / "frames" / uid
        if d.is_dir():
            import shutil

            shutil.rmtree(d, ignore_errors=True)
            log.info("exr = false: removed the EXR frames of unit %s (its stimuli are muxed)", uid)

    def _submit_kw(self) -> dict:
        kw = {"pure": False, "retries": 1}
        if self.job.resources:
            kw["resources"] = dict(self.job.resources)
        return kw

    def submit_frames(self, todo: dict, ac) -> None:
        from render.farm import worker as W
        from render.farm.tasks import FrameTask

        plan, order = self.plan, {uid: k for k, uid in enumerate(self.plan.units)}
        for uid, miss in todo.items():
            unit = plan.units[uid]
            for ch in _chunks(miss, self.chunk):
                task = FrameTask(unit=uid, frames=ch, weights=unit.weights[ch], poses=unit.poses[ch],
                                 face_path=str(plan.face_path), face_sha256=plan.face_sha256, scene=plan.spec,
                                 frames_dir=str(self.out / "frames" / uid), fps=self.job.fps,
                                 inputs_sha256=unit.inputs_sha256,
                                 eye_state=None if unit.eye_state is None else unit.eye_state[ch],
                                 exr_compression=self.job.exr_compression, exr_half=self.job.exr_half)
                f = self.client.submit(W.render_chunk, task, key=f"avstim-frames-{self.run_id}-{uid}-{ch[0]:06d}",
                                       priority=-order[uid], **self._submit_kw())
                self.futures[f.key] = ("frames", uid, ch)
                ac.add(f)

    # -- stimuli -----------------------------------------------------------------------
    def stim_inputs(self, s, meta) -> str:
        u = self.plan.units[s.unit]
        shas = [self.frame_sha[s.unit][i] for i in range(u.n_frames)]
        return planmod.sha256_bytes(u.inputs_sha256, shas, s.audio_sha256, self.job.video_preset, self.display_key,
                                    self.plan.white, meta)

    def unit_ready(self, uid: str, ac, bar_s) -> None:
        """All frames of unit ``uid`` are there: mux its stimuli (those the manifest does not vouch for)."""
        from render.farm import worker as W
        from render.farm.tasks import MuxTask

        job, plan, out = self.job, self.plan, self.out
        for s in self.by_unit.get(uid, []):
            meta = _sidecar_meta(job, plan, s, sorted(v for v in self.variants[uid] if v))
            inputs = self.stim_inputs(s, meta)
            rec = self.manifest.stimulus_ok(out, s.id, inputs)
            if rec is not None:
                self.done_stims[s.id] = rec
                bar_s.update(1)
                continue
            u = plan.units[uid]
            task = MuxTask(id=s.id, frames=[(str(out / "frames" / uid / f"{i:06d}.exr"), self.frame_sha[uid][i])
                                            for i in range(u.n_frames)],
                           audio=s.audio, sample_rate=s.sample_rate, fps=job.fps, scene=plan.spec,
                           preset=job.video_preset, display=job.display_spec, white=plan.white,
                           video=str(out / "stimuli" / f"{s.id}.{self.ext}"),
                           sidecar=str(out / "stimuli" / f"{s.id}.json"), inputs_sha256=u.inputs_sha256,
                           weights=u.weights, poses=u.poses, face_path=str(plan.face_path),
                           face_sha256=plan.face_sha256, **meta)
            f = self.client.submit(W.mux_stimulus, task, key=f"avstim-mux-{self.run_id}-{s.id}", priority=1,
                                   **self._submit_kw())
            self.futures[f.key] = ("mux", s.id, inputs)
            ac.add(f)
        self.discard_frames(uid)

    # -- results -----------------------------------------------------------------------
    def on_failure(self, f, kind: str, name: str, extra) -> None:
        exc = f.exception()
        what = f"stimulus {name}" if kind == "mux" else f"frames {extra[0]}..{extra[-1]} of unit {name}"
        log.error("%s task failed (%s): %s: %s", kind, what, exc.__class__.__name__, exc)
        if log.isEnabledFor(logging.INFO):
            import traceback

            tb = "".join(traceback.format_tb(f.traceback())) if f.traceback() is not None else ""
            log.info("task %s failed on the worker:\n%s", f.key, tb.rstrip() or "(no traceback)")
        if kind == "frames":
            self.failed_units.add(name)
            self.failed_stims.update(s.id for s in self.by_unit.get(name, []))
        else:
            self.failed_stims.add(name)

    def on_frames(self, name: str, frames: list, res: dict) -> bool:
        """Record a finished chunk; True when it completed its unit."""
        for i, path, sha in res["frames"]:
            self.manifest.add({"kind": "frame", "unit": name, "frame": i, "path": os.path.relpath(path, self.out),
                               "sha256": sha, "inputs": self.plan.units[name].inputs_sha256,
                               "variant": res["variant"], "threads": res["threads"]})
            self.frame_sha[name][i] = sha
        self.variants[name].add(res["variant"])
        self.rendered += len(res["frames"])
        self.loads += res["loads"]
        self.timings.append({k: res[k] for k in ("pid", "t_load", "t_render", "t_write", "t_task", "wall")}
                            | {"n": len(res["frames"])})
        self.event("frames", res)
        self.remaining[name] -= len(frames)
        return self.remaining[name] == 0 and name not in self.failed_units

    def on_stimulus(self, name: str, inputs: str, res: dict) -> None:
        s = next(s for s in self.plan.stimuli if s.id == name)
        rec = {"kind": "stimulus", "id": name, "path": f"stimuli/{name}.{self.ext}", "sha256": res["sha256"],
               "sidecar": f"stimuli/{name}.json", "sidecar_sha256": res["sidecar_sha256"], "inputs": inputs,
               "frame_count": res["frames"]}
        self.manifest.add(rec)
        self.done_stims[name] = rec
        self.mux_timings.append({k: res[k] for k in ("pid", "t_task", "wall")} | {"id": name})
        self.event("stimulus", res | {"unit": s.unit})
        self.discard_frames(s.unit)

    def retried(self) -> int:
        from render.farm import worker as W

        if not self.counting:
            return 0
        try:
            starts = self.client.run_on_scheduler(W.attempts_on_scheduler)
        except Exception as exc:  # noqa: BLE001
            log.warning("could not read the attempt counts from the scheduler (%s)", exc)
            return 0
        return sum(n - 1 for k, n in starts.items() if f"-{self.run_id}-" in k and n > 1)

    # -- the run -----------------------------------------------------------------------
    def run(self) -> dict:
        from distributed import as_completed
        from tqdm import tqdm

        self.register_plugins()
        link = dashboard(self.client)
        log.info("running on %s; dashboard %s", self.desc, link)
        self.event("start", {"cluster": self.desc, "dashboard": link})
        todo = self.missing_frames()
        n_render = sum(len(v) for v in todo.values())
        log.info("%d units, %d frames to render, %d verified frames skipped, %d stimuli",
                 len(self.plan.units), n_render, self.skipped, len(self.plan.stimuli))
        bar_f = tqdm(total=n_render, desc="frames", unit="frame", disable=not self.progress, position=0)
        bar_s = tqdm(total=len(self.plan.stimuli), desc="stimuli", unit="stim", disable=not self.progress,
                     position=1)
        t_submit, wall_submit = time.perf_counter(), time.time()
        t_frames_done, wall_frames_done = t_submit, wall_submit
        ac = as_completed()
        self.submit_frames(todo, ac)
        for uid, miss in todo.items():
            if not miss:
                self.unit_ready(uid, ac, bar_s)
        self.remaining = {uid: len(m) for uid, m in todo.items()}
        for f in ac:
            kind, name, extra = self.futures.pop(f.key)
            if f.status != "finished":
                self.on_failure(f, kind, name, extra)
                f.release()
                continue
            res = f.result()
            f.release()
            if kind == "frames":
                bar_f.update(len(res["frames"]))
                t_frames_done, wall_frames_done = time.perf_counter(), time.time()
                if self.on_frames(name, extra, res):
                    self.unit_ready(name, ac, bar_s)
            else:
                self.on_stimulus(name, extra, res)
                bar_s.update(1)
        bar_f.close()
        bar_s.close()
        failed = len(self.failed_stims)
        if not self.job.exr:
            with contextlib.suppress(OSError):
                (self.out / "frames").rmdir()  # when empty: every unit's frames are gone
        if failed == 0:
            write_stimulus_list(self.job, self.plan, self.done_stims)
        return {"stimuli": len(self.done_stims), "muxed_stimuli": len(self.mux_timings),
                "rendered_frames": self.rendered, "skipped_frames": self.skipped,
                "retried": self.retried(), "failed": failed, "seconds": round(time.perf_counter() - self.t0, 3),
                "renderer_loads": self.loads, "cluster": self.desc, "dashboard": dashboard(self.client),
                "failed_stimuli": sorted(self.failed_stims), "chunks": self.timings, "muxes": self.mux_timings,
                "frames_seconds": round(t_frames_done - t_submit, 3), "frames_wall": (wall_submit, wall_frames_done)}


def _sidecar_meta(job, plan, s, variants) -> dict:
    """What the stimulus's sidecar (:mod:`render.sidecar`) takes from the job: ``inputs`` (as
    ``avstim render`` records them), ``job`` (what only the farm knows), ``seeds``, ``variant``."""
    from render.frames import frame_seed_rule
    from render.output import display_profile

    u = plan.units[s.unit]
    jobinfo = {"name": job.name, "id": s.id, "stimulus": s.stimulus, "unit": s.unit,
               "conditions": _jsonable(s.condition), "audio_align": job.audio_align,
               "mix_gain_db": round(s.gain_db, 6), "words": _words(s.words), "video_words": _words(s.video_words),
               "face_sha256": plan.face_sha256, "frames_dir": f"frames/{s.unit}" if job.exr else None,
               "display": job.display}
    if job.speech_level_dbfs is not None:  # only when set: older outputs keep their inputs hash
        jobinfo["speech_level_dbfs"] = float(job.speech_level_dbfs)
    inputs = {"audio": f"mixed by job {job.name} for stimulus {s.id} (conditions in 'job')",
              "audio_sha256": s.audio_sha256, "track": u.motion_source, "face": str(plan.face_path),
              "scene": plan.spec, "materials": plan.materials, "display": display_profile(job.display_spec).describe(),
              "bits": 8, "eyes": u.eyes, "denoise": plan.denoise}
    if job.exr_half:  # as avstim render records it: the video is made from the half-rounded frames
        inputs["exr_half"] = True
    return {"inputs": inputs, "job": jobinfo, "variant": ", ".join(variants) if variants else None,
            "seeds": frame_seed_rule(plan.spec, "render.frames.frame_seed(unit, frame)", unit=s.unit)}


def _jsonable(values: dict) -> dict:
    return {k: (str(v) if isinstance(v, float) and math.isinf(v) else v) for k, v in values.items()}


def _words(words) -> list[dict]:
    return [{"label": w, "onset_s": a, "offset_s": b} for w, a, b in words]


def write_stimulus_list(job, plan, done: dict) -> None:
    """``stimuli.csv`` (one row per stimulus of the design, PsychoPy conditions file: stale files of removed
    conditions are never listed) and ``stimuli.json``; each row names the audio heard and the face and motion
    (:func:`render.farm.plan.sources`)."""
    rows = []
    for s in plan.stimuli:
        rec = done[s.id]
        duration = len(s.audio) / s.sample_rate
        row = {"file": rec["path"], "id": s.id, "stimulus": s.stimulus, **_jsonable(s.condition),
               **planmod.sources(job, plan, s), "audio_align": job.audio_align, "duration_s": round(duration, 6),
               "frame_count": s.n_frames, "fps": job.fps, "mix_gain_db": round(s.gain_db, 6), "sha256": rec["sha256"],
               "words": _words(s.words)}
        rows.append(row)
    n_words = max((len(r["words"]) for r in rows), default=0)
    fields = [k for k in rows[0] if k != "words"] + ["n_words"]
    for k in range(1, n_words + 1):
        fields += [f"word{k}", f"word{k}_onset_s", f"word{k}_offset_s"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        flat = {k: v for k, v in r.items() if k != "words"}
        flat["n_words"] = len(r["words"])
        for k, wd in enumerate(r["words"], start=1):
            flat.update({f"word{k}": wd["label"], f"word{k}_onset_s": wd["onset_s"],
                         f"word{k}_offset_s": wd["offset_s"]})
        w.writerow(flat)
    _atomic_write(job.out / "stimuli.csv", buf.getvalue())
    _atomic_write(job.out / "stimuli.json", json.dumps({"format": "avstim-stimuli/1", "job": job.name,
                                                         "stimuli": rows}, indent=1, sort_keys=True) + "\n")
