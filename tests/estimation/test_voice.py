"""Voice changes, the formant ratio, the voice-distance report and adaptation (issue 17, items 1-2)."""

import json
import logging

import numpy as np
import pytest

from estimation import voice as V
from render.errors import AvstimError

SR = 16000


def _vowels(formants_scale=1.0, f0=120.0, seconds=2.0, seed=0):
    """A synthetic talker: a glottal pulse train (F0 with a slow vibrato) through a cascade of resonators at
    formant sets of three vowels in turn, every formant and bandwidth scaled by ``formants_scale``."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    n = int(seconds * SR)
    t = np.arange(n) / SR
    phase = np.cumsum(f0 * (1 + 0.05 * np.sin(2 * np.pi * 3 * t)) / SR)
    src = np.diff(np.floor(phase), prepend=0.0) + 0.01 * rng.standard_normal(n)
    vowels = [(700, 1220, 2600, 3400), (300, 2300, 3000, 3700), (500, 900, 2400, 3300)]
    seg = n // len(vowels)
    out = np.zeros(n)
    for k, fs in enumerate(vowels):
        x = src[k * seg:(k + 1) * seg]
        for f in fs:
            f, bw = f * formants_scale, 80.0 * formants_scale
            r = np.exp(-np.pi * bw / SR)
            x = lfilter([1 - r], [1, -2 * r * np.cos(2 * np.pi * f / SR), r * r], x)
        out[k * seg:(k + 1) * seg] = x
    return 0.5 * out / np.max(np.abs(out))


def test_warp_factor_finds_a_formant_shift():
    """A synthetic voice with every formant x1.15 is estimated at ~1.15 (and x0.9 at ~0.9) against the
    unshifted one."""
    ref = V.ltas(_vowels(1.0), SR)
    for scale in (1.15, 0.9):
        alpha = V.warp_factor(V.ltas(_vowels(scale, f0=120.0 * scale), SR), ref, prior=0.0)
        assert alpha == pytest.approx(scale, rel=0.03)
    assert V.warp_factor(ref, ref) == pytest.approx(1.0, abs=1e-3)


def test_change_gender_keeps_the_duration_and_sets_the_pitch():
    pytest.importorskip("parselmouth")
    from estimation.f0 import extract_f0

    x = _vowels(1.0, f0=110.0)
    y = V.change_gender(x, SR, 1.15, 200.0)
    assert y.shape == x.shape and np.max(np.abs(y)) == pytest.approx(np.max(np.abs(x)))
    times = np.arange(5, 45) / 25.0
    assert V.median_f0(extract_f0(y, SR, times)) == pytest.approx(200.0, rel=0.08)
    assert V.warp_factor(V.ltas(y, SR), V.ltas(x, SR)) == pytest.approx(1.15, rel=0.06)


@pytest.mark.parametrize("call, match", [
    (lambda: V.change_gender(np.zeros(100), SR, 1.1), "at least 0.1 s"),
    (lambda: V.change_gender(np.zeros((SR, 2)), SR, 1.1), r"expected mono \(N,\)"),
    (lambda: V.change_gender(np.zeros(SR), SR, 3.0), "ratio in"),
    (lambda: V.warp_factor(np.zeros(10), np.zeros(11)), "expected matching"),
    (lambda: V.ltas(np.zeros((10, 2)), SR), "expected mono"),
    (lambda: V.training_profile([None], [np.zeros(3)]), "no utterance with enough"),
])
def test_bad_input_is_one_clear_error(call, match):
    if "change_gender" in match or "ratio" in match or "0.1 s" in match:
        pytest.importorskip("parselmouth")
    with pytest.raises(AvstimError, match=match):
        call()


def test_voice_report_flags_a_voice_outside_the_trained_range(caplog):
    """The profile of one synthetic talker lies next to its own voice; a voice with formants x1.3 and F0 x2 lies
    outside (a warning naming the file and the adapt command); models without a profile report nothing."""
    talker = [_vowels(1.0, seed=s) for s in range(3)]
    prof = V.training_profile([V.ltas(a, SR) for a in talker], [np.full(50, 120.0)] * 3)
    json.dumps(prof)  # stored in the model file's JSON meta
    own = V.voice_report(_vowels(1.0, seed=7), SR, np.full(50, 120.0), prof, "own.wav")
    assert abs(own["distance_octaves"]["formant"]) < 0.02 and own["distance_octaves"]["f0"] == 0.0
    with caplog.at_level(logging.WARNING, logger="estimation.voice"):
        far = V.voice_report(_vowels(1.3, f0=156.0), SR, np.full(50, 240.0), prof, "child.wav")
    assert far["outside"] and far["formant_ratio"] > 1.15 and far["distance_octaves"]["f0"] > 0.9
    assert "child.wav" in caplog.text and "estimate adapt" in caplog.text
    aug = V.training_profile([V.ltas(a, SR) for a in talker], [np.full(50, 120.0)] * 3,
                             {"formant_ratio": [0.85, 1.25], "pitch_median_hz": [80.0, 260.0]})
    assert not V.voice_report(_vowels(1.2, f0=200.0), SR, np.full(50, 200.0), aug, "f.wav")["outside"]
    assert V.voice_report(talker[0], SR, np.full(50, 120.0), None) == {}


def test_track_carries_the_voice_report(tmp_path):
    from estimation.track import FaceTrack

    T, K, M = 5, 2, 3
    rep = {"f0_median_hz": 210.0, "formant_ratio": 1.18, "outside": False}
    tr = FaceTrack(fps=25.0, face_pcs=np.zeros((T, K)), head_pose=np.zeros((T, 6)), pca_mean=np.zeros((M, 3)),
                   pca_basis=np.zeros((K, M, 3)), marker_names=("a", "b", "c"), meta={"voice": rep})
    back = FaceTrack.load(tr.save(tmp_path / "t.npz"))
    assert back.meta["voice"] == rep
    tr.meta = {}
    assert "voice" not in FaceTrack.load(tr.save(tmp_path / "u.npz")).meta


def test_trained_models_store_the_voice_and_tracks_report_it(make_recording, arctic, tmp_path):
    """train_all with voice augmentation: the head models train on the voice copies; the face network too, then
    fine-tuned on the own voice (augment_face, the default), the other face methods on the recordings only;
    the face PCA stores the talker's voice profile (covering the augmentation's ranges where the face network
    trained on them); a track estimated with those models reports the input's median F0 and formant ratio."""
    pytest.importorskip("parselmouth")
    from estimation.audio import load_audio
    from estimation.models import load_pca
    from estimation.pipeline import estimate_track
    from estimation.train import train_all

    from estimation.models import load_head_model

    d = make_recording(n_utt=3, seconds=1.6)
    out = tmp_path / "models"
    train_all(d, out, face_methods=("linear",), head_methods=("linear",), progress=False, augment=1,
              augment_face=False)
    meta = load_pca(models_dir=out).meta  # only the face network trains on the copies, the head always
    assert meta["augment"] is None and meta["n_utterances"] == 3 and not meta["voice"]["augmented"]
    assert load_head_model("linear", models_dir=out).meta["augment"]["copies"] == 1
    assert len(meta["voice"]["ltas_reference"]) == V.LTAS_GRID_HZ.shape[0]
    own_range = meta["voice"]["covered"]["formant_ratio"]
    from estimation.models import load_face_model

    train_all(d, tmp_path / "aug", face_methods=("linear", "context-mlp"), head_methods=(), progress=False,
              augment=1)
    aug = load_pca(models_dir=tmp_path / "aug").meta
    assert aug["augment"]["copies"] == 1 and aug["voice"]["augmented"]
    tuned = load_face_model("context-mlp", models_dir=tmp_path / "aug").meta["augment"]["own_voice_tuning"]
    assert len(tuned["best_epochs"]) == 3
    assert load_face_model("linear", models_dir=tmp_path / "aug").meta["augment"] is None
    assert aug["voice"]["covered"]["formant_ratio"][1] >= max(own_range[1], V.AUGMENT_FORMANT[1])
    x, sr = load_audio(arctic)
    tr = estimate_track(x[: int(1.6 * sr)], sr, face_method="linear", head_method="linear", models_dir=out,
                        eyes=None)
    rep = tr.meta["voice"]
    assert 60 < rep["f0_median_hz"] < 300 and 0.8 <= rep["formant_ratio"] <= 1.35 and rep["outside"] in (True, False)
    assert set(rep["covered"]) == {"formant_ratio", "f0_median_hz"}


