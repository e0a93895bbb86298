"""End-to-end farm runs on a real Dask LocalCluster with tiny real Mitsuba renders."""

import csv
import hashlib
import json
import os
import re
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
    assert summary["stimuli"] == 8 and summary["muxed_stimuli"] == 8 and summary["failed"] == 0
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
        cond = side["job"]["conditions"]
        assert cond["head"] == r["head"] and str(cond["snr_db"]) in (r["snr_db"], "inf")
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
    assert "stimulus" not in events and s["muxed_stimuli"] == 0  # nothing muxed again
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
    table = sorted((out / "stimuli").glob("*_mouth.csv"))[2]  # a file the sidecar lists, gone: muxed again
    assert not table.name.startswith(video.stem + "_")
    table.unlink()
    muxed = []
    s = run_job(job2, client=cluster_client, on_event=lambda k, i: muxed.append(i["id"]) if k == "stimulus" else None)
    assert s["rendered_frames"] == 1 and s["skipped_frames"] == N_UNITS * N_FRAMES - 1
    got = farm.output_hashes(out)
    key = str(frame.relative_to(out))
    stem = table.name[: -len("_mouth.csv")]
    if got[key] == hashes[key]:
        # the re-rendered frame is bit-identical, so only the truncated video and the stimulus
        # whose mouth table was deleted are muxed again
        assert sorted(muxed) == sorted([video.stem, stem])
    else:
        assert video.stem in muxed and stem in muxed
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


ONE = """\
[job]
out = "out"
width = 32
height = 24
spp = 1
face_method = "linear"
head_method = "linear"
{extra}

[[stimulus]]
id = "arctic"
audio = "speech.wav"

[conditions]
head = ["none"]
{conditions}
"""


def _one_job(farm, root, arctic, extra="", conditions=""):
    return farm.make_job(root, arctic, text=ONE.format(extra=extra, conditions=conditions))


def test_archive_preset_with_a_lut_display_is_bit_exact_to_its_frames(tmp_path, cluster_client, arctic, farm):
    """video_preset = "archive" used to fail every mux ('no reference frames given'); the
    FFV1 video must decode to exactly the display frames of its EXR frames under the LUT."""
    import numpy as np

    from render.cli import main
    from render.farm.spec import load_job
    from render.exr import read_exr
    from render.output import display_profile, to_display
    from scenes import presets

    job = _one_job(farm, tmp_path / "arch", arctic, extra='video_preset = "archive"\ndisplay = "lut:lut.txt"')
    (job.parent / "lut.txt").write_text("".join(f"{v / 10:.1f} {0.1 + 100 * (v / 10) ** 2.2:.4f}\n" for v in range(11)))
    s = run_job(job, client=cluster_client)
    assert s["failed"] == 0 and s["stimuli"] == 1
    out = job.parent / "out"
    video = out / "stimuli" / "arctic.mkv"
    side = json.loads(video.with_suffix(".json").read_text())
    assert side["job"]["display"] == "lut:lut.txt" and side["display"]["profile"] == "lut"
    assert len(side["frame_sha256"]) == N_FRAMES
    j = load_job(job)
    spec = presets.get(j.scene, width=j.width, height=j.height, spp=j.spp, fps=j.fps)
    white = float(presets.reference_white(spec).mean())
    lut = display_profile(f"lut:{job.parent / 'lut.txt'}")
    exrs = sorted((out / "frames" / "arctic_head-none").glob("*.exr"))
    rgb = [(lambda im: im[0] if isinstance(im, tuple) else im)(read_exr(p)) for p in exrs]
    want = [to_display(x, white=white, display=lut)[0] for x in rgb]
    problems, facts = verify(video, audio_samples=side["audio_samples"], sample_rate=side["audio_sample_rate"],
                             fps=side["fps"], reference=want)
    assert problems == [] and facts["bit_exact"] and facts["vcodec"] == "ffv1"
    srgb = [to_display(x, white=white, display="srgb")[0] for x in rgb]
    assert any(not np.array_equal(a, b) for a, b in zip(want, srgb)), "the LUT was not applied"
    assert main(["verify", str(video)]) == 0  # 'avstim verify' checks it against the sidecar's frame hashes


def test_resources_no_local_worker_offers_fail_fast(tmp_path, arctic, farm):
    """resources = { GPU = 1 } on the local cluster used to wait at frames 0% forever."""
    job = _one_job(farm, tmp_path / "gpu", arctic, extra="resources = { GPU = 1 }")
    env = dict(os.environ, AVSTIM_THREADS="1", OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-m", "render.cli", "farm", "run", str(job), "--quiet"], env=env,
                       capture_output=True, text=True, timeout=120)  # a hang fails here
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1, p.stderr
    assert f"{job.resolve()}:8: [job] resources = {{GPU=1}}" in err[0]
    assert "--resources GPU=1" in err[0] and "--scheduler tcp://" in err[0]
    assert not (job.parent / "out").exists()


