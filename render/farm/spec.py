"""Job files: TOML in, a validated :class:`Job` out (see ``docs/jobs.md``).

Every problem is raised before anything is written, as one :class:`AvstimError` line
``FILE:LINE: [table] key: problem; fix``.  Paths are relative to the job file and must
lie inside its folder (the job's *root*) or inside one of ``[job] read_roots``; the
output folder must lie inside the root unless ``[job] allow_outside_root = true``.
"""

from __future__ import annotations

import difflib
import itertools
import logging
import math
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from estimation.markers import MOTION_FILE as TRACK_FILE  # noqa: F401  (re-exported for the farm modules)
from render.errors import AvstimError
from render.exr import DEFAULT_HALF
from render.farm.tomlpos import Locator, unclosed_value_line

log = logging.getLogger(__name__)

REGISTRY_AUDIO = {"arctic_a0007": "CMU ARCTIC arctic_a0007.wav (fetched by scans.assets.arctic_audio)"}
MOTIONS = ("audio", "measured", "emg")
HEAD_FIXED = ("measured", "from_f0", "none", "reversed")
NOISES_FIXED = ("white", "speech-shaped")
AXES = ("head", "snr_db", "noise", "av_offset_ms", "audio_from", "blinks", "gaze")
AUDIO_OWN = ("self", "congruent")  # audio_from levels naming the video's own audio
BLINKS = ("speech", "none")  # estimation.eyes.blinks.BLINK_METHODS
DEFAULT_CHUNK = 8
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

_NUM = (int, float)


def _is_num(v) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_id(v) -> bool:
    return isinstance(v, str) and bool(_ID.match(v))


def _is_path(v) -> bool:
    return isinstance(v, str) and v != ""


def _is_fps(v) -> bool:
    from estimation.cliargs import parse_fps

    try:
        parse_fps(v, warn=False)
    except AvstimError:
        return False
    return isinstance(v, (int, float, str)) and not isinstance(v, bool)


def _job_fps(v) -> float:
    """``[job] fps`` (25, 29.97, "30000/1001") as the float whose exact fraction it is
    (:func:`estimation.cliargs.parse_fps`: 29.97 is 30000/1001, with a warning)."""
    from estimation.cliargs import parse_fps

    return float(parse_fps(v, "[job] fps"))


def _is_even(v) -> bool:
    return _is_int(v) and v >= 2 and v % 2 == 0


class _Key(NamedTuple):
    """One key of a job-file table: its check, and what the error says when the check fails."""

    check: Callable[[object], bool]
    kind: str  # what the value must be: "VALUE (TYPE) is not KIND"
    example: str  # a line to copy: "write e.g. EXAMPLE"
    required: bool = False
    setting: bool = False  # [job]: copied as written onto the Job attribute of the same name
    convert: Callable[[object], object] | None = None  # a setting's value as the Job holds it


def _setting(check, kind: str, example: str, convert=None) -> _Key:
    return _Key(check, kind, example, setting=True, convert=convert)


# [job] keys, the one list of them.  Settings are copied onto the Job by _copy_settings; name, out,
# read_roots and face are resolved by _new_job and _job_face; allow_outside_root only rules how paths resolve.
_JOB_KEYS = {
    "name": _Key(_is_id, "a name of letters, digits, '_', '-', '.'", 'name = "study1"'),
    "out": _Key(_is_path, "a folder path string", 'out = "out"'),
    "read_roots": _Key(lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
                       "a list of folder paths", 'read_roots = ["../../shared/data"]'),
    "allow_outside_root": _Key(lambda v: isinstance(v, bool), "true or false", "allow_outside_root = false"),
    "fps": _setting(_is_fps, 'a positive number or a fraction string ("30000/1001")', "fps = 25", _job_fps),
    "scene": _setting(lambda v: isinstance(v, str), "a scene preset name", 'scene = "perception"'),
    "width": _setting(_is_even, "an even positive integer", "width = 64"),
    "height": _setting(_is_even, "an even positive integer", "height = 48"),
    "spp": _setting(lambda v: _is_int(v) and v >= 1, "a positive integer", "spp = 4"),
    "denoise": _setting(lambda v: isinstance(v, str), '"oidn" or "off"', 'denoise = "off"'),
    "texture_filter": _setting(lambda v: isinstance(v, str), '"auto", "bilinear" or "nearest"',
                               'texture_filter = "bilinear"'),
    "display": _setting(_is_path, "a display profile string", 'display = "srgb"'),
    "video_preset": _setting(lambda v: isinstance(v, str), "a video preset name", 'video_preset = "playback"'),
    "face": _Key(_is_path, '"default", a shipped face ("lee-perry-smith", "makehuman") or a face model .npz path',
                 'face = "default"'),
    "chunk_frames": _setting(lambda v: _is_int(v) and v >= 1, "a positive integer", f"chunk_frames = {DEFAULT_CHUNK}"),
    "seed": _setting(lambda v: _is_int(v) and v >= 0, "a non-negative integer", "seed = 0"),
    "speech_level_dbfs": _setting(lambda v: _is_num(v) and -80 <= v <= 0, "a number of dBFS between -80 and 0",
                                  "speech_level_dbfs = -26"),
    "audio_align": _setting(lambda v: isinstance(v, str), '"onset", "start" or "word:N"', 'audio_align = "onset"'),
    "face_method": _setting(lambda v: isinstance(v, str), "a face estimator name", 'face_method = "context-ridge"'),
    "head_method": _setting(lambda v: isinstance(v, str), "a head estimator name", 'head_method = "context-ridge"'),
    "resources": _setting(lambda v: isinstance(v, dict) and all(_is_num(x) for x in v.values()),
                          "a table of Dask worker resources", "resources = { GPU = 1 }"),
    "microsaccades": _setting(lambda v: isinstance(v, bool), "true or false", "microsaccades = true"),
    "exr": _setting(lambda v: isinstance(v, bool), "true or false (false: EXR frames removed once muxed)",
                    "exr = false"),
    "exr_compression": _setting(lambda v: isinstance(v, str), '"zip", "piz", "zips", "rle" or "none" (all lossless)',
                                'exr_compression = "zip"'),
    "exr_half": _setting(lambda v: isinstance(v, bool), "true or false (true, the default: 16-bit half floats; "
                         "false: 32-bit floats, 4x larger)", "exr_half = false"),
    "slurm": _Key(lambda v: isinstance(v, dict), "a [job.slurm] table", '[job.slurm] with e.g. qos = "short"'),
}
_STIM_KEYS = {
    "id": _Key(_is_id, "an id of letters, digits, '_', '-', '.'", 'id = "s1_bbaf3s"', required=True),
    "audio": _Key(_is_path, 'an audio file path or "registry:NAME"', 'audio = "speech.wav"', required=True),
    "start_s": _Key(lambda v: _is_num(v) and v >= 0, "a number of seconds >= 0", "start_s = 0.5"),
    "end_s": _Key(lambda v: _is_num(v) and v > 0, "a number of seconds > 0", "end_s = 1.5"),
    "motion": _Key(lambda v: isinstance(v, str), f"one of {', '.join(MOTIONS)}", 'motion = "audio"'),
    "track": _Key(_is_path, "a track .npz path (FaceTrack or GRID motion file)", 'track = "bbaf3s.npz"'),
    "emg": _Key(_is_path, "an EMG .npz path", 'emg = "bbaf3s_emg.npz"'),
    "alignment": _Key(_is_path, "an .npz path with word_labels and word_times", 'alignment = "bbaf3s.npz"'),
}
_COND_KEYS = {
    "head": ("list of strings", 'head = ["measured", "none"]'),
    "snr_db": ("list of numbers (inf = no noise)", "snr_db = [inf, 0, -6]"),
    "noise": ('list of "white", "speech-shaped" or noise file paths', 'noise = ["white"]'),
    "av_offset_ms": ("list of numbers (positive = audio later)", "av_offset_ms = [0, 120]"),
    "audio_from": ('list of "self", "congruent" or stimulus ids', 'audio_from = ["congruent", "other_id"]'),
    "blinks": ('list of "speech" (blinks timed to the speech) or "none"', 'blinks = ["speech", "none"]'),
    "gaze": ('list of "camera" or "averted:<deg>" (positive: toward the talker\'s right)',
             'gaze = ["camera", "averted:10"]'),
}
_TOP = {"job": "[job]", "stimulus": "[[stimulus]]", "conditions": "[conditions]"}


