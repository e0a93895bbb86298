"""Job-file validation: one-line errors with file, line and fix; nothing written."""

import math
import re

import pytest

from render.errors import AvstimError
from render.farm.spec import condition_id, load_job
from render.farm.tomlpos import key_lines


GOOD = """\
[job]
out = "out"
width = 32
height = 24
spp = 1

[[stimulus]]
id = "a"
audio = "speech.wav"

[[stimulus]]
id = "b"
audio = "speech.wav"
start_s = 0.1

[conditions]
head = ["from_f0", "none", "other:b"]
snr_db = [inf, 0, -5.5]
av_offset_ms = [0, -40]
audio_from = ["self", "b"]
"""

# (case, text replacement (old, new), the line the error must name, words the message must hold)
BAD = [
    ("unknown key", ("spp = 1", "sp = 1"), "sp = 1", r"unknown key 'sp'.*did you mean 'spp'"),
    ("wrong type", ("width = 32", 'width = "32"'), 'width = "32"', r"\[job\] width: '32' \(str\) is not an even"),
    ("missing audio", ('audio = "speech.wav"\nstart_s', 'audio = "nope.wav"\nstart_s'), 'audio = "nope.wav"',
     r"\[\[stimulus\]\] #2 audio: file 'nope.wav' not found"),
    ("path escaping root", ('out = "out"', 'out = "../elsewhere"'), 'out = "../elsewhere"',
     r"outside the job's root.*allow_outside_root"),
    ("audio escaping root", ('id = "a"\naudio = "speech.wav"', 'id = "a"\naudio = "../speech.wav"'),
     'audio = "../speech.wav"', r"outside the job's root.*read_roots"),
    ("snr as string", ("snr_db = [inf, 0, -5.5]", 'snr_db = [inf, "0", -5.5]'), "snr_db",
     r"'0' is a str, not a number.*without quotes"),
    ("empty condition list", ("av_offset_ms = [0, -40]", "av_offset_ms = [\n]"), "av_offset_ms",
     r"empty condition list.*at least one value"),
    ("duplicate stimulus ids", ('id = "b"', 'id = "a"'), 'id = "a"\naudio = "speech.wav"\nstart_s',
     r"duplicate stimulus id 'a'.*#1.*its own id"),
    ("unknown head", ('"other:b"]', '"other:zz"]'), "head =", r"names no \[\[stimulus\]\] id.*other:<id>"),
    ("unknown table", ("[conditions]", "[condition]"), "[condition]",
     r"unknown key 'condition'.*did you mean 'conditions'"),
    ("toml syntax", ("spp = 1", "spp = = 1"), "spp = = 1", r"TOML syntax error"),
    # an unclosed array was reported at line 1 (tomllib: "at end of document") or where tomllib gave up
    ("unclosed array, last line", ('audio_from = ["self", "b"]', 'audio_from = ["self", "b"'), "audio_from",
     r"TOML syntax error: Unclosed array \(opened on line 20 and never closed\)"),
    ("unclosed array mid-file", ("spp = 1", 'spp = 1\nread_roots = ["."'), "read_roots",
     r"TOML syntax error: Unclosed array \(opened on line 6 and never closed\)"),
    ("unclosed multi-line string", ('out = "out"', 'out = """out'), 'out = """out', r"Unterminated string"),
    ("missing comma in a multi-line array", ("snr_db = [inf, 0, -5.5]", "snr_db = [inf,\n 0 -5.5]"), " 0 -5.5]",
     r"TOML syntax error: Unclosed array;"),  # the array does close: tomllib's line is the right one
    ("measured head without track", ('"other:b"]', '"measured"]'), "head =", r"no measured motion"),
    ("odd width", ("width = 32", "width = 33"), "width = 33", r"even positive integer"),
    ("unknown denoiser", ("spp = 1", 'spp = 1\ndenoise = "nlm"'), 'denoise = "nlm"',
     r"\[job\] denoise.*unknown denoiser 'nlm'.*use one of oidn, off"),
    ("unknown texture filter", ("spp = 1", 'spp = 1\ntexture_filter = "trilinear"'), 'texture_filter = "trilinear"',
     r"\[job\] texture_filter.*unknown texture filter 'trilinear'.*use one of auto, bilinear, nearest"),
    ("unknown EXR compression", ("spp = 1", 'spp = 1\nexr_compression = "dwaa"'), 'exr_compression = "dwaa"',
     r"\[job\] exr_compression: unknown EXR compression 'dwaa'; use one of none, zip, zips, piz, rle"),
    ("exr not a bool", ("spp = 1", 'spp = 1\nexr = "no"'), 'exr = "no"',
     r"\[job\] exr: 'no' \(str\) is not true or false"),
    ("speech level above full scale", ("spp = 1", "spp = 1\nspeech_level_dbfs = 6"), "speech_level_dbfs = 6",
     r"\[job\] speech_level_dbfs.*between -80 and 0"),
    # display: parsed by render.output.display_profile at check time (not first at the mux step)
    ("display gamma without parameters", ("spp = 1", 'spp = 1\ndisplay = "gamma"'), 'display = "gamma"',
     r"\[job\] display: .*missing a, b, k, gamma.*write e\.g\. display ="),
    ("display lut without a file", ("spp = 1", 'spp = 1\ndisplay = "lut"'), 'display = "lut"',
     r"\[job\] display: .*give the file, as lut:PATH"),
    ("display lut file missing", ("spp = 1", 'spp = 1\ndisplay = "lut:nope.txt"'), 'display = "lut:nope.txt"',
     r"\[job\] display: file 'nope.txt' not found.*relative to the job file"),
    ("display lut not a table", ("spp = 1", 'spp = 1\ndisplay = "lut:job.toml"'), 'display = "lut:job.toml"',
     r"\[job\] display: .*job.toml: colour-science cannot read it as a LUT"),
    ("display json missing", ("spp = 1", 'spp = 1\ndisplay = "disp.json"'), 'display = "disp.json"',
     r"\[job\] display: file 'disp.json' not found"),
    ("display bad number", ("spp = 1", 'spp = 1\ndisplay = "bt1886:L_W=x"'), 'display = "bt1886:L_W=x"',
     r"\[job\] display: .*L_W='x' is not a number"),
    ("display unknown", ("spp = 1", 'spp = 1\ndisplay = "rec2020"'), 'display = "rec2020"',
     r"\[job\] display: display profile 'rec2020' is not known.*lut:PATH"),
    ("display lut escaping root", ("spp = 1", 'spp = 1\ndisplay = "lut:../lut.txt"'), 'display = "lut:../lut.txt"',
     r"\[job\] display: path '../lut.txt' resolves to .*outside the job's root"),
    # a track must be a track file (was: numpy's 'pickled (object) data' ValueError at run time)
    ("track not a track file", ('id = "a"\naudio = "speech.wav"',
                                'id = "a"\naudio = "speech.wav"\nmotion = "measured"\ntrack = "speech.wav"'),
     'track = "speech.wav"',
     r"\[\[stimulus\]\] #1 track: stimulus 'a': 'speech.wav' is not a track file.*FaceTrack .npz.*GRID motion"),
    # out must be (or become) a folder (was: FileExistsError in the runner's lock)
    ("out is a file", ('out = "out"', 'out = "speech.wav"'), 'out = "speech.wav"',
     r"\[job\] out: output folder 'speech.wav' is a file, not a folder"),
    ("out below a file", ('out = "out"', 'out = "speech.wav/out"'), 'out = "speech.wav/out"',
     r"\[job\] out: output folder 'speech.wav/out' lies below .*speech.wav, which is a file"),
]


