"""Designs: exclude tables, the "congruent" audio level, duplicate cells merged, the cell counts of
``farm check``, stale stimuli of a removed condition, any spp the sampler renders, and the McGurk
example (examples/mcgurk/) whose stimuli.csv reads as a PsychoPy conditions file."""

import ast
import csv
import json
import keyword
import logging
import re
from pathlib import Path

import pytest

from render.errors import AvstimError
from render.farm.spec import design_summary, load_job

REPO = Path(__file__).resolve().parents[2]
MCGURK = REPO / "examples" / "mcgurk" / "job.toml"

# two utterances (excerpts of one real recording) as "ba" and "ga"
TWO = """\
[job]
out = "out"
width = 32
height = 24
spp = 1
face_method = "linear"
head_method = "linear"

[[stimulus]]
id = "ba"
audio = "speech.wav"

[[stimulus]]
id = "ga"
audio = "speech.wav"
start_s = 0.1

[conditions]
audio_from = AUDIO
snr_db = [inf, 0]
"""


def _job(tmp_path, arctic, farm, audio_from='["self", "ba"]', extra=""):
    return farm.make_job(tmp_path / "j", arctic, text=TWO.replace("AUDIO", audio_from) + extra)


def _ids(job) -> list[str]:
    return [c.id for c in job.conditions]


def test_self_and_own_id_are_one_item_merged_with_a_note(tmp_path, arctic, farm, caplog):
    """Issue 19 item 3: audio_from = ["self", "ba"] gave stimulus ba both audio-self and audio-ba, the same
    item twice (identical audio).  Now the second is merged into the first, with a note that says how to
    drop it explicitly; ga keeps its own audio and ba's."""
    from render.farm import plan as planmod

    with caplog.at_level(logging.WARNING, logger="render.farm.spec"):
        job = load_job(_job(tmp_path, arctic, farm))
    assert _ids(job) == ["ba_snr-inf_audio-self", "ba_snr-0_audio-self", "ga_snr-inf_audio-self",
                         "ga_snr-inf_audio-ba", "ga_snr-0_audio-self", "ga_snr-0_audio-ba"]
    assert [(d.id, k.id) for d, k, _ in job.design.merged] == [("ba_snr-inf_audio-ba", "ba_snr-inf_audio-self"),
                                                               ("ba_snr-0_audio-ba", "ba_snr-0_audio-self")]
    notes = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(notes) == 1, notes
    assert "2 cell(s) of [conditions] are the same item" in notes[0]
    assert 'exclude = [{stimulus = "ba", audio_from = "ba"}]' in notes[0]
    assert [(c.audio_id, c.congruent) for c in job.conditions] == [
        ("ba", True), ("ba", True), ("ga", True), ("ba", False), ("ga", True), ("ba", False)]
    # the plan: no two stimuli of one video have the same audio (the duplicate had an identical sha256)
    plan = planmod.build(job)
    items = [(s.unit, s.audio_sha256) for s in plan.stimuli]
    assert len(set(items)) == len(items) == 6
    # the exclude table the note suggests gives the same design, without the note
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="render.farm.spec"):
        job2 = load_job(_job(tmp_path / "x", arctic, farm, extra='exclude = [{stimulus = "ba", audio_from = "ba"}]\n'))
    assert _ids(job2) == _ids(job) and job2.design.merged == [] and not caplog.records
    assert job2.design.excluded == ["ba_snr-inf_audio-ba", "ba_snr-0_audio-ba"]