@dataclass(frozen=True)
class Stimulus:
    """One ``[[stimulus]]`` entry (paths resolved)."""

    id: str
    audio: Path
    audio_ref: str
    start_s: float = 0.0
    end_s: float | None = None
    motion: str = "audio"
    track: Path | None = None
    emg: Path | None = None
    alignment: Path | None = None


@dataclass(frozen=True)
class Condition:
    """One cell of the condition product for one stimulus."""

    id: str
    stimulus: str
    head: str
    snr_db: float
    noise: str
    av_offset_ms: float
    audio_from: str
    blinks: str = "speech"
    gaze: str = "camera"

    def values(self) -> dict:
        return {"head": self.head, "snr_db": self.snr_db, "noise": self.noise,
                "av_offset_ms": self.av_offset_ms, "audio_from": self.audio_from, "blinks": self.blinks,
                "gaze": self.gaze}

    @property
    def audio_id(self) -> str:
        """The [[stimulus]] whose audio is heard: its own for ``"self"`` / ``"congruent"``, else ``audio_from``."""
        return self.stimulus if self.audio_from in AUDIO_OWN else self.audio_from

    @property
    def congruent(self) -> bool:
        """The video's own utterance is heard (not a dub)."""
        return self.audio_id == self.stimulus


@dataclass
class Design:
    """How ``[conditions]`` became :attr:`Job.conditions` (:func:`expand`): the product of the axes, less
    the cells ``exclude`` names, less the own-id ``audio_from`` cells a ``"congruent"`` level replaces,
    less the cells that duplicate an earlier one (merged: the first is kept, a note is logged)."""

    exclude: list = field(default_factory=list)  # the exclude tables: {key: [values]} (stimulus or an axis)
    product: int = 0  # cells in the full product
    excluded: list = field(default_factory=list)  # ids of the cells an exclude table removed
    replaced: list = field(default_factory=list)  # ids of the own-id audio_from cells "congruent" replaced
    merged: list = field(default_factory=list)  # (dropped, kept Condition, why they are the same item)


@dataclass
class Job:
    path: Path
    root: Path
    out: Path
    name: str
    fps: float = 25.0
    scene: str = "perception"
    width: int | None = None
    height: int | None = None
    spp: int | None = None
    denoise: str | None = None  # scene field 'denoise' (None: the preset's)
    texture_filter: str | None = None  # scene field 'texture_filter' (None: the preset's)
    display: str = "srgb"  # as written in the job file (sidecars, inputs hash)
    display_spec: str = "srgb"  # what render.output.display_profile parses (file paths resolved)
    display_files: tuple = ()  # files the display profile reads (their content is hashed)
    video_preset: str = "playback"
    face: Path | None = None
    chunk_frames: int = DEFAULT_CHUNK
    seed: int = 0
    speech_level_dbfs: float | None = None  # every stimulus's speech at this RMS level (None: as recorded)
    audio_align: str = "onset"
    face_method: str | None = None
    head_method: str | None = None
    resources: dict = field(default_factory=dict)
    microsaccades: bool = True  # fixational eye movements in the gaze conditions (estimation.eyes.gaze)
    exr: bool = True  # keep the EXR frames (false: each unit's frames are removed once its stimuli are muxed)
    exr_compression: str = "zip"  # render.exr.EXR_COMPRESSION, lossless
    exr_half: bool = DEFAULT_HALF  # 16-bit half-float frames (render.exr.DEFAULT_HALF; the videos are made from them)
    slurm: dict = field(default_factory=dict)  # [job.slurm]: SLURMCluster settings for 'farm run --slurm'
    read_roots: tuple = ()
    stimuli: list = field(default_factory=list)
    axes: dict = field(default_factory=dict)  # only the axes the file names
    conditions: list = field(default_factory=list)
    design: Design = field(default_factory=Design)  # [conditions] exclude and what expand dropped

    def stimulus(self, sid: str) -> Stimulus:
        return next(s for s in self.stimuli if s.id == sid)