def test_resources_no_worker_of_a_given_cluster_offers_fail_fast(tmp_path, cluster_client, arctic, farm):
    import threading

    from render.errors import AvstimError

    job = _one_job(farm, tmp_path / "gpu2", arctic, extra="resources = { GPU = 1 }")
    got = []
    t = threading.Thread(target=lambda: got.append(_raised(lambda: run_job(job, client=cluster_client))), daemon=True)
    t.start()
    t.join(120)
    assert not t.is_alive(), "run_job waited for workers with a GPU resource"
    assert isinstance(got[0], AvstimError), got
    assert re.search(r"none of the 2 workers of the given client offers them \(they offer: no resources\)",
                     str(got[0]))
    assert not (job.parent / "out").exists()


def _raised(fn):
    try:
        fn()
    except Exception as exc:  # noqa: BLE001 - the test inspects it
        return exc
    return None


@pytest.mark.parametrize("address", ["nonsense", "tcp://host", "tcp://host:port", ""])
def test_bad_scheduler_address_is_a_clear_error(tmp_path, arctic, capsys, farm, address):
    from render.cli import main

    job = _one_job(farm, tmp_path / "sched", arctic)
    assert main(["farm", "run", str(job), "--scheduler", address, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("avstim: error: --scheduler ")
    assert "tcp://HOST:PORT" in err[0] and "8786" in err[0]
    assert not (job.parent / "out").exists()


@pytest.mark.parametrize("where,match", [
    ("afile/s.json", r"--json .*afile/s.json: .*afile is a file, not a folder"),
    (".", r"--json .*: is an existing folder; pass a file path such as .*summary.json"),
])
def test_unwritable_json_summary_fails_before_rendering(tmp_path, arctic, capsys, farm, where, match):
    from render.cli import main

    job = _one_job(farm, tmp_path / "js", arctic)
    (tmp_path / "afile").write_text("x")
    assert main(["farm", "run", str(job), "--quiet", "--json", str(tmp_path / where)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not (job.parent / "out").exists()  # nothing rendered


def test_quiet_failed_task_prints_one_line(tmp_path, arctic, farm):
    """A failing task used to dump ~17 lines of Dask 'Compute Failed' / Task(...) per attempt."""
    job = _one_job(farm, tmp_path / "fail", arctic)
    (job.parent / "out" / "stimuli" / "arctic.mp4").mkdir(parents=True)  # the video cannot be published
    env = dict(os.environ, AVSTIM_THREADS="1", OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-m", "render.cli", "farm", "run", str(job), "--quiet", "--workers", "1"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    err = farm.own_lines(p.stderr)
    failed = [line for line in err if "task failed" in line]
    assert len(failed) == 1 and "mux task failed (stimulus arctic): IsADirectoryError" in failed[0], p.stderr
    assert "Task(" not in p.stderr and "Compute Failed" not in p.stderr and "Traceback" not in p.stderr
    assert len(err) == 2 and err[1].startswith("avstim: error: 1 stimuli failed (arctic)"), p.stderr


def test_silent_stimulus_error_names_the_stimulus_and_the_offset(tmp_path, arctic, farm):
    from render.errors import AvstimError
    from render.farm import plan as planmod
    from render.farm.spec import load_job

    job = _one_job(farm, tmp_path / "silent", arctic, conditions="snr_db = [0]\nav_offset_ms = [0, 1000]")
    with pytest.raises(AvstimError, match=r"job.toml: stimulus arctic_off-1000: cannot set an SNR on a silent "
                       r"stimulus.*av_offset_ms = 1000 shifts all of its audio out of the 0.400 s excerpt"):
        planmod.build(load_job(job))


def test_workers_below_one_is_an_error(tmp_path, arctic, farm, capsys):
    from render.cli import main

    job = farm.make_job(tmp_path, arctic)
    assert main(["farm", "run", str(job), "--workers", "0", "--quiet"]) == 2
    assert "--workers 0: give 1 or more worker processes" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_farm_and_render_sidecars_carry_the_same_keys(reference, tmp_path, speech_wav):
    """One sidecar writer (render.sidecar): a farm stimulus and an 'avstim render' stimulus
    describe themselves with the same keys, down to the inputs."""
    from render.sidecar import FORMAT, KEYS
    from render.stimulus import render_stimulus

    job, _, _ = reference
    farm_side = json.loads(next((job.parent / "out" / "stimuli").glob("*.json")).read_text())
    side = render_stimulus(speech_wav, tmp_path / "r", stem="s", width=32, height=24, spp=1, progress=False,
                           exr=False)
    written = json.loads((tmp_path / "r" / "s.json").read_text())
    assert written == json.loads(json.dumps(side, default=str))
    assert set(farm_side) == set(written) == set(KEYS)
    assert farm_side["format"] == written["format"] == FORMAT
    assert set(farm_side["inputs"]) == set(written["inputs"])
    assert written["job"] is None and farm_side["job"]["id"] == Path(farm_side["video"]).stem
    # what render's sidecars always had, the farm's now have too
    assert farm_side["display_spec"] and farm_side["video_bits"] == 8 and farm_side["reference_white"] > 0
    assert farm_side["inputs"]["materials"]["skin"] == "surface" and farm_side["versions"]["mitsuba"]
    # the mouth descriptors: one table per stimulus, beside it, as render writes them
    sid = farm_side["job"]["id"]
    assert set(farm_side["tables"]) == {f"{sid}_mouth.csv"} and set(written["tables"]) == {"s_mouth.csv"}
    farm_rows = (job.parent / "out" / "stimuli" / f"{sid}_mouth.csv").read_text().splitlines()
    assert len(farm_rows) - 1 == farm_side["frame_count"] and farm_rows[0] == \
        (tmp_path / "r" / "s_mouth.csv").read_text().splitlines()[0]
    assert farm_side["inputs"]["denoise"]["denoiser"] == written["inputs"]["denoise"]["denoiser"]


def _stimulus_files(out: Path) -> dict:
    """sha256 of the videos, mouth tables and stimulus list (not the sidecars: their job entry says
    where the frames are)."""
    files = [p for p in sorted((out / "stimuli").iterdir()) if p.suffix != ".json"] + [out / "stimuli.csv"]
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def test_exr_false_keeps_no_frames_and_resumes(reference, tmp_path, cluster_client, arctic, farm):
    """``[job] exr = false``: each unit's frames are removed once its stimuli are muxed; the stimuli
    are the same bytes as with the frames kept; a rerun renders and muxes nothing, and a damaged
    video is redone from its unit's frames rendered again (then removed again)."""
    ref_job, _, _ = reference
    ref = _stimulus_files(ref_job.parent / "out")
    job = farm.make_job(tmp_path / "noexr", arctic, text=farm.JOB.format(chunk=4).replace(
        "spp = 1\n", "spp = 1\nexr = false\n"))
    out = job.parent / "out"
    s = run_job(job, client=cluster_client)
    assert s["failed"] == 0 and s["rendered_frames"] == N_UNITS * N_FRAMES and s["stimuli"] == 8
    assert not (out / "frames").exists()
    assert _stimulus_files(out) == ref
    side = json.loads(next((out / "stimuli").glob("*.json")).read_text())
    assert side["job"]["frames_dir"] is None
    s = run_job(job, client=cluster_client)
    assert s["rendered_frames"] == 0 and s["muxed_stimuli"] == 0 and s["skipped_frames"] == N_UNITS * N_FRAMES
    video = sorted((out / "stimuli").glob("*.mp4"))[1]
    video.write_bytes(video.read_bytes()[:-100])
    muxed = []
    s = run_job(job, client=cluster_client, on_event=lambda k, i: muxed.append(i["id"]) if k == "stimulus" else None)
    assert s["failed"] == 0 and s["rendered_frames"] == N_FRAMES and muxed == [video.stem]
    assert not (out / "frames").exists()
    assert _stimulus_files(out) == ref


def test_exr_compression_and_half_in_the_farm(tmp_path, cluster_client, arctic, farm):
    """``exr_compression`` changes how new frames are stored (the stored lossless frames are kept);
    ``exr_half = false`` renders them again as 32-bit floats (the default is half floats), and the stimulus is
    made from those."""
    import numpy as np
    import OpenEXR

    from render.cli import main
    from render.exr import EXR_COMPRESSION

    def header(p):
        with OpenEXR.File(str(p)) as f:
            return str(f.header()["compression"]).rsplit(".", 1)[-1], f.channels()["RGB"].pixels.dtype

    text = farm.JOB.format(chunk=4).replace('head = ["from_f0", "none"]\nsnr_db = [inf, 0]\nav_offset_ms = [0, 120]',
                                            'head = ["none"]')
    job = farm.make_job(tmp_path / "half", arctic, text=text)
    out = job.parent / "out"
    assert run_job(job, client=cluster_client)["rendered_frames"] == N_FRAMES
    frames = sorted((out / "frames").rglob("*.exr"))
    assert len(frames) == N_FRAMES and header(frames[0]) == (EXR_COMPRESSION["zip"], np.float16)
    video = next((out / "stimuli").glob("*.mp4"))
    job.write_text(text.replace("spp = 1\n", 'spp = 1\nexr_compression = "piz"\n'))
    s = run_job(job, client=cluster_client)
    assert s["rendered_frames"] == 0 and s["muxed_stimuli"] == 0  # lossless either way: nothing to redo
    job.write_text(text.replace("spp = 1\n", 'spp = 1\nexr_compression = "piz"\nexr_half = false\n'))
    s = run_job(job, client=cluster_client)
    assert s["rendered_frames"] == N_FRAMES and s["muxed_stimuli"] == 1 and s["failed"] == 0
    assert header(frames[0]) == (EXR_COMPRESSION["piz"], np.float32)
    assert main(["verify", str(video)]) == 0
