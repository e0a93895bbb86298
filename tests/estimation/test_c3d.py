"""C3D import (estimation/c3d.py): trials written with ezc3d from a synthetic talker whose head-frame
markers and head motion are known, in a Qualisys-style (mm, 100 Hz, analog microphone) and a
Vicon-style (m, 200 Hz, "Subject:" labels, y up, WAV beside) export; round trips, the recording
folder's use by training and rendering, and the bad-input table."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimation.c3d import INNER_LIP_NAMES, LAYOUT_MARKERS, import_c3d, load_marker_map, read_trial
from render.errors import AvstimError

EX = Path(__file__).resolve().parents[2] / "examples" / "c3d"
HEAD = {"NASION": (0.0, 0.0, 0.0), "FHEAD": (0.0, 45.0, 8.0), "HEAD_L": (-72.0, 25.0, -70.0),
        "HEAD_R": (72.0, 25.0, -70.0)}
# GRID-like head-frame positions (mm; x subject's right, y up, z forward), exactly left/right symmetric
BASE = {"chin_mid": (0, -119, -9), "chin_left": (-13, -118, -11), "ul_mid": (0, -76, 3), "ul_left": (-16, -77, -1),
        "ll_mid": (0, -99, -3), "ll_left": (-16, -95, -6), "lc_left": (-27, -84, -17),
        "cheek_mid_left": (-42, -52, -13), "cheek_low_left": (-40, -98, -27), "jaw_left": (-57, -93, -63),
        "nose_tip": (0, -51, 20), "ul_inner_mid": (0, -84, 0), "ul_inner_left": (-9, -84, -2),
        "ll_inner_mid": (0, -87, 0), "ll_inner_left": (-9, -87, -2), "lc_inner_left": (-25, -85, -15)}
for _n, _p in list(BASE.items()):
    if _n.endswith("_left"):
        BASE[_n[:-5] + "_right"] = (-_p[0], _p[1], _p[2])
# styles: GRID head-frame axes -> lab axes (columns: where GRID x, y, z go), label of each layout name
QUALISYS = {"axes": np.array([[0, 0, 1], [-1, 0, 0], [0, 1, 0]], float), "scale": 1.0, "units": "mm", "rate": 100,
            "label": lambda n: "Q_" + n.upper(), "map": EX / "qualisys_map.toml", "origin": (500.0, 300.0, 1200.0)}
VICON = {"axes": np.diag([-1.0, 1.0, 1.0]), "scale": 1e-3,
         "units": "m", "rate": 200, "label": lambda n: "Talker:" + "".join(w.title() for w in n.split("_")),
         "map": EX / "vicon_map.json", "origin": (-150.0, 1600.0, 400.0)}


def _truth(audio, sr, rate, seconds, seed):
    """Head-frame markers (T, 26, 3) (jaw following the audio's loudness) and head motion of one trial."""
    T = int(round(seconds * rate))
    t = np.arange(T) / rate
    hop = sr / rate
    rms = np.array([np.sqrt(np.mean(audio[int(i * hop): int(i * hop + hop)] ** 2) + 1e-9) for i in range(T)])
    z = np.log(rms)
    k = int(0.12 * rate)  # a jaw smoother than the 10 Hz low-pass of the import
    z = np.convolve(np.pad((z - z.mean()) / (z.std() + 1e-9), k, mode="edge"), np.ones(k) / k, mode="same")[k:-k]
    names = list(LAYOUT_MARKERS) + list(INNER_LIP_NAMES)
    m = np.repeat(np.array([BASE[n] for n in names], float)[None], T, 0)
    jaw = [i for i, n in enumerate(names) if n.startswith(("ll_", "chin_"))]
    m[:, jaw, 1] -= 2.5 * z[:, None]
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 6)
    rot = np.stack([2.0 * np.sin(2 * np.pi * 0.7 * t + ph[0]), 1.5 * np.sin(2 * np.pi * 0.4 * t + ph[1]),
                    1.0 * np.sin(2 * np.pi * 0.5 * t + ph[2])], 1)
    tr = np.stack([3.0 * np.sin(2 * np.pi * 0.3 * t + ph[3]), 2.0 * np.sin(2 * np.pi * 0.6 * t + ph[4]),
                   1.0 * np.sin(2 * np.pi * 0.2 * t + ph[5])], 1)
    return names, m, np.concatenate([rot, tr], 1)