class _Checker:
    def __init__(self, path: Path, text: str):
        self.path = path
        self.loc = Locator(text)

    def fail(self, where: tuple, problem: str, fix: str):
        line = self.loc.line(*where)
        raise AvstimError(f"{self.path}:{line}: {_where(where)}: {problem}; {fix}")


def _where(path: tuple) -> str:
    if not path:
        return "job file"
    head = path[0]
    if head == "stimulus" and len(path) > 1 and isinstance(path[1], int):
        rest = ".".join(str(p) for p in path[2:])
        return f"[[stimulus]] #{path[1] + 1}" + (f" {rest}" if rest else "")
    if head == "job" and len(path) > 2 and path[1] == "slurm":
        return "[job.slurm] " + ".".join(str(p) for p in path[2:])
    table = _TOP.get(head, f"[{head}]")
    rest = ".".join(str(p) for p in path[1:])
    return table + (f" {rest}" if rest else "")


def _unknown(ck: _Checker, where: tuple, key: str, valid) -> None:
    close = difflib.get_close_matches(key, list(valid), n=1)
    hint = f"did you mean '{close[0]}'? " if close else ""
    ck.fail((*where, key), f"unknown key '{key}'", f"{hint}valid keys: {', '.join(valid)}")


def _fmt_num(v: float) -> str:
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    s = f"{v:g}"
    return s.replace("-", "m").replace(".", "p")


def _slug(v: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", v).strip("-") or "x"


def condition_id(stim: str, values: dict, axes: dict) -> str:
    """``<stimulus>_head-none_snr-0_off-120`` from the axes the job varies (> 1 value)."""
    parts = [stim]
    for axis in AXES:
        if len(axes.get(axis, ())) < 2:
            continue
        v = values[axis]
        if axis == "head":
            parts.append(f"head-{_slug(v)}")
        elif axis == "snr_db":
            parts.append(f"snr-{_fmt_num(v)}")
        elif axis == "noise":
            parts.append(f"noise-{_slug(Path(v).stem if v not in NOISES_FIXED else v)}")
        elif axis == "av_offset_ms":
            parts.append(f"off-{_fmt_num(v)}")
        elif axis == "audio_from":
            parts.append(f"audio-{_slug(v)}")
        elif axis == "blinks":
            parts.append(f"blinks-{_slug(v)}")
        elif axis == "gaze":
            parts.append(gaze_slug(v))
    return "_".join(parts)


def gaze_slug(v: str) -> str:
    """``gaze-camera``, ``gaze-averted-10``, ``gaze-averted-m7p5`` for ``averted:-7.5``."""
    if v.startswith("averted:"):
        return f"gaze-averted-{_fmt_num(float(v[8:]))}"
    return f"gaze-{_slug(v)}"


def _resolve(ck: _Checker, where: tuple, text: str, root: Path, read_roots: tuple, *, allow_outside: bool,
             must_exist: str | None, write: bool = False) -> Path:
    p = Path(text).expanduser()
    p = (ck.path.parent / p) if not p.is_absolute() else p
    p = p.resolve()
    allowed = (root,) if write else (root, *read_roots)
    if not allow_outside and not any(p == r or r in p.parents for r in allowed):
        extra = "" if write else " or add its folder to [job] read_roots"
        ck.fail(where, f"path '{text}' resolves to {p}, outside the job's root {root}",
                f"use a path inside {root}{extra}, or set [job] allow_outside_root = true")
    if must_exist == "file" and not p.is_file():
        ck.fail(where, f"file '{text}' not found (looked at {p})", "fix the path (it is relative to the job file)")
    if must_exist == "dir" and not p.is_dir():
        ck.fail(where, f"folder '{text}' not found (looked at {p})", "fix the path (it is relative to the job file)")
    return p


def load_job(path) -> Job:
    """Parse and validate a job file; returns a :class:`Job` (nothing is written)."""
    path = Path(path)
    if not path.is_file():
        raise AvstimError(f"{path}: job file not found; pass the path of a .toml job file (see docs/jobs.md)")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise AvstimError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); "
                          "save the job file as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        line = m.group(1) if m else "1"
        msg = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg) if m else msg
        opened = unclosed_value_line(text, int(line) if m else None) if msg.startswith(("Unclosed",
                                                                                      "Unterminated")) else None
        if opened is not None:  # tomllib names where it gave up (often "end of document"), not the opening
            msg = re.sub(r"\s*\(at end of document\)", "", msg) + f" (opened on line {opened} and never closed)"
            line = str(opened)
        raise AvstimError(f"{path}:{line}: TOML syntax error: {msg}; fix the syntax "
                          "(see https://toml.io and docs/jobs.md)") from None
    return validate(data, path.resolve(), text)


