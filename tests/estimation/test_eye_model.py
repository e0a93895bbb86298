"""Eye-state models (issue 16 items 2-3): blinks timed to speech, gaze held on the camera."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimation.eyes import (
    EYE_STATE_NAMES,
    blink_curve,
    camera_target,
    eye_state,
    eye_state_for_mode,
    parse_gaze,
    speech_pauses,
)
from estimation.eyes.blinks import Blink
from render.errors import AvstimError

SR = 16000


def synthetic_speech(seed=0, duration_s=60.0):
    """Phrases (1-3 s of a 120 Hz harmonic voice, 4 Hz syllable modulation) separated by silent
    pauses of 0.3-1.2 s, at -50 dB background noise; returns (audio, [(pause start, end)])."""
    rng = np.random.default_rng(seed)
    parts, pauses, t = [], [], 0.0
    while t < duration_s:
        d = rng.uniform(1.0, 3.0)
        n = int(d * SR)
        tt = np.arange(n) / SR
        voice = sum(np.sin(2 * np.pi * 120 * k * tt) / k for k in range(1, 8))
        env = 0.5 - 0.5 * np.cos(2 * np.pi * 4.0 * tt)
        parts.append(0.2 * voice * (0.3 + 0.7 * env) * np.minimum(1, np.minimum(tt, d - tt) / 0.02))
        t += d
        p = rng.uniform(0.3, 1.2)
        pauses.append((t, t + p))
        parts.append(np.zeros(int(p * SR)))
        t += p
    x = np.concatenate(parts)
    x = x + 10 ** (-50 / 20) * rng.standard_normal(len(x)) * 0.2
    return x, pauses


def grid_concat(grid_dir, n=20, gap_s=0.3):
    """n GRID utterances with gap_s of silence between them; pauses from the word alignments
    (sil/sp >= 150 ms, merged with the gaps)."""
    import soundfile as sf

    ids = json.loads((grid_dir / "manifest.json").read_text())["utterances"][:n]
    parts, pauses, t = [], [], 0.0
    for u in ids:
        x, sr = sf.read(grid_dir / f"{u['id']}.flac")
        assert sr == SR
        with np.load(grid_dir / f"{u['id']}.npz") as z:
            for lab, (a, b) in zip(z["word_labels"], z["word_times"]):
                if str(lab) in ("sil", "sp") and b - a >= 0.15 and a > 0:
                    pauses.append((t + a, t + len(x) / SR + gap_s if b >= 2.9 else t + b))
        parts += [x, np.zeros(int(gap_s * SR))]
        t += len(x) / SR + gap_s
    return np.concatenate(parts), pauses


def check_blinks(audio, pauses, seed):
    D = len(audio) / SR
    fps = 25.0
    T = int(round(fps * D))
    e = eye_state(audio, SR, np.zeros((T, 6)), fps=fps, seed=seed)
    ev = e.meta["blink_events"]
    rate = 60.0 * len(ev) / D
    assert 10 <= rate <= 32, rate
    onsets = np.array([b["onset_s"] for b in ev])
    # each blink 100-500 ms, closing faster than opening
    for b in ev:
        d = b["close_s"] + b["hold_s"] + b["open_s"]
        assert 0.1 <= d <= 0.5, b
        assert b["close_s"] < b["open_s"], b
    # durations measured on the sampled lid curve at 1 kHz: the lid above 2 % of its closure
    t = np.arange(0, D, 0.001)
    c = blink_curve([Blink(**b) for b in ev], t)
    run = np.diff(np.concatenate([[0], (c > 0.02).astype(int), [0]]))
    lengths = (np.flatnonzero(run == -1) - np.flatnonzero(run == 1)) * 0.001
    assert len(lengths) == len(ev)
    assert lengths.min() >= 0.09 and lengths.max() <= 0.5, (lengths.min(), lengths.max())
    starts = np.array([a for a, _ in pauses])
    near = [np.any(np.abs(o - starts) <= 0.3) or (D - o) <= 0.3 for o in onsets]
    return rate, float(np.mean(near)), e


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_blinks_over_60s_of_grid_speech(grid_dir, seed):
    audio, aligned = grid_concat(grid_dir)
    assert len(audio) / SR >= 60
    # pauses as the acceptance defines them (>= 150 ms below the speech level), found from the energy;
    # the detector finds the pauses of the corpus's word alignments
    found = speech_pauses(audio, SR).intervals
    assert np.mean([np.min(np.abs(found[:, 0] - a)) <= 0.1 for a, _ in aligned]) >= 0.8
    rate, near, _ = check_blinks(audio, [tuple(p) for p in found], seed)
    assert near >= 0.6, (rate, near)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_blinks_over_60s_of_synthetic_speech(seed):
    audio, pauses = synthetic_speech(seed)
    rate, near, e = check_blinks(audio, pauses, seed)
    assert near >= 0.6, (rate, near)
    # the model's own pause detector finds the constructed pauses
    found = np.array(e.meta["pauses_s"])
    for a, b in pauses[:-1]:
        assert np.any(np.abs(found[:, 0] - a) < 0.05), (a, found[:5])


def test_blinks_cluster_after_pause_onsets_more_than_chance():
    audio, pauses = synthetic_speech(7)
    _, near, e = check_blinks(audio, pauses, 3)
    D = len(audio) / SR
    starts = np.array([a for a, _ in pauses])
    # share of the recording within 300 ms of a pause onset: what uniform onsets would give
    t = np.arange(0, D, 0.01)
    chance = np.mean([np.any(np.abs(x - starts) <= 0.3) for x in t])
    assert near > chance + 0.25, (near, chance)


def _world_gaze(head_pose, state):
    """Independent of the module: R_head R_eye z in the GRID frame."""
    R_head = Rotation.from_euler("xyz", head_pose[:, :3], degrees=True)
    R_eye = Rotation.from_euler("xyz", np.column_stack([state[:, 3], state[:, 2], 0 * state[:, 2]]), degrees=True)
    return (R_head * R_eye).apply([0.0, 0.0, 1.0])


def _camera_dirs(head_pose, scene="perception"):
    cam = camera_target(scene) * np.array([-1.0, 1.0, 1.0])  # model frame -> GRID frame
    d = cam[None] - head_pose[:, 3:]  # the eye (head origin) moves with the head
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _angle(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(1), -1, 1)))


def test_world_gaze_stays_on_the_camera_under_f0_head_motion(grid_dir):
    from estimation.audio import load_audio
    from estimation.pipeline import estimate_track

    x, sr = load_audio(grid_dir / "bbaf3s.flac")
    tr = estimate_track(x, sr, fps=25.0)
    assert np.ptp(tr.head_pose[:, 0]) > 1.0  # the head does move
    e = eye_state(x, sr, tr.head_pose, fps=25.0, seed=0)
    err = _angle(_world_gaze(tr.head_pose, e.state), _camera_dirs(tr.head_pose))
    t = np.arange(tr.n_frames) / 25.0
    in_blink = np.zeros(tr.n_frames, bool)
    for b in e.meta["blink_events"]:
        in_blink |= (t >= b["onset_s"]) & (t <= b["onset_s"] + b["close_s"] + b["hold_s"] + b["open_s"])
    keep = ~in_blink & ~e.in_saccade
    assert keep.sum() > 0.5 * tr.n_frames
    assert np.mean(err[keep] <= 1.5) >= 0.9, np.percentile(err[keep], [50, 90])
    # without the counter-rotation (eyes fixed in the head at their rest angles) gaze would follow the head
    rest = np.tile(e.state[0, 2:4] * 0 + np.array([0.0, np.degrees(np.arctan2(38.0, 620.0))]), (tr.n_frames, 1))
    fixed = np.column_stack([e.state[:, :2], rest])
    err_fixed = _angle(_world_gaze(tr.head_pose, fixed), _camera_dirs(tr.head_pose))
    assert err_fixed.max() > err[keep].max()


def test_open_mode_no_blinks_and_fixed_gaze():
    audio, _ = synthetic_speech(1, duration_s=20.0)
    T = int(round(25 * len(audio) / SR))
    t = np.arange(T) / 25.0
    pose = np.column_stack([2.0 * np.sin(2 * np.pi * 0.5 * t), 1.5 * np.sin(2 * np.pi * 0.3 * t), 0.5 * np.sin(t),
                            3 * np.sin(t), 2 * np.cos(t), np.zeros(T)])
    e = eye_state_for_mode("open", audio, SR, pose, fps=25.0, seed=5)
    assert e.meta["blink_events"] == [] and e.meta["saccade_events"] == []
    # the lids carry only the gaze term (lid follows the eyes' pitch), no blink
    np.testing.assert_allclose(e.state[:, 0], np.clip(e.state[:, 3] / 45.0, 0, 1), atol=1e-12)
    assert e.state[:, 0].max() < 0.2
    np.testing.assert_array_equal(e.state[:, 0], e.state[:, 1])
    err = _angle(_world_gaze(pose, e.state), _camera_dirs(pose))
    assert err.max() < 1e-4
    # and modelled eyes do blink on the same audio
    s = eye_state_for_mode("speech", audio, SR, pose, fps=25.0, seed=5)
    assert len(s.meta["blink_events"]) >= 3 and s.state[:, 0].max() > 0.7


def test_same_seed_same_state_other_seed_other_blinks():
    audio, _ = synthetic_speech(2, duration_s=20.0)
    T = int(round(25 * len(audio) / SR))
    pose = np.zeros((T, 6))
    a = eye_state(audio, SR, pose, fps=25.0, seed=11)
    b = eye_state(audio, SR, pose, fps=25.0, seed=11)
    c = eye_state(audio, SR, pose, fps=25.0, seed=12)
    np.testing.assert_array_equal(a.state, b.state)
    assert a.meta == b.meta and a.meta["seed"] == 11
    assert [x["onset_s"] for x in a.meta["blink_events"]] != [x["onset_s"] for x in c.meta["blink_events"]]
    assert not np.array_equal(a.state[:, 0], c.state[:, 0])
    # the blinks do not depend on the gaze condition (separate random streams)
    d = eye_state(audio, SR, pose, fps=25.0, seed=11, gaze="averted:10")
    assert d.meta["blink_events"] == a.meta["blink_events"]


def test_the_frame_rate_samples_the_same_eye_movements():
    """One seed at 25 and 50 fps: at the frames both have (every other 50-fps frame) blinks, lids
    and gaze, microsaccades included, are the same (the saccades depended on the length of the
    fixational process's time grid, up to 0.8 deg, until 2026-12-23)."""
    audio, _ = synthetic_speech(1, duration_s=12.0)
    D = len(audio) / SR
    s25 = eye_state(audio, SR, np.zeros((int(round(25 * D)), 6)), fps=25.0, seed=4)
    s50 = eye_state(audio, SR, np.zeros((int(round(50 * D)), 6)), fps=50.0, seed=4)
    assert len(s25.meta["blink_events"]) >= 2  # something to compare
    n = min(len(s25.state), len(s50.state[::2]))
    np.testing.assert_allclose(s25.state[:n], s50.state[::2][:n], atol=1e-9)
    assert np.ptp(s25.state[:n, 2]) > 0.1  # the gaze does move (microsaccades, drift)


def test_averted_gaze_and_sign_convention():
    audio, _ = synthetic_speech(3, duration_s=5.0)
    T = int(round(25 * len(audio) / SR))
    pose = np.zeros((T, 6))
    cam = eye_state(audio, SR, pose, fps=25.0, gaze="camera", microsaccades=False, blinks="none")
    av = eye_state(audio, SR, pose, fps=25.0, gaze="averted:10", microsaccades=False, blinks="none")
    # the camera lies below the eyes (perception preset: 38 mm down at 620 mm): positive pitch = down
    assert cam.state[0, 3] == pytest.approx(np.degrees(np.arctan2(38.0, 620.0)), abs=1e-6)
    assert cam.state[0, 2] == pytest.approx(0.0, abs=1e-9)
    assert av.state[0, 2] == pytest.approx(10.0, abs=0.05)  # toward the subject's right = +yaw
    g = _world_gaze(pose, av.state)
    assert g[0, 0] > 0  # +x (GRID) is the subject's right
    assert _angle(g, _camera_dirs(pose))[0] == pytest.approx(10.0, abs=0.05)
    # a head turned right by 5 deg: the eyes turn left by 5 deg to stay on the camera
    pose[:, 1] = 5.0
    turned = eye_state(audio, SR, pose, fps=25.0, microsaccades=False, blinks="none")
    assert turned.state[0, 2] == pytest.approx(-5.0, abs=0.05)


def test_lid_follows_vertical_gaze():
    audio, _ = synthetic_speech(4, duration_s=4.0)
    T = int(round(25 * len(audio) / SR))
    pose = np.zeros((T, 6))
    pose[:, 0] = np.linspace(-10, 10, T)  # head pitches from up to down: the eyes pitch up to down-compensate
    e = eye_state(audio, SR, pose, fps=25.0, blinks="none", microsaccades=False)
    pitch, lid = e.state[:, 3], e.state[:, 0]
    assert pitch[0] > pitch[-1]  # head down -> eyes up in the head
    assert np.all(np.diff(lid) <= 1e-12) and lid[0] > lid[-1] + 0.2


def test_bad_inputs():
    audio, _ = synthetic_speech(0, duration_s=3.0)
    pose = np.zeros((75, 6))
    for bad in ("left", "averted:", "averted:95", "averted:x"):
        with pytest.raises(AvstimError, match="camera"):
            parse_gaze(bad)
    assert parse_gaze("averted:-7.5") == -7.5
    with pytest.raises(AvstimError, match="head_pose"):
        eye_state(audio, SR, np.zeros((75, 5)), fps=25.0)
    with pytest.raises(AvstimError, match="blink model"):
        eye_state(audio, SR, pose, fps=25.0, blinks="often")
    with pytest.raises(AvstimError, match="seed"):
        eye_state(audio, SR, pose, fps=25.0, seed=-1)
    with pytest.raises(AvstimError, match="--eyes"):
        eye_state_for_mode("closed", audio, SR, pose, fps=25.0)
    assert EYE_STATE_NAMES == ("blink_l", "blink_r", "gaze_yaw_deg", "gaze_pitch_deg")


def test_silent_audio_still_blinks_at_rest():
    x = np.zeros(SR * 30)
    e = eye_state(x, SR, np.zeros((750, 6)), fps=25.0, seed=0)
    assert 4 <= len(e.meta["blink_events"]) <= 20  # rest-rate blinks, no pause peaks
    p = speech_pauses(x, SR)
    assert p.intervals.shape == (1, 2)