def test_adapt_on_25_utterances_of_a_new_voice_beats_the_unadapted_model(grid_dir, tmp_path):
    """A "new talker": GRID s1 with a child-like voice (Praat, formants x1.3, pitch 250 Hz, beyond the
    augmentation's range).  Fine-tuning the shipped models on 25 of its utterances raises r_T on 15 others
    above the shipped models' own; adapt_all writes a complete set that estimates tracks."""
    pytest.importorskip("parselmouth")
    from estimation.adapt import adapt_models
    from estimation.models import MODELS_DIR
    from estimation.train import Dataset, list_ids, load_models, load_utterance, score_models, voice_copy

    voice = (1.3, 250.0, 1.0)
    utts, names, fps = [], None, None
    for uid in list_ids(grid_dir)[:40]:
        u, names, fps = load_utterance(grid_dir, uid)
        utts.append(voice_copy(u, voice, fps=fps, suffix="child")[0])
    adapt_set, test_set = Dataset(utts[:25], names, fps), Dataset(utts[25:], names, fps)
    shipped = load_models(face_methods=("context-mlp",), head_methods=())
    before = score_models(test_set, shipped)["methods"]["context-mlp"]["r_T_without_closure"]
    ad = adapt_models(adapt_set, MODELS_DIR)
    after = score_models(test_set, {**shipped, "face": ad["face"], "closure": ad["closure"]})
    r_after = after["methods"]["context-mlp"]["r_T_without_closure"]
    assert r_after > before + 0.005, (before, r_after)
    assert ad["closure"] is not None and max(ad["face"]["context-mlp"].adapt_epochs_) > 0


