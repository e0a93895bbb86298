"""Bad input to `avstim render` / `avstim demo`: one-line error naming the file, exit 2,
no partial output left behind."""

import numpy as np
import pytest

from render.cli import main


def _track(tmp_path, speech_wav, *, n_frames=None, nan=False, name="t.npz"):
    """A synthetic track (the face model's markers moving) saved as .npz; 30 frames = 1.2 s."""
    from render_helpers import save_track, synthetic_track
    from scans.default_face import load_default_face

    tr = synthetic_track(load_default_face(), n_frames or 30)
    return save_track(tr, tmp_path / name, nan_at=(3, 1) if nan else None)


def _nan_wav(tmp_path, wav):
    import soundfile as sf

    x, sr = sf.read(wav)
    x[100] = np.nan
    sf.write(tmp_path / "nan.wav", x, sr, subtype="FLOAT")
    return tmp_path / "nan.wav"


def _run(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


CASES = [
    ("missing audio", lambda tp, wav: ["--audio", str(tp / "nope.wav")], r"nope\.wav"),
    ("non-audio file",
     lambda tp, wav: ["--audio", str((tp / "notes.wav").write_text("not audio") and tp / "notes.wav")],
     r"notes\.wav"),
    ("NaN track", lambda tp, wav: ["--audio", str(wav), "--track", str(_track(tp, wav, nan=True))], r"t\.npz.*NaN"),
    ("short track", lambda tp, wav: ["--audio", str(wav), "--track", str(_track(tp, wav, n_frames=10))],
     r"t\.npz.*10 frames"),
    ("zero spp", lambda tp, wav: ["--audio", str(wav), "--spp", "0"], r"spp"),
    ("NaN audio", lambda tp, wav: ["--audio", str(_nan_wav(tp, wav))], r"nan\.wav: the audio holds 1 NaN/inf samples"),
    ("unknown scene", lambda tp, wav: ["--audio", str(wav), "--scene", "disco"], r"disco.*perception"),
]


@pytest.mark.parametrize("name,args,match", CASES, ids=[c[0] for c in CASES])
def test_render_bad_input(tmp_path, capsys, speech_wav, name, args, match):
    import re

    out = tmp_path / "out"
    argv = args(tmp_path, speech_wav)
    if "--spp" not in argv:
        argv += ["--spp", "1"]
    rc, err = _run(capsys, ["render", *argv, "--size", "32x24", "--out", str(out)])
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("avstim: error:")
    assert re.search(match, err[0]), err[0]
    assert not out.exists() or list(out.iterdir()) == []


def _face_file(tmp_path, face, *, drop_vertex=False, texture=None):
    import copy
    import dataclasses

    f = copy.copy(face)
    if texture is not None:  # scans.facemodel's optional uv + albedo texture fields
        v = face.vertices
        f = dataclasses.replace(face, uv=(v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], 0), texture=texture)
    if drop_vertex:
        f.modes = face.modes[:, :-1]  # basis for one vertex fewer than the mesh
    return f.save(tmp_path / "face.npz")


def _synthetic(tp, face, **kw):
    from render_helpers import save_track, synthetic_track

    return save_track(synthetic_track(face, 30), tp / "t.npz", **kw)


# acceptance: each a one-line error naming the input, exit 2, no partial outputs (synthetic tracks: no
# dependence on the estimation models)
ACCEPTANCE = [
    ("face vertex count vs basis", lambda tp, wav, face: ["--face", str(_face_file(tp, face, drop_vertex=True))],
     r"face\.npz.*'modes'.*vertices"),
    ("track with NaN", lambda tp, wav, face: ["--track", str(_synthetic(tp, face, nan_at=(3, 1)))],
     r"t\.npz.*face_pcs.*NaN"),
    ("missing texture", lambda tp, wav, face: ["--face", str(_face_file(tp, face, texture="skin.png"))],
     r"albedo texture .*skin\.png not found"),
    ("unknown display profile", lambda tp, wav, face: ["--display", "cinema"],
     r"display profile 'cinema' is not known"),
    ("zero width", lambda tp, wav, face: ["--size", "0x24"], r"--size width is 0"),
    ("zero height", lambda tp, wav, face: ["--size", "32x0"], r"--size height is 0"),
    ("zero spp", lambda tp, wav, face: ["--spp", "0"], r"--spp is 0"),
    ("bad bits", lambda tp, wav, face: ["--bits", "12"], r"--bits is 12"),
    ("unknown preset", lambda tp, wav, face: ["--preset", "webm"],
     r"'webm' is not known; valid: archive, playback, prores"),
    ("odd size", lambda tp, wav, face: ["--size", "33x24"], r"33x24.*even"),
    ("unknown skin mode", lambda tp, wav, face: ["--skin", "wax"], r"skin mode 'wax'"),
]