def _write_trial(path, style, audio, sr, *, seed=0, seconds=1.2, gaps=None, drop=(), wav=False, analog_rate=16000,
                 audio_cut=0.0, flat_tail=0.0, head_noise=None):
    """One synthetic C3D trial; returns (head-frame markers (T, 26, 3), pose (T, 6)) at the C3D rate."""
    import ezc3d
    import soundfile as sf

    rate = style["rate"]
    names, m, pose = _truth(audio, sr, rate, seconds, seed)
    R = Rotation.from_euler("xyz", pose[:, :3], degrees=True).as_matrix()
    head = np.array(list(HEAD.values()))
    allp = np.concatenate([m, np.repeat(head[None], len(m), 0)], axis=1)  # head frame (GRID camera-like axes)
    world = np.einsum("nij,nkj->nki", R, allp) + pose[:, None, 3:]
    lab = (world @ style["axes"].T + np.array(style["origin"])) * style["scale"]
    labels = [style["label"](n) for n in names] + [style["label"](h) for h in HEAD]
    keep = [i for i in range(len(labels)) if i >= len(names) or names[i] not in drop]
    lab = lab + np.random.default_rng(seed + 1).normal(scale=0.02 * style["scale"], size=lab.shape)
    for name, sd in (head_noise or {}).items():  # a loose head marker (skin over a muscle, a wobbly band)
        j = labels.index(style["label"](name))
        lab[:, j] += np.random.default_rng(seed + 2).normal(scale=sd * style["scale"], size=lab[:, j].shape)
    for (name, a, b) in gaps or ():
        lab[a:b, labels.index(style["label"](name))] = np.nan
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels[i] for i in keep)
    c["parameters"]["POINT"]["UNITS"]["value"] = [style["units"]]
    pts = np.ones((4, len(keep), len(lab)))
    pts[:3] = lab[:, keep].transpose(2, 1, 0)
    c["data"]["points"] = pts
    n = int(round(seconds * sr))
    x = audio[:n]
    if wav:
        sf.write(path.with_suffix(".wav"), x[: int(len(x) * (1 - audio_cut))], sr)
    else:
        from estimation.audio import resample

        y = resample(x, sr, analog_rate)[: len(lab) * analog_rate // rate]
        y = np.concatenate([y, np.zeros(len(lab) * analog_rate // rate - len(y))])
        if flat_tail:
            y[int(len(y) * (1 - flat_tail)):] = 0.0
        c["parameters"]["ANALOG"]["RATE"]["value"] = [analog_rate]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = ("Force1", "Mic")
        c["data"]["analogs"] = np.stack([np.zeros_like(y), 0.05 * y])[None]
    c.write(str(path))
    return m, pose


@pytest.fixture(scope="module")
def speech(arctic):
    import soundfile as sf

    x, sr = sf.read(arctic)
    return x, sr


def _session(folder, style, speech, n=3, **kw):
    folder.mkdir(parents=True, exist_ok=True)
    x, sr = speech
    out = []
    for k in range(n):
        seg = x[int((0.2 + 0.9 * k) * sr):]
        out.append(_write_trial(folder / f"trial {k + 1}.c3d", style, seg, sr, seed=k,
                                wav=style is VICON, **kw))
    return out


def test_example_maps_load():
    q, v = load_marker_map(EX / "qualisys_map.toml"), load_marker_map(EX / "vicon_map.json")
    assert list(q.markers) == list(LAYOUT_MARKERS) and list(q.inner_lips) == list(INNER_LIP_NAMES)
    assert q.audio_channel == "Mic" and v.audio_channel is None and v.up == (0.0, 1.0, 0.0)
    assert q.head == ("Q_NASION", "Q_FHEAD", "Q_HEAD_L", "Q_HEAD_R") and q.origin == "Q_NASION"


@pytest.mark.parametrize("style", [QUALISYS, VICON], ids=["qualisys", "vicon"])
def test_c3d_round_trip(tmp_path, speech, style):
    """ezc3d file -> read_trial: markers in mm for mm and m files, the rate, the analog audio, gaps as NaN."""
    x, sr = speech
    f = tmp_path / "t.c3d"
    gap = ("cheek_mid_left", 30, 41)
    _write_trial(f, style, x, sr, gaps=[gap], wav=style is VICON)
    mmap = load_marker_map(style["map"])
    tr = read_trial(f, mmap)
    assert tr.rate == style["rate"] and tr.units == style["units"] and tr.points.shape[0] == int(1.2 * style["rate"])
    nas = tr.get([mmap.origin])[:, 0]
    assert np.all(np.abs(np.nanmean(nas, 0) - np.array(style["origin"])) < 10.0)  # mm whatever the file's unit
    g = tr.get([mmap.markers[gap[0]]])[:, 0, 0]
    assert np.flatnonzero(np.isnan(g)).tolist() == list(range(30, 41))
    assert np.isfinite(tr.points[:, [i for i, lab in enumerate(tr.labels) if lab != mmap.markers[gap[0]]]]).all()
    if style is QUALISYS:  # analog microphone: the Mic channel, peak-normalised, at its own rate
        assert tr.audio_rate == 16000 and tr.audio_source.endswith(":Mic")
        assert abs(np.max(np.abs(tr.audio)) - 0.9) < 1e-6 and tr.audio_gain > 1
        ref = x[: len(tr.audio)]
        assert np.corrcoef(tr.audio, ref - ref.mean())[0, 1] > 0.99
    else:
        assert tr.audio_rate == sr and tr.audio_source.endswith(".wav")


@pytest.mark.parametrize("style", [QUALISYS, VICON], ids=["qualisys", "vicon"])
def test_import_recovers_head_frame_markers_and_pose(tmp_path, speech, style):
    """Imported markers (25 fps, head frame) and head pose match the synthetic truth."""
    r = style["rate"]
    truth = _session(tmp_path / "c3d", style, speech, gaps=[("jaw_left", int(0.5 * r), int(0.56 * r))])
    (tmp_path / "c3d" / "trial 1.TextGrid").write_text(_textgrid_long(), encoding="utf-16")
    man = import_c3d([tmp_path / "c3d"], style["map"], tmp_path / "rec", tracks=False)
    m = json.loads(man.read_text())
    assert [u["id"] for u in m["utterances"]] == ["trial_1", "trial_2", "trial_3"] and m["fps"] == 25.0
    step = style["rate"] // 25
    for uid, (mt, pt) in zip(["trial_1", "trial_2", "trial_3"], truth):
        with np.load(tmp_path / "rec" / f"{uid}.npz") as z:
            markers, inner, pose, valid = z["markers"], z["inner_lips"], z["head_pose"], z["valid"]
            assert list(z["marker_names"]) == list(LAYOUT_MARKERS) and float(z["fps"]) == 25.0
            assert markers.shape == (30, 18, 3) and inner.shape == (30, 8, 3)
        want = mt[::step]
        ok = valid.copy()
        ok[[0, -1]] = False  # filter edges
        err = np.abs(markers[ok] - want[ok, :18])
        assert np.percentile(err, 95) < 0.3 and err.max() < 1.0
        assert np.abs(inner[ok] - want[ok, 18:]).max() < 1.0
        d = pose[ok] - pose[ok].mean(0) - (pt[::step][ok] - pt[::step][ok].mean(0))
        assert np.abs(d[:, :3]).max() < 0.15 and np.abs(d[:, 3:]).max() < 0.5  # deg, mm
    with np.load(tmp_path / "rec" / "trial_1.npz") as z:  # the gap, 0.50-0.56 s: about frames 12..14 at 25 fps
        gap_frames = np.flatnonzero(~np.isfinite(z["markers"][:, LAYOUT_MARKERS.index("jaw_left"), 0]))
        assert set(gap_frames) >= {13} and gap_frames.min() >= 12 - 1 and gap_frames.max() <= 14 + 1
        assert not z["valid"][gap_frames].any() and z["valid"].sum() == 30 - len(gap_frames)
        assert list(z["word_labels"]) == ["sil", "bin", "blüe", "sil"] and z["word_times"][1].tolist() == [0.2, 0.5]
        assert list(z["phone_labels"])[:3] == ["sil", "b", "ɪ"]
    with np.load(tmp_path / "rec" / "head_reference.npz") as z:
        assert z["reference_shape_mm"].shape == (4, 3) and abs(z["stable_weight"].sum() - 1) < 1e-9
        assert np.abs(z["reference_shape_mm"] - np.array(list(HEAD.values()))).max() < 0.2


def test_noisy_head_marker_is_down_weighted(tmp_path, speech):
    """The weighted Procrustes (grid_s1 README step 6): a head marker with 1.5 mm of jitter gets a smaller
    weight, and the pose stays close to the truth."""
    truth = _session(tmp_path / "c3d", QUALISYS, speech, n=2, head_noise={"FHEAD": 1.5})
    import_c3d([tmp_path / "c3d"], QUALISYS["map"], tmp_path / "rec", tracks=False)
    with np.load(tmp_path / "rec" / "head_reference.npz") as z:
        w = dict(zip(z["head_marker_labels"], z["stable_weight"]))
        assert w["Q_FHEAD"] < 0.5 * min(w["Q_NASION"], w["Q_HEAD_L"], w["Q_HEAD_R"])
        assert z["residual_rms_mm"][list(z["head_marker_labels"]).index("Q_FHEAD")] > 1.0
    from estimation.c3d import head_frame
    from estimation.rigid import rigid_pose

    mmap = load_marker_map(QUALISYS["map"])
    trials = [read_trial(tmp_path / "c3d" / f"trial {k}.c3d", mmap) for k in (1, 2)]
    frame = head_frame(trials, mmap)
    H = frame.to_frame(trials[0].get(frame.labels))
    want = truth[0][1][:, :3] - truth[0][1][:, :3].mean(0)
    err = {}
    for name, w in (("weighted", frame.weights), ("unweighted", None)):
        rot = rigid_pose(H, frame.reference, weights=w)[:, :3]
        err[name] = float(np.sqrt(np.mean((rot - rot.mean(0) - want) ** 2)))
    assert err["weighted"] < 0.6 * err["unweighted"], err


def test_imported_folder_trains_and_renders(tmp_path, speech):
    """Both styles' folders pass training's loader and train (train_all, as 'estimate train' with the linear
    face and head methods only, to keep it short); a measured track renders with 'render --track'."""
    from estimation.track import FaceTrack
    from estimation.train import load_dataset, train_all
    from render.cli import main

    for name, style in (("q", QUALISYS), ("v", VICON)):
        _session(tmp_path / f"c3d_{name}", style, speech, n=3)
        assert main(["estimate", "import-c3d", str(tmp_path / f"c3d_{name}"), "--map", str(style["map"]),
                     "--out", str(tmp_path / f"rec_{name}")]) == 0
        ds = load_dataset(tmp_path / f"rec_{name}", progress=False)
        assert len(ds.utterances) == 3 and ds.fps == 25.0 and len(ds.marker_names) == 26
    out = train_all(tmp_path / "rec_v", tmp_path / "models", face_methods=("linear",), head_methods=("linear",),
                    progress=False)
    assert {"pca", "face_linear", "head_linear"} <= set(out)
    track_path = tmp_path / "rec_q" / "tracks" / "trial_1.npz"
    track = FaceTrack.load(track_path)
    assert track.n_frames == 30 and track.fps == 25.0 and track.source.startswith("measured:")
    assert np.std(track.face_pcs[:, 0]) > 0  # the measured jaw motion is in the track
    assert main(["render", "--audio", str(tmp_path / "rec_q" / "trial_1.flac"), "--track", str(track_path),
                 "--size", "32x24", "--spp", "1", "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert (tmp_path / "out" / "trial_1.json").is_file()


def _bad(tmp_path, speech, case):
    x, sr = speech
    f = tmp_path / "bad.c3d"
    if case == "missing marker":
        _write_trial(f, QUALISYS, x, sr, drop=("ul_mid",))
    elif case == "lip gaps":
        _write_trial(f, QUALISYS, x, sr, gaps=[("ll_left", 10, 40)])  # 30 of 120 frames
    elif case == "short wav":
        _write_trial(f, VICON, x, sr, wav=True, audio_cut=0.3)
        return f, VICON["map"]
    elif case == "flat analog tail":
        _write_trial(f, QUALISYS, x, sr, flat_tail=0.4)
    elif case == "slow analog":
        _write_trial(f, QUALISYS, x, sr, analog_rate=1000)
    elif case == "no audio":
        _write_trial(f, VICON, x, sr, wav=False)
        return f, VICON["map"]
    return f, QUALISYS["map"]


@pytest.mark.parametrize("case, match", [
    ("missing marker", r"bad\.c3d: marker 'Q_UL_MID' of the map qualisys_map\.toml is not in this C3D"),
    ("lip gaps", r"bad\.c3d: lip marker 'Q_LL_LEFT' \(ll_left\) has gaps in 25% of its 120 frames \(more than 20%\)"),
    ("short wav", r"bad\.wav: the audio holds 0\.840 s of sound but marker 'ChinMid' covers 1\.195 s"),
    ("flat analog tail", r"bad\.c3d:Mic: the audio holds 0\.720 s of sound but marker 'Q_CHIN_MID' covers 1\.190 s"),
    ("slow analog", r"bad\.c3d: audio channel 'Mic' is sampled at 1000 Hz; speech needs at least 8000 Hz"),
    ("no audio", r"bad\.c3d: no audio: the map .*vicon_map\.json names no analog channel"),
])
def test_bad_c3d(tmp_path, speech, case, match):
    f, mp = _bad(tmp_path, speech, case)
    with pytest.raises(AvstimError, match=match) as e:
        import_c3d([f], mp, tmp_path / "rec")
    assert "\n" not in str(e.value)
    assert not (tmp_path / "rec").exists()  # checked before anything is written


@pytest.mark.parametrize("text, match", [
    ('[markers]\nlip = "X"\n', r"m\.toml: field 'markers\.lip' is not a layout name"),
    ('[markers]\nul_mid = "A"\nll_mid = "B"\nlc_left = "C"\n[head]\nmarkers = ["A", "B"]\n',
     r"m\.toml: field 'head\.markers' must list at least 3"),
    ('[markers]\nul_mid = "A"\nll_mid = "A"\nlc_left = "C"\n', r"m\.toml: C3D label 'A' is mapped onto more than one"),
    ('[markers]\nul_mid = "A"\nll_mid = "B"\nlc_left = "C"\n[head]\nmarkers = ["H1", "H2", "H3"]\nup = "up"\n',
     r"m\.toml: field 'head\.up' is 'up'"),
    ('[marker]\n', r"m\.toml: field 'marker' is not known"),
    ('[markers\n', r"m\.toml: not a readable marker map \(TOMLDecodeError"),
])
def test_bad_marker_map(tmp_path, text, match):
    (tmp_path / "m.toml").write_text(text)
    with pytest.raises(AvstimError, match=match):
        load_marker_map(tmp_path / "m.toml")


def _textgrid_long():
    return """File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0
xmax = 1.2
tiers? <exists>
size = 2
item []:
    item [1]:
        class = "IntervalTier"
        name = "words"
        xmin = 0
        xmax = 1.2
        intervals: size = 4
        intervals [1]:
            xmin = 0
            xmax = 0.2
            text = ""
        intervals [2]:
            xmin = 0.2
            xmax = 0.5
            text = "bin"
        intervals [3]:
            xmin = 0.5
            xmax = 0.9
            text = "blüe"
        intervals [4]:
            xmin = 0.9
            xmax = 1.2
            text = ""
    item [2]:
        class = "IntervalTier"
        name = "phones"
        xmin = 0
        xmax = 1.2
        intervals: size = 3
        intervals [1]:
            xmin = 0
            xmax = 0.2
            text = ""
        intervals [2]:
            xmin = 0.2
            xmax = 0.3
            text = "b"
        intervals [3]:
            xmin = 0.3
            xmax = 1.2
            text = "ɪ"
"""