def _line_of(text: str, needle: str) -> int:
    return text[: text.index(needle)].count("\n") + 1


@pytest.mark.parametrize("case,change,at,match", BAD, ids=[b[0] for b in BAD])
def test_bad_job_files(tmp_path, arctic, case, change, at, match, farm):
    text = GOOD.replace(*change)
    assert text != GOOD
    job = farm.make_job(tmp_path / "j", arctic, text=text)
    before = sorted(p.name for p in (tmp_path / "j").iterdir())
    with pytest.raises(AvstimError, match=match) as exc:
        load_job(job)
    msg = str(exc.value)
    assert "\n" not in msg
    m = re.match(r"(.+?):(\d+): ", msg)
    assert m and m.group(1) == str(job.resolve())
    assert int(m.group(2)) == _line_of(text, at), msg
    assert ";" in msg  # problem; fix
    assert sorted(p.name for p in (tmp_path / "j").iterdir()) == before


def test_bad_job_cli_prints_one_line_and_writes_nothing(tmp_path, arctic, capsys, farm):
    from render.cli import main

    job = farm.make_job(tmp_path / "j", arctic, text=GOOD.replace("snr_db = [inf, 0, -5.5]", 'snr_db = ["10"]'))
    assert main(["farm", "run", str(job), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("avstim: error: ") and f"{job.resolve()}:18:" in err[0]
    assert not (tmp_path / "j" / "out").exists()


def test_good_job_expands_the_product(tmp_path, arctic, farm):
    job = load_job(farm.make_job(tmp_path / "j", arctic, text=GOOD))
    # b's "other:b" head is its own head and its audio_from "b" its own audio: merged (tests/farm/test_design.py)
    assert len(job.conditions) == 3 * 3 * 2 * 2 + 2 * 3 * 2 * 1
    ids = [c.id for c in job.conditions]
    assert len(set(ids)) == len(ids)
    assert "a_head-other-b_snr-m5p5_off-m40_audio-b" in ids
    assert job.conditions[0].snr_db == math.inf and job.out == (tmp_path / "j" / "out").resolve()
    assert job.stimulus("b").start_s == 0.1


# a value other than the Job's default for every plain [job] setting (spec._JOB_KEYS marked setting)
SETTINGS = {"fps": 30, "scene": "studio", "width": 64, "height": 48, "spp": 4, "denoise": "off",
            "texture_filter": "nearest",
            "display": "bt1886:L_W=120,L_B=0.1", "video_preset": "archive", "chunk_frames": 3, "seed": 7,
            "speech_level_dbfs": -20, "audio_align": "start", "face_method": "paper-nn", "head_method": "context-mlp",
            "resources": {"GPU": 1}, "microsaccades": False, "exr": False, "exr_compression": "piz",
            "exr_half": False}
# Job fields no [job] key names: validate derives them
DERIVED = {"path", "root", "display_spec", "display_files", "stimuli", "axes", "conditions", "design"}


def _toml(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    return f'"{v}"' if isinstance(v, str) else str(v)


def test_job_key_registry_and_job_fields_agree(tmp_path, arctic, farm):
    import dataclasses

    from render.farm.spec import _JOB_KEYS, Job

    fields = {f.name: f for f in dataclasses.fields(Job)}
    assert set(fields) - set(_JOB_KEYS) == DERIVED
    assert set(_JOB_KEYS) - set(fields) == {"allow_outside_root"}  # how paths resolve; the Job has no field
    assert {k for k, spec in _JOB_KEYS.items() if spec.setting} == set(SETTINGS)  # a new setting: add it above
    for key, value in SETTINGS.items():
        f = fields[key]
        assert (f.default_factory() if f.default is dataclasses.MISSING else f.default) != value, key
        assert _JOB_KEYS[key].check(value), key
    settings = "".join(f"{k} = {_toml(v)}\n" for k, v in SETTINGS.items())
    text = GOOD.replace("width = 32\nheight = 24\nspp = 1\n", settings)
    assert text != GOOD
    job = load_job(farm.make_job(tmp_path / "j", arctic, text=text))
    for key, value in SETTINGS.items():
        assert getattr(job, key) == value, key
    assert type(job.fps) is float


@pytest.mark.parametrize("table,where", [("[job]", "job"), ("[[stimulus]]", "stimulus")])
def test_unknown_key_lists_the_registry(tmp_path, arctic, farm, table, where):
    from render.farm import spec

    registry = spec._JOB_KEYS if where == "job" else spec._STIM_KEYS
    job = farm.make_job(tmp_path / "j", arctic, text=GOOD.replace(f"{table}\n", f"{table}\nzzz_key = 1\n", 1))
    with pytest.raises(AvstimError, match=r"unknown key 'zzz_key'") as exc:
        load_job(job)
    assert str(exc.value).endswith(f"; valid keys: {', '.join(registry)}")


LUT_ROWS = "".join(f"{v / 10:.1f} {0.1 + 100 * (v / 10) ** 2.2:.4f}\n" for v in range(11))

# every display form `avstim render --display` takes; file paths are relative to the job file
DISPLAY_FORMS = [
    ("srgb", "srgb"),
    ("bt1886:L_W=120,L_B=0.1", "bt1886"),
    ("gamma:a=0,b=0,k=1,gamma=2.2", "gamma"),
    ("lut:lut.txt", "lut"),
    ("disp.json", "lut"),
    ("screens/disp.json", "lut"),
]


@pytest.mark.parametrize("display,profile", DISPLAY_FORMS, ids=[d[0] for d in DISPLAY_FORMS])
def test_every_render_display_form_is_accepted(tmp_path, arctic, monkeypatch, display, profile, farm):
    import json

    from render.output import display_profile

    root = tmp_path / "j"
    job = farm.make_job(root, arctic, text=GOOD.replace("spp = 1", f'spp = 1\ndisplay = "{display}"'))
    (root / "lut.txt").write_text(LUT_ROWS)
    (root / "disp.json").write_text(json.dumps({"profile": "lut", "lut": "lut.txt"}))
    (root / "screens").mkdir()
    (root / "screens" / "disp.json").write_text(json.dumps({"profile": "lut", "lut": "../lut.txt"}))
    monkeypatch.chdir(tmp_path)  # relative paths must not depend on the working folder
    j = load_job(job)
    assert j.display == display
    prof = display_profile(j.display_spec)
    assert prof.name == profile
    if profile == "lut":
        assert prof.lut_path == str((root / "lut.txt").resolve())
        assert (root / "lut.txt").resolve() in j.display_files
    if display == "bt1886:L_W=120,L_B=0.1":
        assert (prof.L_W, prof.L_B) == (120.0, 0.1)


def test_condition_id_names_only_given_axes():
    v = {"head": "none", "snr_db": 0.0, "noise": "white", "av_offset_ms": 120.0, "audio_from": "self"}
    assert condition_id("s", v, {"head": [1, 2], "noise": ["white"], "av_offset_ms": [1, 2]}) == "s_head-none_off-120"


def test_key_lines_handles_multiline_values_and_array_tables():
    text = ('# c\n[job]\nname = "x"  # [not a table]\nlist = [\n  1, # ]\n  "]",\n]\nafter = 1\n'
            '[[stimulus]]\nid = "a"\n[[stimulus]]\n"id" = """\nmulti\n= no\n"""\nx.y = 2\n')
    lines = key_lines(text)
    assert lines[("job", "name")] == 3 and lines[("job", "list")] == 4 and lines[("job", "after")] == 8
    assert lines[("stimulus", 0, "id")] == 10 and lines[("stimulus", 1)] == 11
    assert lines[("stimulus", 1, "id")] == 12 and lines[("stimulus", 1, "x", "y")] == 16
    assert ("stimulus", 1, "no") not in lines


def test_farm_check_plans_the_job_so_content_errors_show_there(tmp_path, arctic, farm, capsys):
    from render.cli import main

    job = farm.make_job(tmp_path, arctic)
    job.write_text(job.read_text().replace('audio = "speech.wav"', 'audio = "speech.wav"\nmotion = "emg"\n'
                                                                   'emg = "speech.wav"'))
    assert main(["farm", "check", "--quick", str(job)]) == 0  # the file exists: the quick check passes
    capsys.readouterr()
    assert main(["farm", "check", str(job)]) == 2  # but it holds no EMG, which 'farm run' would hit first
    err = capsys.readouterr().err
    assert "speech.wav" in err and "EMG" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
