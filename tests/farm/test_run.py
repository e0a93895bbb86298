"""End-to-end farm runs on a real Dask LocalCluster with tiny real Mitsuba renders."""

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from render.farm.runner import SUMMARY_KEYS, run_job
from render.video import verify


N_FRAMES = 10  # 0.4 s at 25 fps
N_UNITS = 2  # head from_f0 / none; snr and offset reuse the frames


def test_2x2x2_job_makes_8_verified_stimuli_and_a_matching_list(reference):
    from render.cli import main

    job, summary, hashes = reference
    out = job.parent / "out"
    assert summary["stimuli"] == 8 and summary["failed"] == 0
    assert summary["rendered_frames"] == N_UNITS * N_FRAMES and summary["skipped_frames"] == 0
    rows = list(csv.DictReader(open(out / "stimuli.csv")))
    assert len(rows) == 8
    assert sorted(p.name for p in (out / "stimuli").glob("*.mp4")) == sorted(Path(r["file"]).name for r in rows)
    combos = {(r["head"], r["snr_db"], r["av_offset_ms"]) for r in rows}
    assert combos == {(h, s, o) for h in ("from_f0", "none") for s in ("inf", "0.0") for o in ("0.0", "120.0")}
    for r in rows:
        video = out / r["file"]
        side = json.loads(video.with_suffix(".json").read_text())
        problems, facts = verify(video, audio_samples=side["audio_samples"], sample_rate=side["audio_sample_rate"],
                                 fps=side["fps"])
        assert problems == []
        assert int(r["frame_count"]) == facts["frames"] == N_FRAMES
        assert float(r["duration_s"]) == pytest.approx(facts["audio_samples"] / facts["sample_rate"])
        assert side["conditions"]["head"] == r["head"] and str(side["conditions"]["snr_db"]) in (r["snr_db"], "inf")
        assert r["sha256"] == side["outputs"][video.name] == hashlib.sha256(video.read_bytes()).hexdigest()
        assert main(["verify", str(video)]) == 0
    listing = json.loads((out / "stimuli.json").read_text())
    assert [s["id"] for s in listing["stimuli"]] == [r["id"] for r in rows]
    assert not list(out.rglob(".tmp-*"))


def test_rerun_skips_everything(reference, tmp_path, cluster_client, farm):
    job, _, hashes = reference
    job2 = farm.copy_job(job, tmp_path / "again")
    events = []
    s = run_job(job2, client=cluster_client, on_event=lambda k, i: events.append(k))
    assert s["rendered_frames"] == 0 and s["skipped_frames"] == N_UNITS * N_FRAMES
    assert "stimulus" not in events  # nothing muxed again
    farm.assert_same(farm.output_hashes(job2.parent / "out"), hashes)
    assert all(hashlib.sha256(p.read_bytes()).digest() == hashlib.sha256((job.parent / "out" / p.relative_to(
        job2.parent / "out")).read_bytes()).digest() for p in (job2.parent / "out" / "stimuli").iterdir())


