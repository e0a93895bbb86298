"""End to end through the CLI on tiny real renders: every video preset verifies; an archive is
bit-exact to the display frames re-derived from its EXR frames, and a changed EXR is caught."""

import json

import numpy as np
import pytest

from render.cli import main


def _render(tmp_path, speech_wav, track_file, *extra):
    out = tmp_path / "out"
    rc = main(["render", "--audio", str(speech_wav), "--track", str(track_file), "--size", "32x24", "--spp", "1",
               "--out", str(out), "--quiet", *extra])
    assert rc == 0
    return out


def test_archive_16bit_bt1886_bit_exact(tmp_path, capsys, speech_wav, track_file):
    out = _render(tmp_path, speech_wav, track_file, "--preset", "archive", "--bits", "16",
                  "--display", "bt1886:L_W=100,L_B=0.1")
    video, sidecar = out / "speech.mkv", json.loads((out / "speech.json").read_text())
    assert sidecar["video"] == "speech.mkv" and sidecar["bits"] == 16 and sidecar["frame_count"] == 30
    assert sidecar["display"]["profile"] == "bt1886" and sidecar["display"]["L_B"] == 0.1
    assert len(sidecar["frame_sha256"]) == 30 and sidecar["reference_white"] > 0
    assert 0.0 <= sidecar["clipped_fraction_max"] <= 1.0
    assert sidecar["inputs"]["materials"]["skin"] == "surface"
    capsys.readouterr()
    assert main(["verify", str(video)]) == 0
    text = capsys.readouterr().out
    assert "bit-exact to the display frames re-derived from 30 EXR frames" in text
    # EXR header: time code + fps + inputs hash
    from render.exr import read_exr, write_exr

    exr = out / "speech_exr" / "000026.exr"
    rgb, h = read_exr(exr)
    assert h["timeCode"].seconds == 1 and h["timeCode"].frame == 1 and h["framesPerSecond"] == 25
    assert h["avstim_inputs_sha256"] == sidecar["inputs_sha256"]
    # change one EXR pixel enough to move its display value: verify must fail
    rgb = rgb.copy()
    rgb[5, 7] = rgb[5, 7] * 1.5 + 0.01
    write_exr(exr, rgb, frame=26, fps=25.0, inputs_sha256=h["avstim_inputs_sha256"])
    assert main(["verify", str(video)]) == 1
    err = capsys.readouterr().err
    assert "archive frame 26 differs" in err


@pytest.mark.parametrize("preset,suffix,display", [("prores", "mov", "srgb"),
                                                   ("playback", "mp4", "gamma:a=0.3,b=0,k=1.8,gamma=2.2")])