def validate(data: dict, path: Path, text: str) -> Job:
    """The :class:`Job` of a parsed job file (``text``: its TOML, for line numbers); the first
    problem found is raised as one :class:`AvstimError` line."""
    ck = _Checker(path, text)
    for key in data:
        if key not in _TOP:
            _unknown(ck, (), key, list(_TOP))
    job_t = _section(ck, data, "job")
    _check_keys(ck, ("job",), job_t, _JOB_KEYS)
    allow_outside = bool(job_t.get("allow_outside_root", False))
    job = _new_job(ck, job_t, path, allow_outside)
    _copy_settings(job_t, job)
    _check_names(ck, job)
    _check_display(ck, job, allow_outside)
    _job_face(ck, job_t, job, allow_outside)
    job.slurm = _job_slurm(ck, job_t.get("slurm", {}))
    ids = _stimuli(ck, data.get("stimulus"), job, allow_outside)
    _conditions(ck, _section(ck, data, "conditions"), job, ids, allow_outside)
    return job


def _section(ck: _Checker, data: dict, name: str) -> dict:
    """The ``[name]`` table (empty when the file has none)."""
    table = data.get(name, {})
    if not isinstance(table, dict):
        ck.fail((name,), "must be a table", f"write it as a [{name}] section")
    return table


def _check_keys(ck: _Checker, where: tuple, table: dict, keys: dict) -> None:
    """Every key of ``table`` is in the registry ``keys`` (a dict of :class:`_Key`), with a value
    its check accepts, and the required ones are there."""
    for key, value in table.items():
        if key not in keys:
            _unknown(ck, where, key, list(keys))
        spec = keys[key]
        if not spec.check(value):
            ck.fail((*where, key), f"{value!r} ({type(value).__name__}) is not {spec.kind}",
                    f"write e.g. {spec.example}")
    for key, spec in keys.items():
        if spec.required and key not in table:
            ck.fail(where, f"missing key '{key}'", f"add e.g. {spec.example}")


def _new_job(ck: _Checker, job_t: dict, path: Path, allow_outside: bool) -> Job:
    """The Job with its root (the job file's folder), read roots, output folder and name."""
    root = path.parent
    read_roots = tuple(_resolve(ck, ("job", "read_roots"), r, root, (), allow_outside=True, must_exist="dir")
                       for r in job_t.get("read_roots", []))
    out = _resolve(ck, ("job", "out"), job_t.get("out", "out"), root, (), allow_outside=allow_outside,
                   must_exist=None, write=True)
    if out == root:
        ck.fail(("job", "out"), "the output folder is the job's own folder", 'use a sub-folder, e.g. out = "out"')
    _check_out_dir(ck, job_t.get("out", "out"), out)
    return Job(path=path, root=root, out=out, name=job_t.get("name", _slug(path.stem)), read_roots=read_roots)


def _copy_settings(job_t: dict, job: Job) -> None:
    """The [job] settings the file gives (the :data:`_JOB_KEYS` marked ``setting``) onto ``job``."""
    for key, spec in _JOB_KEYS.items():
        if spec.setting and key in job_t:
            value = job_t[key]
            setattr(job, key, spec.convert(value) if spec.convert else value)


def _job_face(ck: _Checker, job_t: dict, job: Job, allow_outside: bool) -> None:
    """``[job] face``: a shipped face by name ("default": the first) or a face model file."""
    if job_t.get("face") in ("lee-perry-smith", "makehuman"):
        from scans.default_face import face_path

        job.face = None if job_t["face"] == "lee-perry-smith" else face_path(job_t["face"])
    elif "face" in job_t and job_t["face"] != "default":
        job.face = _resolve(ck, ("job", "face"), job_t["face"], job.root, job.read_roots, allow_outside=allow_outside,
                            must_exist="file")


def _stimuli(ck: _Checker, stims, job: Job, allow_outside: bool) -> set:
    """The ``[[stimulus]]`` entries onto ``job.stimuli``; returns their ids."""
    if stims is None:
        ck.fail((), "no [[stimulus]] entries", 'add at least one: [[stimulus]] id = "s1" audio = "speech.wav"')
    if not isinstance(stims, list) or not all(isinstance(s, dict) for s in stims):
        ck.fail(("stimulus",), "must be an array of tables", "write each as a [[stimulus]] section")
    seen: dict[str, int] = {}
    for i, st in enumerate(stims):
        job.stimuli.append(_stimulus(ck, i, st, seen, job, allow_outside))
    return set(seen)


def _stimulus(ck: _Checker, i: int, st: dict, seen: dict, job: Job, allow_outside: bool) -> Stimulus:
    """``[[stimulus]]`` number ``i`` (from 0); ``seen``: the ids so far -> their entry numbers."""
    w = ("stimulus", i)
    _check_keys(ck, w, st, _STIM_KEYS)
    sid = st["id"]
    if sid in seen:
        ck.fail((*w, "id"), f"duplicate stimulus id '{sid}' (first used in [[stimulus]] #{seen[sid] + 1})",
                "give every [[stimulus]] its own id")
    seen[sid] = i
    motion = st.get("motion", "audio")
    if motion not in MOTIONS:
        ck.fail((*w, "motion"), f"unknown motion source '{motion}'", f"use one of {', '.join(MOTIONS)}")
    audio = _stimulus_audio(ck, w, st["audio"], job, allow_outside)
    paths = {key: _resolve(ck, (*w, key), st[key], job.root, job.read_roots, allow_outside=allow_outside,
                           must_exist="file")
             for key in ("track", "emg", "alignment") if key in st}
    if "track" in paths:
        _check_track(ck, (*w, "track"), st["track"], paths["track"], sid)
    if motion == "measured" and "track" not in paths:
        ck.fail((*w, "motion"), "motion = \"measured\" needs a recorded track",
                'add track = "<FaceTrack or GRID motion .npz>" or use motion = "audio"')
    if motion == "emg" and "emg" not in paths:
        ck.fail((*w, "motion"), "motion = \"emg\" needs an EMG recording", 'add emg = "<EMG .npz>"')
    start, end = float(st.get("start_s", 0.0)), st.get("end_s")
    if end is not None and end <= start:
        ck.fail((*w, "end_s"), f"end_s = {end} is not after start_s = {start}", "make end_s larger than start_s")
    return Stimulus(id=sid, audio=audio, audio_ref=st["audio"], start_s=start,
                    end_s=None if end is None else float(end), motion=motion,
                    track=paths.get("track"), emg=paths.get("emg"),
                    alignment=paths.get("alignment") or _grid_alignment(paths.get("track")))