def test_congruent_level_replaces_the_self_pairs(tmp_path, arctic, farm, caplog):
    with caplog.at_level(logging.WARNING):
        job = load_job(_job(tmp_path, arctic, farm, '["congruent", "ba", "ga"]'))
    assert _ids(job) == ["ba_snr-inf_audio-congruent", "ba_snr-inf_audio-ga", "ba_snr-0_audio-congruent",
                         "ba_snr-0_audio-ga", "ga_snr-inf_audio-congruent", "ga_snr-inf_audio-ba",
                         "ga_snr-0_audio-congruent", "ga_snr-0_audio-ba"]
    assert job.design.replaced == ["ba_snr-inf_audio-ba", "ba_snr-0_audio-ba", "ga_snr-inf_audio-ga",
                                   "ga_snr-0_audio-ga"]
    assert job.design.merged == [] and not caplog.records
    assert [c.audio_id for c in job.conditions] == ["ba", "ga", "ba", "ga", "ga", "ba", "ga", "ba"]
    # without the congruent level the id levels give the same 2 x 2 (ba:ba is congruent, not a duplicate)
    plain = load_job(_job(tmp_path / "p", arctic, farm, '["ba", "ga"]'))
    assert len(plain.conditions) == 8 and plain.design.merged == []
    assert sum(c.congruent for c in plain.conditions) == 4


def test_exclude_tables_drop_the_cells_they_name(tmp_path, arctic, farm):
    extra = 'exclude = [{audio_from = "congruent", snr_db = 0}, {stimulus = "ga", audio_from = ["ba", "ga"]}]\n'
    job = load_job(_job(tmp_path, arctic, farm, '["congruent", "ba", "ga"]', extra))
    assert _ids(job) == ["ba_snr-inf_audio-congruent", "ba_snr-inf_audio-ga", "ba_snr-0_audio-ga",
                         "ga_snr-inf_audio-congruent"]
    # the same as an array of tables
    text = (TWO.replace("AUDIO", '["congruent", "ba", "ga"]') + '\n[[conditions.exclude]]\naudio_from = "congruent"\n'
            'snr_db = 0\n\n[[conditions.exclude]]\nstimulus = "ga"\naudio_from = ["ba", "ga"]\n')
    job2 = load_job(farm.make_job(tmp_path / "t", arctic, text=text))
    assert _ids(job2) == _ids(job)
    assert design_summary(job) == [
        'design: 12 cells in the product, 6 excluded, 2 replaced by audio_from "congruent", 0 merged as '
        "duplicates: 4 stimuli",
        "  stimulus: ba 3, ga 1", "  audio_from: congruent 2, ba 0, ga 2", "  snr_db: inf 3, 0 1",
        "  audio heard: congruent (own) 2, dubbed 2"]


def test_own_head_as_other_and_noise_without_noise_are_duplicates(tmp_path, arctic, farm, caplog):
    text = TWO.replace('audio_from = AUDIO\n', 'head = ["from_f0", "other:ba", "none"]\n'
                       'noise = ["white", "speech-shaped"]\n')
    with caplog.at_level(logging.WARNING, logger="render.farm.spec"):
        job = load_job(farm.make_job(tmp_path / "j", arctic, text=text))
    # ba: other:ba is its own head (= from_f0); at inf dB the noise kind changes nothing
    ba = [c.id for c in job.conditions if c.stimulus == "ba"]
    assert ba == ["ba_head-from-f0_snr-inf_noise-white", "ba_head-from-f0_snr-0_noise-white",
                  "ba_head-from-f0_snr-0_noise-speech-shaped", "ba_head-none_snr-inf_noise-white",
                  "ba_head-none_snr-0_noise-white", "ba_head-none_snr-0_noise-speech-shaped"]
    assert len(job.conditions) == 6 + 9 and len(job.design.merged) == 6 + 3
    why = dict((d.id, w) for d, _, w in job.design.merged)
    assert "own head motion" in why["ba_head-other-ba_snr-0_noise-white"]
    assert "no noise at snr_db = inf" in why["ga_head-none_snr-inf_noise-speech-shaped"]
    msg = caplog.records[0].getMessage()
    assert '{snr_db = inf, noise = "speech-shaped"}' in msg and '{stimulus = "ba", head = "other:ba"}' in msg