def test_corrupt_frame_and_video_are_redone_alone(reference, tmp_path, cluster_client, farm):
    job, _, hashes = reference
    job2 = farm.copy_job(job, tmp_path / "corrupt")
    out = job2.parent / "out"
    frame = sorted((out / "frames").rglob("000003.exr"))[0]
    data = bytearray(frame.read_bytes())
    data[len(data) // 2] ^= 0xFF
    frame.write_bytes(bytes(data))
    video = sorted((out / "stimuli").glob("*.mp4"))[5]
    video.write_bytes(video.read_bytes()[:-100])
    muxed = []
    s = run_job(job2, client=cluster_client, on_event=lambda k, i: muxed.append(i["id"]) if k == "stimulus" else None)
    assert s["rendered_frames"] == 1 and s["skipped_frames"] == N_UNITS * N_FRAMES - 1
    got = farm.output_hashes(out)
    key = str(frame.relative_to(out))
    if got[key] == hashes[key]:
        # the re-rendered frame is bit-identical, so only the truncated video is muxed again
        assert muxed == [video.stem]
    else:
        assert video.stem in muxed
    farm.assert_same(got, hashes)


def test_killed_worker_job_finishes_identical(reference, tmp_path, cluster_client, arctic, farm):
    _, _, hashes = reference
    job = farm.make_job(tmp_path / "kill", arctic, chunk=2)
    pids = cluster_client.run(os.getpid)
    killed = []

    def on_event(kind, info):
        if kind == "frames" and not killed:
            busy = [w for w, keys in cluster_client.processing().items() if keys]
            victim = busy[0] if busy else next(iter(pids))
            os.kill(pids[victim], signal.SIGKILL)
            killed.append(victim)

    s = run_job(job, client=cluster_client, on_event=on_event)
    assert killed and s["failed"] == 0 and s["stimuli"] == 8
    assert s["retried"] >= 1
    assert not list((job.parent / "out").rglob(".tmp-*")), "a dead worker's temp file was left behind"
    farm.assert_same(farm.output_hashes(job.parent / "out"), hashes)
    cluster_client.wait_for_workers(2, timeout=60)


def test_sigkilled_driver_rerun_renders_only_missing_frames(reference, tmp_path, cluster_client, arctic, farm):
    from render.farm.manifest import Manifest

    _, _, hashes = reference
    job = farm.make_job(tmp_path / "driver", arctic, chunk=1)
    manifest = job.parent / "out" / "manifest.jsonl"
    env = dict(os.environ, AVSTIM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "render.cli", "farm", "run", str(job), "--workers", "1", "--quiet"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if manifest.is_file() and manifest.read_text().count('"kind": "frame"') >= 3:
                break
            assert proc.poll() is None, "the driver finished before it could be killed"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    m = Manifest(manifest)
    m.close()
    done = sum(1 for k in m.records if k[0] == "frame")
    assert 3 <= done < N_UNITS * N_FRAMES
    s = run_job(job, client=cluster_client)
    assert s["rendered_frames"] == N_UNITS * N_FRAMES - done and s["skipped_frames"] == done
    farm.assert_same(farm.output_hashes(job.parent / "out"), hashes)


def test_one_worker_chunk_1_loads_the_scene_once_and_matches(reference, tmp_path, arctic, farm):
    _, _, hashes = reference
    job = farm.make_job(tmp_path / "w1", arctic, chunk=1)
    s = run_job(job, workers=1)
    assert s["renderer_loads"] == 1 and len(s["chunks"]) == N_UNITS * N_FRAMES
    assert len({c["pid"] for c in s["chunks"]}) == 1
    farm.assert_same(farm.output_hashes(job.parent / "out"), hashes)


def test_cli_two_workers_chunk_7_json_summary_matches(reference, tmp_path, arctic, farm):
    from render.cli import main

    _, _, hashes = reference
    job = farm.make_job(tmp_path / "w2", arctic, chunk=4)
    summary = tmp_path / "summary.json"
    assert main(["farm", "run", str(job), "--workers", "2", "--chunk-frames", "7", "--quiet",
                 "--json", str(summary)]) == 0
    s = json.loads(summary.read_text())
    assert set(s) == set(SUMMARY_KEYS)
    assert s["stimuli"] == 8 and s["rendered_frames"] == N_UNITS * N_FRAMES and s["failed"] == 0
    farm.assert_same(farm.output_hashes(job.parent / "out"), hashes)


def test_slurm_without_dask_jobqueue_is_a_clear_error(tmp_path, arctic, capsys, farm):
    pytest.importorskip("distributed")
    try:
        import dask_jobqueue  # noqa: F401
        pytest.skip("dask-jobqueue is installed")
    except ImportError:
        pass
    from render.cli import main

    job = farm.make_job(tmp_path / "slurm", arctic)
    assert main(["farm", "run", str(job), "--slurm", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "dask-jobqueue" in err and "pip install" in err
    assert not (job.parent / "out").exists()


def _diff(a, b):
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