def _stimulus_audio(ck: _Checker, w: tuple, audio_ref: str, job: Job, allow_outside: bool) -> Path:
    """A stimulus's ``audio``: a file, or ``registry:NAME`` (:data:`REGISTRY_AUDIO`, fetched)."""
    if not audio_ref.startswith("registry:"):
        return _resolve(ck, (*w, "audio"), audio_ref, job.root, job.read_roots, allow_outside=allow_outside,
                        must_exist="file")
    name = audio_ref.split(":", 1)[1]
    if name not in REGISTRY_AUDIO:
        ck.fail((*w, "audio"), f"unknown registry audio '{name}'",
                f"use one of {', '.join('registry:' + n for n in REGISTRY_AUDIO)} or a file path")
    from scans import assets

    return Path(assets.arctic_audio())


def _conditions(ck: _Checker, cond_t: dict, job: Job, ids: set, allow_outside: bool) -> None:
    """The ``[conditions]`` axes onto ``job.axes``, their ``exclude`` tables onto ``job.design`` and
    the design's cells (:func:`expand`) onto ``job.conditions``."""
    for key, value in cond_t.items():
        if key != "exclude":
            job.axes[key] = _axis(ck, key, value, ids, job, allow_outside)
    if "exclude" in cond_t:
        job.design.exclude = _exclude(ck, cond_t["exclude"], job, ids)
    _check_align(ck, job)
    for st in job.stimuli:
        for h in job.axes.get("head", []):
            if h == "measured" and st.motion != "measured":
                ck.fail(("conditions", "head"), f"head = \"measured\" but [[stimulus]] '{st.id}' has no measured "
                        f"motion (motion = \"{st.motion}\")",
                        'give that stimulus motion = "measured" and a track, or use "from_f0" / "none"')
    job.conditions = expand(job)
    if not job.conditions:
        ck.fail(("conditions", "exclude"), f"the exclude tables remove all {job.design.product} cells of the design",
                "exclude fewer cells")
    _log_design(job)
    cids: dict[str, Condition] = {}
    for c in job.conditions:
        if c.id in cids:
            ck.fail(("conditions",), f"two conditions get the same stimulus id '{c.id}'",
                    "use stimulus ids and noise file names that stay distinct")
        cids[c.id] = c


_EXCLUDE_EXAMPLE = 'exclude = [{audio_from = "self", snr_db = 0}]'


def _exclude(ck: _Checker, value, job: Job, ids: set) -> list[dict]:
    """``[conditions] exclude``: a list of tables ``{key = value or [values]}``, each key ``stimulus``
    or an axis the job varies, each value one of its levels; returns them as ``{key: [values]}``."""
    w = ("conditions", "exclude")
    if not isinstance(value, list) or not all(isinstance(t, dict) for t in value):
        ck.fail(w, f"{value!r} is not a list of tables", f"write e.g. {_EXCLUDE_EXAMPLE}")
    valid = ["stimulus", *job.axes]
    out = []
    for k, table in enumerate(value, start=1):
        if not table:
            ck.fail(w, f"table #{k} is empty (it would exclude every cell)",
                    f"name the levels of the cells to drop, e.g. {_EXCLUDE_EXAMPLE}")
        norm = {}
        for key, v in table.items():
            if key not in valid:
                close = difflib.get_close_matches(key, valid, n=1)
                hint = f"did you mean '{close[0]}'? " if close else ""
                ck.fail(w, f"table #{k}: '{key}' is neither 'stimulus' nor an axis of [conditions]",
                        f"{hint}use one of {', '.join(valid)}")
            levels = sorted(ids) if key == "stimulus" else job.axes[key]
            norm[key] = []
            for x in v if isinstance(v, list) else [v]:
                x = float(x) if _is_num(x) else x
                if x not in levels:
                    shown = ", ".join(_level_text(lv) for lv in levels)
                    ck.fail(w, f"table #{k}: {key} = {_level_text(x)} is not a level of "
                            + ("the [[stimulus]] ids" if key == "stimulus" else f"[conditions] {key}") + f" ({shown})",
                            "use one of those levels")
                norm[key].append(x)
        out.append(norm)
    return out


def _level_text(v) -> str:
    if _is_num(v):
        return f"{v:g}"
    return repr(v) if not isinstance(v, str) else f'"{v}"'


def _log_design(job: Job) -> None:
    d = job.design
    if d.replaced:
        log.info("%s: audio_from \"congruent\" replaces %d own-id cell(s) (%s)", job.path, len(d.replaced),
                 ", ".join(d.replaced[:3]) + (", ..." if len(d.replaced) > 3 else ""))
    if d.merged:
        fix = []
        for dup, kept, _ in d.merged:
            t = _exclude_text(dup, kept)
            if t not in fix:
                fix.append(t)
        dup, kept, why = d.merged[0]
        log.warning("%s: %d cell(s) of [conditions] are the same item (video and audio) as an earlier cell and were "
                    "merged into it, e.g. %s = %s (%s); to drop them explicitly write exclude = [%s] in [conditions]%s",
                    job.path, len(d.merged), dup.id, kept.id, why,
                    ", ".join(fix[:3]) + (", ..." if len(fix) > 3 else ""),
                    ' (or use audio_from "congruent")' if any("audio_from" in t for t in fix) else "")


