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
    scheduler, or SLURM workers via dask-jobqueue.  Yields (client, description)."""
    from distributed import Client, LocalCluster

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
        try:
            yield client, f"scheduler {scheduler}"
        finally:
            client.close()
        return
    if slurm:
        SLURMCluster = _slurm_cluster_class()
        try:
            cluster = SLURMCluster(**slurm_kwargs(slurm_options),
                                   job_script_prologue=[f"export {k}={v}" for k, v in env.items()])
        except ValueError as exc:  # dask-jobqueue: a setting neither given nor in the site's config
            raise AvstimError(f"SLURM cluster: {exc}; pass it (--slurm-memory, --slurm-walltime, ...) or set it "
                              "under jobqueue.slurm in the site's dask config") from None
        cluster.scale(jobs=workers or 2)
        desc = f"SLURM ({workers or 2} jobs)"
    else:
        n = workers or max(1, min(2, os.cpu_count() or 1))
        # the workers' own logs (a failed task's full Task(...) dump) only with --verbose; the
        # driver logs one line per failed task
        quiet = logging.getLogger().getEffectiveLevel() > logging.INFO
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=env,
                               dashboard_address=":0", silence_logs=logging.CRITICAL if quiet else logging.ERROR)
        desc = f"local cluster ({n} worker processes x 1 thread)"
    client = Client(cluster)
    nanny = logging.getLogger("distributed.nanny")
    nanny.addFilter(_quiet_shutdown)
    try:
        yield client, desc
    finally:
        client.close()
        cluster.close()
        nanny.removeFilter(_quiet_shutdown)


def _quiet_shutdown(record: logging.LogRecord) -> bool:
    """Drop the nanny's "Worker process still alive after 4.0 seconds, killing" while the farm
    closes its own cluster after the work is done (seen on a loaded machine): the kill is
    expected then and the warning would read as a failure."""
    return not str(record.msg).startswith("Worker process still alive after")


def slurm_kwargs(options: dict | None) -> dict:
    """dask-jobqueue ``SLURMCluster`` keywords: the options that were set; the rest is left to the
    site's dask-jobqueue config (``jobqueue.slurm.*``).  ``cores`` / ``processes`` default to 1
    (one single-threaded render worker per job: bit-identical frames, see render.farm.worker) only
    where the config has no value either."""
    import dask

    kw = {k: v for k, v in (options or {}).items() if v is not None}
    for key in ("cores", "processes"):
        if key not in kw and dask.config.get(f"jobqueue.slurm.{key}", None) is None:
            kw[key] = 1
    return kw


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
    if slurm:
        _slurm_cluster_class()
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