# (case, the [conditions] exclude line, what the one-line error must say)
BAD_EXCLUDE = [
    ("not a list", 'exclude = {audio_from = "self"}', r"\[conditions\] exclude: .* is not a list of tables"),
    ("empty table", "exclude = [{}]", r"table #1 is empty .*name the levels"),
    ("unknown key", 'exclude = [{audio = "self"}]',
     r"table #1: 'audio' is neither 'stimulus' nor an axis of \[conditions\]; did you mean 'audio_from'"),
    ("axis the job does not vary", 'exclude = [{snr_db = 0}, {gaze = "camera"}]',
     r"table #2: 'gaze' is neither 'stimulus' nor an axis.*use one of stimulus, audio_from, snr_db"),
    ("value not a level", "exclude = [{snr_db = 6}]",
     r"table #1: snr_db = 6 is not a level of \[conditions\] snr_db \(inf, 0\); use one of those"),
    ("unknown stimulus", 'exclude = [{stimulus = ["ba", "da"]}]',
     r'table #1: stimulus = "da" is not a level of the \[\[stimulus\]\] ids \("ba", "ga"\)'),
    ("everything excluded", "exclude = [{snr_db = [inf, 0]}]",
     r"the exclude tables remove all 8 cells of the design; exclude fewer"),
]


@pytest.mark.parametrize("case,line,match", BAD_EXCLUDE, ids=[b[0] for b in BAD_EXCLUDE])
def test_bad_exclude_tables(tmp_path, arctic, farm, case, line, match):
    job = _job(tmp_path, arctic, farm, '["self", "ga"]', line + "\n")
    with pytest.raises(AvstimError, match=match) as exc:
        load_job(job)
    msg = str(exc.value)
    assert "\n" not in msg and ";" in msg
    lineno = job.read_text().splitlines().index(line) + 1
    assert msg.startswith(f"{job.resolve()}:{lineno}: "), msg