def _exclude_text(dup: Condition, kept: Condition) -> str:
    """An exclude table (TOML) that removes ``dup`` and not ``kept``, two cells of one stimulus that
    are the same item."""
    keys = {}
    if dup.audio_from != kept.audio_from or dup.head != kept.head:
        keys["stimulus"] = dup.stimulus
    for key in ("head", "audio_from"):
        if getattr(dup, key) != getattr(kept, key):
            keys[key] = getattr(dup, key)
    if dup.noise != kept.noise:
        keys.update(snr_db=dup.snr_db, noise=dup.noise)
    return "{" + ", ".join(f"{k} = {_level_text(v)}" for k, v in keys.items()) + "}"


def _axis(ck: _Checker, key: str, value, ids: set, job: Job, allow_outside: bool) -> list:
    """One ``[conditions]`` axis: a list of distinct, valid values."""
    if key not in _COND_KEYS:
        _unknown(ck, ("conditions",), key, [*_COND_KEYS, "exclude"])
    example = _COND_KEYS[key][1]
    w = ("conditions", key)
    if not isinstance(value, list):
        ck.fail(w, f"{value!r} ({type(value).__name__}) is not a list", f"condition axes are lists: {example}")
    if not value:
        ck.fail(w, "empty condition list (the product would have no stimuli)",
                f"give at least one value, e.g. {example}, or remove the key")
    for v in value:
        _check_axis_value(ck, w, key, v, ids, job, job.read_roots, allow_outside)
    if len(set(map(repr, value))) != len(value):
        ck.fail(w, f"repeated value in {value!r}", "list each condition value once")
    return list(value)


def _default_head(st: Stimulus) -> str:
    return "measured" if st.motion == "measured" else "from_f0"


def expand(job: Job) -> list[Condition]:
    """The design's cells: the condition product (stimuli outermost, axes in :data:`AXES` order), less
    the cells an exclude table matches (every key it names has one of its values), less the own-id
    ``audio_from`` cells where the job has a ``"congruent"`` level (that cell replaces them), less
    the cells that are the same item as an earlier one (:func:`item_key`; merged, the first kept).
    What was dropped is recorded in ``job.design``."""
    d = job.design
    d.excluded, d.replaced, d.merged = [], [], []
    product = _product(job)
    d.product = len(product)
    congruent = "congruent" in job.axes.get("audio_from", ())
    out, seen = [], {}
    for c in product:
        if any(_matches(c, t) for t in d.exclude):
            d.excluded.append(c.id)
        elif congruent and c.audio_from == c.stimulus:
            d.replaced.append(c.id)
        else:
            key = item_key(job, c)
            if key in seen:
                d.merged.append((c, seen[key], _why_same(seen[key], c)))
            else:
                seen[key] = c
                out.append(c)
    return out


def _product(job: Job) -> list[Condition]:
    out = []
    for st in job.stimuli:
        lists = [job.axes.get("head", [_default_head(st)]), job.axes.get("snr_db", [math.inf]),
                 job.axes.get("noise", ["white"]), job.axes.get("av_offset_ms", [0.0]),
                 job.axes.get("audio_from", ["self"]), job.axes.get("blinks", ["speech"]),
                 job.axes.get("gaze", ["camera"])]
        for head, snr, noise, off, src, blinks, gaze in itertools.product(*lists):
            values = {"head": head, "snr_db": float(snr), "noise": noise, "av_offset_ms": float(off),
                      "audio_from": src, "blinks": blinks, "gaze": gaze}
            out.append(Condition(id=condition_id(st.id, values, job.axes), stimulus=st.id, **values))
    return out


def _matches(c: Condition, table: dict) -> bool:
    values = c.values()
    return all((c.stimulus if key == "stimulus" else values[key]) in levels for key, levels in table.items())


def item_key(job: Job, c: Condition) -> tuple:
    """What decides a stimulus's video and audio: two cells with the same key are the same item
    (identical frames and audio).  ``other:<own id>`` is the stimulus's own head motion, ``self`` /
    ``congruent`` / its own id its own audio, and the noise does not matter without noise (inf dB)."""
    head = _default_head(job.stimulus(c.stimulus)) if c.head == f"other:{c.stimulus}" else c.head
    noise = c.noise if math.isfinite(c.snr_db) else None
    return (c.stimulus, head, c.blinks, c.gaze, c.audio_id, c.snr_db, noise, c.av_offset_ms)


def _why_same(kept: Condition, dup: Condition) -> str:
    why = []
    if kept.audio_from != dup.audio_from:
        why.append(f"audio_from \"{dup.audio_from}\" and \"{kept.audio_from}\" are both {dup.stimulus}'s own audio")
    if kept.head != dup.head:
        why.append(f"head \"{dup.head}\" is {dup.stimulus}'s own head motion, as \"{kept.head}\"")
    if kept.noise != dup.noise:
        why.append("no noise at snr_db = inf, whatever the noise")
    return ", ".join(why) or "the same values"


def design_summary(job: Job) -> list[str]:
    """Lines for ``farm check``: the cells of the design, in total and per stimulus and axis level."""
    d, cs = job.design, job.conditions
    lines = [f"design: {d.product} cells in the product, {len(d.excluded)} excluded, {len(d.replaced)} replaced "
             f"by audio_from \"congruent\", {len(d.merged)} merged as duplicates: {len(cs)} stimuli"]
    per = {"stimulus": [st.id for st in job.stimuli], **job.axes}
    for key, levels in per.items():
        counts = [(lv, sum(1 for c in cs if (c.stimulus if key == "stimulus" else c.values()[key]) == lv))
                  for lv in levels]
        lines.append(f"  {key}: " + ", ".join(f"{lv:g} {n}" if _is_num(lv) else f"{lv} {n}" for lv, n in counts))
    if "audio_from" in job.axes:
        n = sum(c.congruent for c in cs)
        lines.append(f"  audio heard: congruent (own) {n}, dubbed {len(cs) - n}")
    for dup, kept, why in d.merged:
        lines.append(f"  merged: {dup.id} = {kept.id} ({why})")
    return lines


