"""``farm run --slurm`` with a fake ``sbatch`` / ``squeue`` / ``scancel`` on PATH (shell scripts
that record what they get): a missing tool, an unreachable controller or a refused submission
is one line and exit 2 before any lock or manifest exists; ``[job.slurm]`` and the
``--slurm-*`` flags reach the job script dask-jobqueue submits."""

import importlib.util
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from render.errors import AvstimError

# the tests that start a SLURMCluster (dask-jobqueue is in the 'test' and 'slurm' extras)
jobqueue = pytest.mark.skipif(importlib.util.find_spec("dask_jobqueue") is None, reason="dask-jobqueue not installed")

REPO = Path(__file__).resolve().parents[2]

SBATCH_OK = """#!/bin/sh
# record the job script, answer like sbatch (its pid as the job id: the jobs are submitted at once)
cp "$1" "$SLURM_RECORD/job-$$.sh"
echo "Submitted batch job $$"
"""
SBATCH_REFUSES = """#!/bin/sh
cp "$1" "$SLURM_RECORD/job-refused.sh"
echo "sbatch: error: Batch job submission failed: Invalid qos specification" >&2
exit 1
"""
SQUEUE_OK = "#!/bin/sh\nexit 0\n"
SQUEUE_DOWN = """#!/bin/sh
echo "slurm_load_jobs error: Unable to contact slurm controller (connect failure)" >&2
exit 1
"""
SCANCEL = """#!/bin/sh
echo "$@" >> "$SLURM_RECORD/scancel"
"""

SLURM_TABLE = """
[job.slurm]
queue = "cpu"
account = "lab123"
qos = "short"
walltime = "01:30:00"
memory = "6GB"
cores = 3
job_extra_directives = ["--constraint=avx2"]
"""


def _fake_bin(tmp_path: Path, **scripts) -> Path:
    """A folder holding the given fake commands (name=script text); the records go to tmp_path/record."""
    b = tmp_path / "bin"
    b.mkdir(exist_ok=True)
    (tmp_path / "record").mkdir(exist_ok=True)
    for name, text in scripts.items():
        p = b / name
        p.write_text(text)
        p.chmod(p.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return b


def _env(tmp_path: Path, path: str) -> dict:
    return dict(os.environ, PATH=path, SLURM_RECORD=str(tmp_path / "record"), AVSTIM_THREADS="1",
                PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))


def _farm_run(job: Path, env: dict, *extra: str) -> subprocess.CompletedProcess:
    """``avstim farm run JOB --slurm`` as its own process; 120 s is far more than a refusal needs
    (before the fix a failed submission left the run waiting for workers forever)."""
    return subprocess.run([sys.executable, "-m", "render.cli", "farm", "run", str(job), "--slurm", "--quiet",
                           "--workers", "2", "--slurm-memory", "2GB", *extra], env=env, capture_output=True, text=True,
                          timeout=120, cwd=job.parent)


def _assert_nothing_written(job: Path) -> None:
    out = job.parent / "out"
    assert not (out / ".lock").exists() and not (out / "manifest.jsonl").exists()
    assert not out.exists(), sorted(p.name for p in out.rglob("*"))


SYSTEM_PATH = os.environ.get("PATH", "/usr/bin:/bin")

FAILURES = [
    # (fake commands, PATH beyond the fakes, what the one line must say)
    ({"squeue": SQUEUE_OK, "scancel": SCANCEL}, "", r"--slurm: 'sbatch' not found on PATH"),
    ({"sbatch": SBATCH_OK, "scancel": SCANCEL}, "", r"--slurm: 'squeue' not found on PATH"),
    ({"sbatch": SBATCH_OK, "squeue": SQUEUE_DOWN, "scancel": SCANCEL}, SYSTEM_PATH,
     r"controller did not answer \('squeue' exited 1: slurm_load_jobs error: Unable to contact"),
    ({"sbatch": SBATCH_REFUSES, "squeue": SQUEUE_OK, "scancel": SCANCEL}, SYSTEM_PATH,
     r"not submitted \(sbatch exited 1: sbatch: error: Batch job submission failed: Invalid qos specification\)"),
]


@jobqueue
@pytest.mark.parametrize("fakes,path,match", FAILURES, ids=["no-sbatch", "no-squeue", "controller-down", "refused"])
def test_slurm_failure_is_one_line_exit_2_before_any_lock_or_manifest(tmp_path, arctic, farm, fakes, path, match):
    import re

    job = farm.make_job(tmp_path / "job", arctic)
    b = _fake_bin(tmp_path, **fakes)
    p = _farm_run(job, _env(tmp_path, os.pathsep.join(x for x in (str(b), path) if x)))
    err = "\n".join(farm.own_lines(p.stderr))
    assert p.returncode == 2, err[-3000:]
    assert len(err.splitlines()) == 1 and err.startswith("avstim: error: "), err[-3000:]
    assert re.search(match, err), err
    _assert_nothing_written(job)
    if "not submitted" in match:
        assert (tmp_path / "record" / "job-refused.sh").is_file()  # sbatch was really asked