@pytest.mark.parametrize("argv, match", [
    (["train", "--data", "{d}", "--out", "{o}", "--augment", "-1"], "--augment -1: give the number"),
    (["adapt", "--data", "{d}", "--out", "{o}", "--n", "0"], "--n 0: give a positive number"),
    (["adapt", "--data", "{d}", "--out", "{o}", "--models", "{d}/none"], "--models .*none: not a folder"),
    (["adapt", "--data", "{d}/none", "--out", "{o}"], "--data .*none: not a folder"),
    (["run", "--audio", "x.wav", "--out", "{o}/t.npz", "--models", "{d}/none"], "--models .*none: not a folder"),
])
def test_train_adapt_run_options_are_checked_before_any_work(tmp_path, argv, match):
    import argparse

    from estimation.cli import register

    p = argparse.ArgumentParser(prog="avstim")
    register(p.add_subparsers(dest="command"))
    (tmp_path / "o").mkdir()
    a = p.parse_args(["estimate"] + [s.format(d=tmp_path, o=tmp_path / "o") for s in argv])
    if argv[0] == "run":
        import shutil

        from scans import assets

        shutil.copy(assets.arctic_audio(), tmp_path / "x.wav")
        a.audio = str(tmp_path / "x.wav")
    with pytest.raises(AvstimError, match=match):
        a.func(a)
    assert list((tmp_path / "o").iterdir()) == []


def test_adapt_refuses_to_overwrite_the_models_it_adapts(make_recording):
    from estimation.adapt import adapt_all
    from estimation.models import MODELS_DIR

    with pytest.raises(AvstimError, match="is the folder of the models being adapted"):
        adapt_all(make_recording(n_utt=2), MODELS_DIR)