@pytest.mark.parametrize("name,args,match", ACCEPTANCE, ids=[c[0] for c in ACCEPTANCE])
def test_render_bad_input_acceptance(tmp_path, capsys, speech_wav, face, name, args, match):
    import re

    out = tmp_path / "out"
    argv = args(tmp_path, speech_wav, face)
    if "--track" not in argv:
        argv += ["--track", str(_synthetic(tmp_path, face))]
    for opt, default in (("--spp", "1"), ("--size", "32x24")):
        if opt not in argv:
            argv += [opt, default]
    rc, err = _run(capsys, ["render", "--audio", str(speech_wav), *argv, "--out", str(out), "--quiet"])
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("avstim: error:"), err
    assert re.search(match, err[0]), err[0]
    assert not out.exists() or list(out.iterdir()) == []


# every option is checked before the audio is read: with an audio file that does not exist, the
# error names the bad option, not the audio
OPTION_FIRST = [
    ("odd size", ["--size", "33x24"], r"--size 33x24: width and height must be even"),
    ("unknown skin mode", ["--skin", "wax"], r"skin mode 'wax' is not known"),
    ("unknown EXR compression", ["--exr-compression", "lzma"], r"--exr-compression: EXR compression 'lzma'"),
    ("missing face file", ["--face", "FACE"], r"face/x\.npz"),
    ("missing track file", ["--track", "TRACK"], r"--track .*track/x\.npz: file not found"),
    ("unknown display profile", ["--display", "cinema"], r"display profile 'cinema' is not known"),
    ("unknown scene", ["--scene", "disco"], r"disco.*perception"),
    ("bad bits", ["--bits", "12"], r"--bits is 12"),
]


@pytest.mark.parametrize("name,args,match", OPTION_FIRST, ids=[c[0] for c in OPTION_FIRST])
def test_options_are_checked_before_the_audio_is_read(tmp_path, capsys, name, args, match):
    import re

    args = [str(tmp_path / a.lower() / "x.npz") if a in ("FACE", "TRACK") else a for a in args]
    out = tmp_path / "out"
    rc, err = _run(capsys, ["render", "--audio", str(tmp_path / "nope.wav"), *args, "--out", str(out), "--quiet"])
    assert rc == 2 and len(err) == 1, err
    assert re.search(match, err[0]), err[0]
    assert "nope.wav" not in err[0]
    assert not out.exists()


def test_demo_bad_audio(tmp_path, capsys):
    bad = tmp_path / "x.flac"
    bad.write_bytes(b"\0" * 100)
    out = tmp_path / "demo"
    rc, err = _run(capsys, ["demo", "--audio", str(bad), "--out", str(out), "--size", "32x24", "--spp", "1"])
    assert rc == 2 and len(err) == 1 and "x.flac" in err[0]
    assert not out.exists() or list(out.iterdir()) == []


@pytest.mark.parametrize("argv, match", [
    (["render", "calibration", "--size", "64x48"], r"render calibration: --size do\(es\) not apply"),
    (["render", "calibration", "--audio", "a.wav", "--out", "o"], r"--audio, --out do\(es\) not apply"),
    (["render", "--audio", "a.wav", "--out", "o", "--json", "r.json"],
     r"--json apply only to 'avstim render calibration'"),
    (["render", "--audio", "a.wav", "--out", "o", "--image", "c.png", "--variant", "rgb"],
     r"--variant, --image apply only to"),
    (["render", "calibration", "--no-exr", "--preset", "archive", "--skin", "subsurface"],
     r"--no-exr, --preset, --skin do\(es\) not apply"),
    (["render", "--audio", "a.wav", "--out", "o", "--illuminant", "A"], r"--illuminant apply only to"),
    (["render", "calibration", "--denoise", "off"], r"--denoise do\(es\) not apply"),
    (["render", "calibration", "--texture-filter", "nearest"], r"--texture-filter do\(es\) not apply"),
])
def test_options_of_the_other_render_target_are_refused(capsys, argv, match):
    import re

    rc, err = _run(capsys, argv)
    assert rc == 2 and len(err) == 1 and re.search(match, err[0]), err


@pytest.mark.parametrize("flag,value", [("--denoise", "nlm"), ("--texture-filter", "trilinear")])
def test_unknown_denoiser_or_texture_filter_is_refused(capsys, flag, value):
    with pytest.raises(SystemExit) as e:
        main(["render", "--audio", "a.wav", "--out", "o", flag, value])
    assert e.value.code == 2
    assert f"{flag}: invalid choice: '{value}' (choose from" in capsys.readouterr().err


def test_calibration_outputs_are_checked_before_rendering(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    rc, err = _run(capsys, ["render", "calibration", "--json", str(tmp_path / "afile" / "c.json")])
    assert rc == 2 and len(err) == 1 and "afile is a file, not a folder" in err[0], err
    rc, err = _run(capsys, ["render", "calibration", "--json", str(tmp_path / "c.json"), "--image", str(tmp_path)])
    assert rc == 2 and "--image" in err[0] and "is an existing folder" in err[0], err
    assert not (tmp_path / "c.json").exists()