def _check_axis_value(ck, w, key, v, ids, job, read_roots, allow_outside) -> None:
    kind, example = _COND_KEYS[key]
    if key in ("snr_db", "av_offset_ms"):
        if not _is_num(v):
            ck.fail(w, f"value {v!r} is a {type(v).__name__}, not a number",
                    f"write numbers without quotes: {example}")
        if key == "av_offset_ms" and not math.isfinite(v):
            ck.fail(w, f"value {v!r} is not finite", f"give offsets in ms, e.g. {example}")
        if key == "snr_db" and (math.isnan(v) or v == -math.inf):
            ck.fail(w, f"value {v!r} is not a usable SNR", f"use dB values or inf for no noise: {example}")
        return
    if not isinstance(v, str):
        ck.fail(w, f"value {v!r} is a {type(v).__name__}, not a string", f"write e.g. {example}")
    if key == "head":
        if v in HEAD_FIXED:
            return
        if v.startswith("other:") and v[6:] in ids:
            return
        if v.startswith("other:"):
            ck.fail(w, f"head '{v}' names no [[stimulus]] id", f"use other:<id> with one of {', '.join(sorted(ids))}")
        ck.fail(w, f"unknown head motion '{v}'", f"use {', '.join(HEAD_FIXED)} or other:<stimulus id>")
    if key == "blinks":
        if v not in BLINKS:
            ck.fail(w, f"unknown blink condition '{v}'", f"use {' or '.join(repr(b) for b in BLINKS)}")
        return
    if key == "gaze":
        from estimation.eyes import parse_gaze

        try:
            parse_gaze(v)
        except AvstimError:
            ck.fail(w, f"unknown gaze condition '{v}'",
                    'use "camera" or "averted:<deg>" with deg between -90 and 90, e.g. gaze = ["camera", "averted:10"]')
        return
    if key == "audio_from":
        if v not in AUDIO_OWN and v not in ids:
            ck.fail(w, f"audio_from '{v}' names no [[stimulus]] id",
                    f"use \"self\", \"congruent\" or one of {', '.join(sorted(ids))}")
        return
    if key == "noise" and v not in NOISES_FIXED:
        _resolve(ck, w, v, job.root, read_roots, allow_outside=allow_outside, must_exist="file")


def noise_path(job: Job, value: str) -> Path | None:
    if value in NOISES_FIXED:
        return None
    p = Path(value).expanduser()
    return (job.path.parent / p).resolve() if not p.is_absolute() else p.resolve()


def _check_align(ck, job: Job) -> None:
    a = job.audio_align
    if a in ("onset", "start"):
        return
    m = re.fullmatch(r"word:(\d+)", a)
    if not m:
        ck.fail(("job", "audio_align"), f"unknown alignment '{a}'",
                'use "onset" (speech onsets), "start" (file starts) or "word:N" (N-th word, from 1)')
    if int(m.group(1)) < 1:
        ck.fail(("job", "audio_align"), "words are counted from 1", 'write e.g. audio_align = "word:1"')
    if "audio_from" in job.axes:
        for st in job.stimuli:
            if st.alignment is None:
                ck.fail(("job", "audio_align"), f"'{a}' needs word alignments but [[stimulus]] '{st.id}' has none",
                        'add alignment = "<npz with word_labels, word_times>" to it or use audio_align = "onset"')


def _check_out_dir(ck, text: str, out: Path) -> None:
    """``out`` must be a folder or creatable as one (:func:`render.atomic.output_blocker`)."""
    from render.atomic import output_blocker

    blocked = output_blocker(out, include_self=True)
    if blocked is None:
        return
    where, why = blocked
    if why == "readonly":
        ck.fail(("job", "out"), f"cannot create or write the output folder {out}: {where} is not writable",
                "choose a folder you can write to, or fix its permissions")
    what = "is" if where == out.absolute() else f"lies below {where}, which is"
    ck.fail(("job", "out"), f"output folder '{text}' {what} " + ("a file, not a folder" if why == "file" else
            "a symbolic link to a missing place"), "move that file away or point out to a folder")


def track_file_kind(path) -> str:
    """'facetrack' or 'grid' for a track file (:data:`TRACK_FILE`); ValueError saying what
    the file is otherwise (:func:`estimation.markers.motion_file_kind`, which the plan reads it with)."""
    from estimation.markers import motion_file_kind

    return motion_file_kind(path)


def _check_track(ck, where: tuple, text: str, path: Path, sid: str) -> None:
    try:
        track_file_kind(path)
    except ValueError as exc:
        ck.fail(where, f"stimulus '{sid}': '{text}' is not a track file ({exc})",
                f"pass {TRACK_FILE} as track, e.g. a ../shared/data/grid_s1/<id>.npz")


def _check_display(ck, job: Job, allow_outside: bool) -> None:
    """Parse ``[job] display`` with the parser render uses (render.output.display_profile);
    ``lut:PATH`` and ``.json`` paths are relative to the job file and confined like the other inputs."""
    from render.output import display_profile

    w = ("job", "display")
    text = job.display
    spec, files = text, []
    name, _, rest = text.partition(":")
    if name == "lut" and rest:
        p = _resolve(ck, w, rest, job.root, job.read_roots, allow_outside=allow_outside, must_exist="file")
        spec, files = f"lut:{p}", [p]
    elif text.lower().endswith(".json"):
        p = _resolve(ck, w, text, job.root, job.read_roots, allow_outside=allow_outside, must_exist="file")
        spec, files = str(p), [p]
    try:
        prof = display_profile(spec)
    except AvstimError as exc:
        ck.fail(w, str(exc).rstrip("."), 'write e.g. display = "srgb", "bt1886:L_W=120,L_B=0.1", '
                '"gamma:a=0,b=0,k=1,gamma=2.2", "lut:lut.txt" or "display.json" (paths relative to the job file)')
    if prof.name == "lut" and prof.lut_path and Path(prof.lut_path) not in files:
        files.append(Path(prof.lut_path))
    job.display_spec, job.display_files = spec, tuple(files)