@jobqueue
def test_slurm_without_memory_is_refused_before_planning(tmp_path, arctic, farm, monkeypatch, capsys):
    import dask
    import dask_jobqueue  # noqa: F401 - its config defaults in place before dask.config.set (which restores)

    from render.cli import main

    job = farm.make_job(tmp_path / "job", arctic)
    monkeypatch.setenv("PATH", str(_fake_bin(tmp_path, sbatch=SBATCH_OK, squeue=SQUEUE_OK, scancel=SCANCEL)))
    with dask.config.set({"jobqueue.slurm.memory": None}):
        assert main(["farm", "run", str(job), "--slurm", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no memory per SLURM job" in err and "--slurm-memory" in err, err
    assert not list((tmp_path / "record").iterdir())  # nothing submitted
    _assert_nothing_written(job)


@jobqueue
def test_slurm_table_and_flags_reach_the_job_script_and_jobs_are_cancelled(tmp_path, arctic, farm, monkeypatch):
    from render.farm.runner import open_client, slurm_settings
    from render.farm.spec import load_job

    job = farm.make_job(tmp_path / "job", arctic)
    job.write_text(job.read_text().replace("[[stimulus]]", SLURM_TABLE.strip() + "\n\n[[stimulus]]"))
    b = _fake_bin(tmp_path, sbatch=SBATCH_OK, squeue=SQUEUE_OK, scancel=SCANCEL)
    for k, v in _env(tmp_path, f"{b}{os.pathsep}{SYSTEM_PATH}").items():
        monkeypatch.setenv(k, v)
    spec = load_job(job)
    assert spec.slurm["qos"] == "short" and spec.slurm["cores"] == 3
    opts = slurm_settings(spec.slurm, {"queue": "gpu", "job_extra_directives": ["--gres=gpu:1"], "memory": None})
    with open_client(slurm=True, slurm_options=opts, workers=2) as (client, desc):
        scripts = sorted((tmp_path / "record").glob("job-*.sh"))
        assert len(scripts) == 2, scripts  # both jobs submitted before open_client yields
        assert desc == "SLURM (2 jobs x 3 worker processes)"
    text = scripts[0].read_text()
    for line in ("#SBATCH -p gpu", "#SBATCH -A lab123", "#SBATCH -t 01:30:00", "#SBATCH --cpus-per-task=3",
                 "#SBATCH --constraint=avx2", "#SBATCH --gres=gpu:1", "#SBATCH --qos=short",
                 "export AVSTIM_THREADS=1"):
        assert line in text.splitlines(), (line, text)
    assert "#SBATCH -p cpu" not in text  # the flag wins over [job.slurm]
    assert "--nthreads 1" in text and "--nworkers 3" in text, text  # single-threaded workers, 3 per job
    assert "--mem=" in text
    cancelled = (tmp_path / "record" / "scancel").read_text().split()
    assert sorted(cancelled) == sorted(p.stem[4:] for p in scripts)  # closing the cluster cancels its jobs


def test_unset_slurm_keys_are_left_to_the_sites_dask_jobqueue_config():
    import dask

    from render.farm.runner import slurm_kwargs

    assert slurm_kwargs({"memory": None, "walltime": "02:00:00", "queue": None}) == {
        "walltime": "02:00:00", "cores": 1, "processes": 1}
    with dask.config.set({"jobqueue.slurm.cores": 8, "jobqueue.slurm.processes": 8,
                          "jobqueue.slurm.job-extra-directives": ["--exclusive"]}):
        assert slurm_kwargs({"memory": "16GB"}) == {"memory": "16GB", "cores": 8, "processes": 8}
        assert slurm_kwargs({"qos": "long"})["job_extra_directives"] == ["--exclusive", "--qos=long"]
    with dask.config.set({"jobqueue.slurm.cores": 8, "jobqueue.slurm.processes": None}):
        assert slurm_kwargs({}) == {"cores": 8, "processes": 8}  # one single-threaded worker per core
    assert slurm_kwargs({"cores": 2}) == {"cores": 2, "processes": 2}
    assert slurm_kwargs({"processes": 4}) == {"cores": 4, "processes": 4}


BAD_TABLES = [
    ('qos = "a b"', r"job\.toml:\d+: \[job\.slurm\] qos: 'a b' \(str\) is not a SLURM QOS name"),
    ("cores = 0", r"\[job\.slurm\] cores: 0 \(int\) is not a positive integer"),
    ('memory = "lots"', r"\[job\.slurm\] memory: 'lots' \(str\) is not a memory size"),
    ('walltime = "1h"', r"\[job\.slurm\] walltime: '1h' \(str\) is not an sbatch time limit"),
    ('job_extra_directives = "--gres=gpu:1"', r"job_extra_directives: .* is not a list of sbatch options"),
    ('job_extra_directives = ["#SBATCH --gres=gpu:1"]', r"job_extra_directives: .* each starting with \"-\""),
    ("cores = 4\nprocesses = 2", r"\[job\.slurm\] processes: cores = 4 with processes = 2 gives each Dask worker "
                                 r"2 threads.*set processes = cores"),
    ('partition = "cpu"', r"\[job\.slurm\] partition: unknown key 'partition'.*valid keys: job_extra_directives"),
]


@pytest.mark.parametrize("body,match", BAD_TABLES)
def test_bad_slurm_table_is_a_line_precise_error(tmp_path, arctic, farm, body, match):
    from render.farm.spec import load_job

    job = farm.make_job(tmp_path / "job", arctic)
    job.write_text(job.read_text().replace("[[stimulus]]", f"[job.slurm]\n{body}\n\n[[stimulus]]"))
    with pytest.raises(AvstimError, match=match) as e:
        load_job(job)
    line = int(str(e.value).split(":")[1])
    assert job.read_text().splitlines()[line - 1].split("=")[0].strip() in body


BAD_FLAGS = [
    ({"walltime": "soon"}, r"--slurm-walltime: 'soon' is not an sbatch time limit"),
    ({"cores": 0}, r"--slurm-cores: 0 is not a positive integer"),
    ({"job_extra_directives": ["gres=gpu:1"]}, r"--slurm-directive: \['gres=gpu:1'\] is not a list of sbatch"),
    ({"cores": 4, "processes": 2}, r"cores = 4, processes = 2 .* gives each Dask worker 2 threads.*"
                                   r"--slurm-processes 4"),
]


@pytest.mark.parametrize("cli,match", BAD_FLAGS)
def test_bad_slurm_flags_are_one_line_errors(cli, match):
    from render.farm.runner import slurm_kwargs, slurm_settings

    with pytest.raises(AvstimError, match=match):
        slurm_kwargs(slurm_settings({}, cli))


SBATCH_RUNS = """#!/bin/sh
# run the job script here, in the background, as SLURM would on a node
cp "$1" "$SLURM_RECORD/job-$$.sh"
nohup sh "$SLURM_RECORD/job-$$.sh" > "$SLURM_RECORD/log-$$.txt" 2>&1 &
echo $! > "$SLURM_RECORD/pid-$$"
echo "Submitted batch job $$"
"""
SCANCEL_KILLS = """#!/bin/sh
echo "$@" >> "$SLURM_RECORD/scancel"
for id in "$@"; do kill "$(cat "$SLURM_RECORD/pid-$id")" 2>/dev/null; done
exit 0
"""


@jobqueue
def test_fake_slurm_that_runs_its_job_scripts_renders_the_job_identically(reference, tmp_path, arctic, farm):
    """The whole path: [job.slurm] + flags -> job script -> workers it starts -> the same outputs
    as a local run, and the job cancelled at the end."""
    _, _, hashes = reference
    job = farm.make_job(tmp_path / "job", arctic)
    job.write_text(job.read_text().replace("[[stimulus]]", '[job.slurm]\nmemory = "2GB"\ncores = 2\n\n[[stimulus]]'))
    b = _fake_bin(tmp_path, sbatch=SBATCH_RUNS, squeue=SQUEUE_OK, scancel=SCANCEL_KILLS)
    env = _env(tmp_path, f"{b}{os.pathsep}{SYSTEM_PATH}")
    p = subprocess.run([sys.executable, "-m", "render.cli", "farm", "run", str(job), "--slurm", "--workers", "1",
                        "--slurm-directive=--constraint=avx2", "--quiet"], env=env, capture_output=True, text=True,
                       timeout=300, cwd=job.parent)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "8 stimuli" in p.stdout and "frames rendered 20" in p.stdout, p.stdout
    scripts = list((tmp_path / "record").glob("job-*.sh"))
    assert len(scripts) == 1
    text = scripts[0].read_text()
    assert "#SBATCH --constraint=avx2" in text and "#SBATCH --cpus-per-task=2" in text and "--nworkers 2" in text
    assert (tmp_path / "record" / "scancel").read_text().split() == [scripts[0].stem[4:]]
    farm.assert_same(farm.output_hashes(job.parent / "out"), hashes)