def test_other_presets_verify(tmp_path, capsys, speech_wav, track_file, preset, suffix, display):
    out = _render(tmp_path, speech_wav, track_file, "--preset", preset, "--display", display, "--no-exr")
    # clipping at white and at the display's black, each reported: the gamma display's black level
    # (a = 0.3 cd/m2, 7.6 % of its white) lies at the grey background's luminance (about 8 % of white)
    said = capsys.readouterr().out
    side = json.loads((out / "speech.json").read_text())
    shadows = side["shadow_clipped_fraction_max"]
    assert (shadows > 0.05) if display.startswith("gamma") else (shadows == 0.0)
    assert f"<= {100 * shadows:.2f} % at the display's black (shadows)" in said
    assert f"clipped <= {100 * side['clipped_fraction_max']:.2f} % of pixels at white (highlights)" in said
    assert main(["verify", str(out / f"speech.{suffix}"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and rep["facts"]["frames"] == 30
    # transfer tag follows the display encoding: sRGB -> 13, others -> BT.709 (1)
    assert rep["facts"]["color_trc"] == (13 if display == "srgb" else 1)


def test_nothing_left_on_failure(tmp_path, speech_wav, track_file, face):
    """A second render into the same folder that fails (bad input) leaves the earlier
    complete outputs untouched and no temp files."""
    out = _render(tmp_path, speech_wav, track_file, "--preset", "archive", "--no-exr")
    before = sorted(p.name for p in out.iterdir())
    assert main(["render", "--audio", str(speech_wav), "--track", str(track_file), "--size", "32x24",
                 "--spp", "0", "--out", str(out), "--quiet"]) == 2
    assert sorted(p.name for p in out.iterdir()) == before
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]
    assert np.isfinite(json.loads((out / "speech.json").read_text())["reference_white"])


def test_verify_checks_the_sidecar_against_the_video(tmp_path, capsys, speech_wav, track_file):
    out = _render(tmp_path, speech_wav, track_file, "--no-exr", "--stem", "a")
    main(["render", "--audio", str(speech_wav), "--track", str(track_file), "--size", "32x24", "--spp", "2",
          "--out", str(out / "b"), "--quiet", "--no-exr", "--stem", "a"])
    capsys.readouterr()
    # an explicit sidecar that is not there is an error, not a silent pass
    assert main(["verify", str(out / "a.mp4"), "--sidecar", str(tmp_path / "nope.json")]) == 2
    assert "--sidecar" in (err := capsys.readouterr().err) and "nope.json: file not found" in err
    # another render's video copied over this one: same streams, other bytes
    (out / "a.mp4").write_bytes((out / "b" / "a.mp4").read_bytes())
    assert main(["verify", str(out / "a.mp4")]) == 1
    assert "sha256 differs from the one a.json recorded" in capsys.readouterr().err
    # a sidecar of another video
    side = json.loads((out / "b" / "a.json").read_text())
    side["video"] = "other.mp4"
    (out / "b" / "a.json").write_text(json.dumps(side))
    assert main(["verify", str(out / "b" / "a.mp4")]) == 1
    assert "describes other.mp4, not a.mp4" in capsys.readouterr().err
    # a sidecar whose outputs do not list this file (a farm sidecar, say, after a re-run with another preset)
    side = json.loads((out / "a.json").read_text())
    side.pop("video")
    side["outputs"] = {"a.mkv": "0" * 64}
    (out / "a.json").write_text(json.dumps(side))
    assert main(["verify", str(out / "a.mp4")]) == 1
    assert "does not list a.mp4 among the outputs it describes (a.mkv): a stale file" in capsys.readouterr().err
    # no sidecar, no audio: passes on what it can check and says what it did not
    (out / "b" / "a.json").unlink()
    assert main(["verify", str(out / "b" / "a.mp4")]) == 0
    assert "not checked: the audio length" in capsys.readouterr().out


@pytest.mark.parametrize("extra, match", [
    (["--stem", "sub/x"], r"--stem 'sub/x': give a plain file name stem"),
    (["--stem", ".."], r"--stem '\.\.'"),
    (["--fps", "inf"], r"--fps is inf; it must be a positive, finite number"),
    (["--out", "FILE"], r"--out .*FILE: exists and is not a folder"),
    (["--out", "FILE/sub"], r"--out .*FILE/sub: cannot create the folder"),
])
def test_bad_output_arguments_fail_before_rendering(tmp_path, capsys, speech_wav, track_file, extra, match):
    import re

    (tmp_path / "FILE").write_text("x")
    extra = [str(tmp_path / e) if e.startswith("FILE") else e for e in extra]
    args = ["render", "--audio", str(speech_wav), "--track", str(track_file), "--size", "32x24", "--spp", "1",
            "--out", str(tmp_path / "o"), "--quiet", "--no-exr", *extra]
    assert main(args) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


def test_high_frame_rates_and_rounded_spp_are_recorded(tmp_path, speech_wav, face, caplog):
    import soundfile as sf

    from render_helpers import save_track, synthetic_track

    x, sr = sf.read(speech_wav)
    sf.write(tmp_path / "s.wav", x[: int(0.2 * sr)], sr)  # 0.2 s: 12 frames at 60 fps
    fast = save_track(synthetic_track(face, 12, fps=60.0), tmp_path / "t60.npz")
    out = tmp_path / "o"
    with caplog.at_level("WARNING"):
        assert main(["render", "--audio", str(tmp_path / "s.wav"), "--track", str(fast), "--fps", "60",
                     "--size", "32x24", "--spp", "5", "--bits", "10", "--texture-filter", "bilinear",
                     "--out", str(out), "--quiet"]) == 0
    side = json.loads((out / "s.json").read_text())
    assert side["frame_count"] == 12 and side["fps"] == 60
    # --texture-filter reaches the scene spec and what the renderer chose (render.texfilter)
    assert side["inputs"]["scene"]["texture_filter"] == "bilinear"
    assert side["inputs"]["materials"]["texture_filter"]["mode"] == "bilinear"
    assert side["spp"] == 6 and side["inputs"]["scene"]["spp"] == 6  # multijitter renders a 2 x 3 grid
    assert side["bits"] == 10 and side["video_bits"] == 8
    sec = side["seconds"]  # the guide pass and the denoiser's share of the render phase
    assert 0 < sec["guide_pass"] and 0 < sec["denoise"] and sec["guide_pass"] + sec["denoise"] < sec["mi_render"]
    msgs = " ".join(r.getMessage() for r in caplog.records)
    assert "renders 6 samples per pixel" in msgs and "--bits 10 with video preset 'playback'" in msgs
    from render.exr import read_exr

    h = read_exr(out / "s_exr" / "000011.exr")[1]  # frame pairs at 60 fps: frame 11 = pair 5, second field
    assert (h["timeCode"].frame, int(h["timeCode"].fieldPhase)) == (5, 1)


def test_sigterm_mid_render_leaves_no_temp_files(tmp_path, speech_wav, track_file):
    """SLURM's scancel / walltime sends SIGTERM: the render unwinds and removes its temp files."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "render.cli", "render", "--audio", str(speech_wav), "--track",
                             str(track_file), "--size", "160x120", "--spp", "64", "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 120 and not (out.is_dir() and any(p.name.startswith(".tmp-") for p in out.iterdir())
                                          and any(out.glob(".tmp-*_exr-*/*.exr"))):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "interrupted (SIGTERM)" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == []


def test_a_signal_the_parent_ignores_stays_ignored(tmp_path, speech_wav, track_file):
    """nohup / trap '' TERM / a shell's background job: avstim must not turn an ignored
    SIGTERM or SIGINT back into an interruption."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "render.cli", "render", "--audio", str(speech_wav), "--track",
                             str(track_file), "--size", "64x48", "--spp", "16", "--out", str(out), "--quiet",
                             "--no-exr"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGTERM, signal.SIG_IGN))
    t0 = time.time()
    while time.time() - t0 < 120 and not (out.is_dir() and any(p.name.startswith(".tmp-") for p in out.iterdir())):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert (out / "speech.mp4").is_file() and "interrupted" not in err


def test_render_head_seed_same_same_other_differs(tmp_path, speech_wav):
    """Without --track the head motion is estimated from the audio with --head-seed (its residual): the
    same seed renders the same frames, another seed moves the head otherwise; the sidecar says which."""
    runs = {}
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        out = tmp_path / name
        assert main(["render", "--audio", str(speech_wav), "--size", "32x24", "--spp", "1", "--out", str(out),
                     "--quiet", "--no-exr", "--eyes", "open", "--head-seed", seed]) == 0
        sc = json.loads((out / "speech.json").read_text())
        runs[name] = (sc["inputs"]["track"], sc["frame_sha256"])
    assert runs["a"] == runs["b"] and "head seed 3" in runs["a"][0]
    assert "head seed 4" in runs["c"][0] and runs["c"][1] != runs["a"][1]
