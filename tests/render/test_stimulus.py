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
    from render.output import read_exr, write_exr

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
                                                   ("playback", "mp4", "gamma:a=0.2,b=0,k=2.5,gamma=2.2")])
def test_other_presets_verify(tmp_path, capsys, speech_wav, track_file, preset, suffix, display):
    out = _render(tmp_path, speech_wav, track_file, "--preset", preset, "--display", display, "--no-exr")
    capsys.readouterr()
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