def _check_names(ck, job: Job) -> None:
    from render.video import PRESETS
    from scenes import presets

    if job.scene not in presets.PRESETS:
        ck.fail(("job", "scene"), f"unknown scene preset '{job.scene}'",
                f"use one of {', '.join(sorted(presets.PRESETS))}")
    if job.denoise is not None and job.denoise not in presets.DENOISE_METHODS:
        ck.fail(("job", "denoise"), f"unknown denoiser '{job.denoise}'",
                f"use one of {', '.join(presets.DENOISE_METHODS)}")
    if job.texture_filter is not None and job.texture_filter not in presets.TEXTURE_FILTERS:
        ck.fail(("job", "texture_filter"), f"unknown texture filter '{job.texture_filter}'",
                f"use one of {', '.join(presets.TEXTURE_FILTERS)} ('auto': the nearest texel where the frame "
                "minifies a skin map, else bilinear)")
    from render.exr import EXR_COMPRESSION

    if job.exr_compression not in EXR_COMPRESSION:
        ck.fail(("job", "exr_compression"), f"unknown EXR compression '{job.exr_compression}'",
                f"use one of {', '.join(EXR_COMPRESSION)} (all lossless; smaller, lossy frames: exr_half = true)")
    if job.video_preset not in PRESETS:
        ck.fail(("job", "video_preset"), f"unknown video preset '{job.video_preset}'",
                f"use one of {', '.join(PRESETS)}")
    from estimation.face import FACE_METHODS
    from estimation.head import HEAD_METHODS

    for key, valid in (("face_method", FACE_METHODS), ("head_method", HEAD_METHODS)):
        v = getattr(job, key)
        if v is not None and v not in valid:
            ck.fail(("job", key), f"unknown estimator '{v}'", f"use one of {', '.join(valid)}")


def _grid_alignment(track: Path | None) -> Path | None:
    """A GRID motion .npz carries its word alignment; use it when no other is given."""
    if track is None or track.suffix != ".npz":
        return None
    import numpy as np

    try:
        with np.load(track, allow_pickle=False) as z:
            return track if "word_labels" in z.files and "word_times" in z.files else None
    except Exception:  # noqa: BLE001 - unreadable files are reported when the track is loaded
        return None


# [job.slurm]: the dask-jobqueue SLURMCluster settings of 'farm run --slurm' (CLI flags override them);
# a key left out is left to the site's dask-jobqueue config (jobqueue.slurm.*).
_WALLTIME = re.compile(r"^(?:\d+-\d+(?::\d+){0,2}|\d+(?::\d+){0,2})$")  # sbatch --time formats
_SLURM_WORD = re.compile(r"^[^\s'\"\\;#]+$")


def _is_bytes(v) -> bool:
    from dask.utils import parse_bytes

    try:
        return isinstance(v, str) and parse_bytes(v) > 0
    except ValueError:
        return False


SLURM_KEYS = {
    "job_extra_directives": _Key(lambda v: isinstance(v, list) and all(
        isinstance(x, str) and x.startswith("-") and "\n" not in x for x in v),
        'a list of sbatch options, each starting with "-" (written as "#SBATCH OPTION")',
        'job_extra_directives = ["--gres=gpu:1", "--constraint=avx2"]'),
    "cores": _Key(lambda v: _is_int(v) and v >= 1, "a positive integer (cores per SLURM job)", "cores = 4"),
    "processes": _Key(lambda v: _is_int(v) and v >= 1, "a positive integer (worker processes per SLURM job)",
                      "processes = 4"),
    "memory": _Key(_is_bytes, 'a memory size string (per SLURM job)', 'memory = "8GB"'),
    "walltime": _Key(lambda v: isinstance(v, str) and bool(_WALLTIME.match(v)),
                     'an sbatch time limit ("MM", "HH:MM:SS" or "D-HH:MM:SS")', 'walltime = "02:00:00"'),
    "account": _Key(lambda v: isinstance(v, str) and bool(_SLURM_WORD.match(v)), "a SLURM account name",
                    'account = "lab123"'),
    "qos": _Key(lambda v: isinstance(v, str) and bool(_SLURM_WORD.match(v)), "a SLURM QOS name", 'qos = "short"'),
    "queue": _Key(lambda v: isinstance(v, str) and bool(_SLURM_WORD.match(v)), "a SLURM partition name",
                  'queue = "cpu"'),
}


def slurm_problem(key: str, value) -> str | None:
    """Why ``value`` is not a valid ``[job.slurm]`` ``key`` (for the CLI flags too), or None."""
    spec = SLURM_KEYS[key]
    if spec.check(value):
        return None
    return f"{value!r} is not {spec.kind}; write e.g. {spec.example}"


def _job_slurm(ck: _Checker, table: dict) -> dict:
    """The checked ``[job.slurm]`` table (empty when the file has none)."""
    _check_keys(ck, ("job", "slurm"), table, SLURM_KEYS)
    cores, procs = table.get("cores"), table.get("processes")
    if cores is not None and procs is not None and cores != procs:
        ck.fail(("job", "slurm", "processes"), f"cores = {cores} with processes = {procs} gives each Dask worker "
                f"{cores / procs:g} threads, but the farm's workers are single-threaded (bit-identical frames)",
                "set processes = cores (one worker per core) or leave processes out")
    return dict(table)