def test_farm_check_prints_the_cell_counts(tmp_path, arctic, farm, capsys):
    from render.cli import main

    job = _job(tmp_path, arctic, farm, '["self", "ba"]', 'exclude = [{stimulus = "ga", snr_db = 0}]\n')
    assert main(["farm", "check", "--quick", str(job)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1:6] == ['design: 8 cells in the product, 2 excluded, 0 replaced by audio_from "congruent", '
                        "2 merged as duplicates: 4 stimuli",
                        "  stimulus: ba 2, ga 2", "  audio_from: self 3, ba 1", "  snr_db: inf 3, 0 1",
                        "  audio heard: congruent (own) 3, dubbed 1"]
    assert "  merged: ba_snr-inf_audio-ba = ba_snr-inf_audio-self (audio_from \"ba\" and \"self\" are both ba's " \
           "own audio)" in out


def test_stale_stimuli_of_a_removed_condition_are_listed_and_kept(tmp_path, arctic, farm, capsys, caplog):
    from render.cli import main
    from render.farm import plan as planmod

    job = _job(tmp_path, arctic, farm, '["self", "ga"]')
    stim = job.parent / "out" / "stimuli"
    stim.mkdir(parents=True)
    old = ["ba_snr-6_audio-self.mp4", "ba_snr-6_audio-self.json", "ba_snr-6_audio-self_mouth.csv",
           "ga_snr-inf_audio-self.mkv"]  # a removed SNR level; another video preset's video
    current = ["ba_snr-0_audio-ga.mp4", "ba_snr-0_audio-ga.json", "ba_snr-0_audio-ga_mouth.csv", ".tmp-x.mp4"]
    for name in old + current:
        (stim / name).write_bytes(b"x")
    assert planmod.stale_stimuli(load_job(job)) == sorted(old)
    assert main(["farm", "check", "--quick", str(job)]) == 0
    out = capsys.readouterr().out
    assert f"stale: 4 file(s) in {stim.resolve()} belong to no stimulus of this design" in out
    assert all(f"\n  {name}\n" in out for name in old) and "ba_snr-0_audio-ga.mp4" not in out.split("stimuli:")[0]
    with caplog.at_level(logging.WARNING, logger="render.farm.plan"):
        planmod.build(load_job(job))  # what 'farm run' does first
    assert any("4 file(s) in" in r.getMessage() and "not listed in stimuli.csv and are left in place"
               in r.getMessage() for r in caplog.records)
    assert sorted(p.name for p in stim.iterdir()) == sorted(old + current)  # nothing deleted


def test_farm_takes_any_spp_as_render_does(tmp_path, arctic, farm, face, caplog):
    """spp = 5 was refused by the farm while 'avstim render --spp 5' rendered 6 (the multijitter grid) with a
    warning; the farm now plans the spp the sampler renders, with the same warning, and records it."""
    from render.farm import plan as planmod
    from render.frames import FaceRenderer
    from scenes import presets

    one = farm.make_job(tmp_path / "a", arctic, text=TWO.replace("spp = 1", "spp = 5").replace(
        "audio_from = AUDIO\nsnr_db = [inf, 0]\n", ""))
    with caplog.at_level(logging.WARNING):
        plan5 = planmod.build(load_job(one))
    farm_msgs = [r.getMessage() for r in caplog.records if r.name == "render.farm.plan"]
    assert plan5.spec["spp"] == 6 and plan5.denoise["spp"] == 6
    assert plan5.spec["texture_filter"] == "auto"  # the preset's; a job's texture_filter replaces it:
    lookups = farm.make_job(tmp_path / "t", arctic, text=TWO.replace("spp = 1", 'spp = 1\ntexture_filter = "bilinear"')
                            .replace("audio_from = AUDIO\nsnr_db = [inf, 0]\n", ""))
    assert planmod.build(load_job(lookups)).spec["texture_filter"] == "bilinear"
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        renderer = FaceRenderer(face, presets.get("perception", width=32, height=24, spp=5))
    assert renderer.spec["spp"] == 6
    render_msgs = [r.getMessage() for r in caplog.records if r.name == "render.frames"]
    assert farm_msgs == render_msgs == ["spp 5: the multijitter sampler renders 6 samples per pixel (its sample "
                                        "grid); recording 6"]
    six = farm.make_job(tmp_path / "b", arctic, text=one.read_text().replace("spp = 5", "spp = 6"))
    plan6 = planmod.build(load_job(six))
    assert [u.inputs_sha256 for u in plan5.units.values()] == [u.inputs_sha256 for u in plan6.units.values()]


# ------------------------------------------------------------------ the McGurk example
_NAME = re.compile(r"^[A-Za-z_]\w*$", re.ASCII)


def read_conditions_like_psychopy(path: Path) -> tuple[list[dict], list[str]]:
    """A .csv read by the rules of PsychoPy's ``data.importConditions`` (psychopy is not installed here):
    the first row names the parameters, none empty, each a valid variable name (not starting with a
    digit, no punctuation or spaces: no ``\\W``; Python keywords are refused too, being no usable name),
    none twice; every row as long as the header.  Cells: text that reads as a number (``,`` as ``.``)
    is a float, ``[...]`` is evaluated, ``True`` / ``False`` are booleans (as pandas reads them), an
    empty cell is None."""
    with open(path, newline="", encoding="utf-8-sig") as f:
        rows = list(csv.reader(f))
    names = rows[0]
    problems = [f"empty parameter name in column {k + 1}" for k, n in enumerate(names) if not n]
    problems += [f"bad parameter name {n!r}" for n in names if n and (not _NAME.match(n) or keyword.iskeyword(n))]
    problems += [f"parameter {n!r} twice" for n in sorted(set(names)) if names.count(n) > 1]
    problems += [f"row {k + 2} has {len(r)} cells for {len(names)} names" for k, r in enumerate(rows[1:])
                 if len(r) != len(names)]
    assert problems == [], problems

    def value(cell: str):
        if cell == "":
            return None  # pandas: NaN, which importConditions gives as None
        if cell in ("True", "False"):
            return cell == "True"
        if cell.startswith("[") and cell.endswith("]"):
            return ast.literal_eval(cell)
        try:
            return float(cell.replace(",", "."))
        except ValueError:
            return cell

    return [{n: value(c) for n, c in zip(names, r)} for r in rows[1:]], names


@pytest.fixture(scope="module")
def mcgurk(grid_dir):
    return load_job(MCGURK)


def test_mcgurk_example_has_no_duplicate_items(mcgurk, capsys):
    from render.cli import main
    from render.farm import plan as planmod

    job = mcgurk
    assert len(job.conditions) == 16 and job.design.merged == [] and len(job.design.replaced) == 8
    cells = {(c.stimulus, c.congruent, c.snr_db, c.head) for c in job.conditions}
    assert cells == {(s, k, snr, h) for s in ("b", "v") for k in (True, False) for snr in (float("inf"), 0.0)
                     for h in ("measured", "none")}  # congruent / incongruent x 2 SNRs x head on / off
    assert {(c.stimulus, c.audio_id) for c in job.conditions} == {("b", "b"), ("b", "v"), ("v", "v"), ("v", "b")}
    plan = planmod.build(job)  # what 'farm check' does: the measured tracks read, the audio dubbed and mixed
    items = [(s.unit, s.audio_sha256) for s in plan.stimuli]
    assert len(set(items)) == len(items) == 16 and len(plan.units) == 4
    assert main(["farm", "check", "--quick", str(MCGURK)]) == 0
    out = capsys.readouterr().out
    assert 'design: 24 cells in the product, 0 excluded, 8 replaced by audio_from "congruent", 0 merged' in out
    assert "  audio heard: congruent (own) 8, dubbed 8" in out


def test_mcgurk_stimuli_csv_reads_as_psychopy_conditions(tmp_path, grid_dir, cluster_client):
    """Two stimuli of the example rendered (32 x 24, spp 5 = 6 as rendered, no denoiser): video b with its own
    audio and with v's.  stimuli.csv follows importConditions' rules and names the audio heard; a stale
    video of a removed condition stays in stimuli/, unlisted."""
    from render.farm.runner import run_job

    root = tmp_path / "mcgurk"
    root.mkdir()
    text = MCGURK.read_text().replace("../../../shared/data", str(grid_dir.parent))
    text = re.sub(r"width = 64.*\nheight = 48\nspp = 4", 'width = 32\nheight = 24\nspp = 5\ndenoise = "off"', text)
    text += '\nexclude = [{head = "measured"}, {snr_db = 0}, {stimulus = "v"}]\n'
    (root / "job.toml").write_text(text)
    (root / "out" / "stimuli").mkdir(parents=True)
    (root / "out" / "stimuli" / "b_head-none_snr-m6_audio-v.mp4").write_bytes(b"an old stimulus")
    summary = run_job(root / "job.toml", client=cluster_client)
    assert summary["failed"] == 0 and summary["stimuli"] == 2
    rows, names = read_conditions_like_psychopy(root / "out" / "stimuli.csv")
    assert {"audio_id", "audio_file", "congruent", "face", "motion_source"} <= set(names)
    by_id = {r["id"]: r for r in rows}
    assert sorted(by_id) == ["b_head-none_snr-inf_audio-congruent", "b_head-none_snr-inf_audio-v"]
    own, dub = by_id["b_head-none_snr-inf_audio-congruent"], by_id["b_head-none_snr-inf_audio-v"]
    assert (own["audio_id"], own["congruent"], dub["audio_id"], dub["congruent"]) == ("b", True, "v", False)
    assert own["audio_file"].endswith("grid_s1/pbib6n.flac") and dub["audio_file"].endswith("grid_s1/pbiv1a.flac")
    assert own["motion_source"] == dub["motion_source"] and "pbib6n.npz" in own["motion_source"]
    assert own["face"] == "lee-perry-smith" and own["head"] == "none" and own["snr_db"] == float("inf")
    assert (root / "out" / "stimuli" / "b_head-none_snr-m6_audio-v.mp4").read_bytes() == b"an old stimulus"
    side = json.loads((root / "out" / dub["file"]).with_suffix(".json").read_text())
    assert side["inputs"]["scene"]["spp"] == 6  # the spp as rendered
    assert side["job"]["conditions"]["audio_from"] == "v"
