"""Audio and head-motion conditions on real speech (CMU ARCTIC)."""

import math

import numpy as np
import pytest

from render.farm import conditions as cond


@pytest.fixture(scope="module")
def speech(arctic):
    import soundfile as sf

    x, sr = sf.read(arctic)
    return x[int(0.3 * sr): int(1.5 * sr)], sr


@pytest.mark.parametrize("kind", ["white", "speech-shaped"])
@pytest.mark.parametrize("snr", [10.0, 0.0, -6.0])
def test_mix_reaches_the_snr(speech, kind, snr):
    x, sr = speech
    noise = cond.make_noise(kind, len(x), sr, cond.rng_for(0, "s", "noise"), speech=x)
    mix, gain = cond.mix_at_snr(x, noise, snr)
    g = 10 ** (gain / 20)
    n = mix / g - x
    assert 10 * np.log10(np.mean(x ** 2) / np.mean(n ** 2)) == pytest.approx(snr, abs=1e-6)
    assert np.max(np.abs(mix)) <= 0.999 + 1e-12


def test_speech_shaped_noise_follows_the_speech_spectrum(speech):
    from scipy.signal import welch

    x, sr = speech
    rng = cond.rng_for(0, "x")
    ss = cond.make_noise("speech-shaped", len(x), sr, rng, speech=x)
    wn = cond.make_noise("white", len(x), sr, rng)
    _, px = welch(x, sr, nperseg=512)
    _, ps = welch(ss, sr, nperseg=512)
    _, pw = welch(wn, sr, nperseg=512)
    lx = np.log(px + 1e-20)
    assert np.corrcoef(lx, np.log(ps))[0, 1] > 0.9 > np.corrcoef(lx, np.log(pw))[0, 1] + 0.3


def test_noise_is_deterministic_per_stimulus(speech):
    x, sr = speech
    a = cond.make_noise("white", 100, sr, cond.rng_for(3, "s1"))
    assert np.array_equal(a, cond.make_noise("white", 100, sr, cond.rng_for(3, "s1")))
    assert not np.array_equal(a, cond.make_noise("white", 100, sr, cond.rng_for(3, "s2")))


def test_noise_file_is_resampled_and_repeated(tmp_path, speech):
    import soundfile as sf

    x, sr = speech
    sf.write(tmp_path / "n.wav", np.sin(np.arange(800) / 3.0) * 0.5, 8000)
    n = cond.make_noise("file", 5000, sr, cond.rng_for(0), path=tmp_path / "n.wav")
    assert n.shape == (5000,) and np.array_equal(n[:1600], n[1600:3200])


def test_offset_positive_means_audio_later():
    x = np.arange(1, 11, dtype=float)
    assert np.array_equal(cond.place(x, 10, 3), [0, 0, 0, 1, 2, 3, 4, 5, 6, 7])
    assert np.array_equal(cond.place(x, 10, -3), [4, 5, 6, 7, 8, 9, 10, 0, 0, 0])


def test_onset_and_words(speech):
    x, sr = speech
    y = np.concatenate([np.zeros(sr // 4), x])
    assert cond.speech_onset(y, sr) == pytest.approx(cond.speech_onset(x, sr) + 0.25, abs=0.011)
    words = [("sil", 0.0, 0.3), ("bin", 0.3, 0.5), ("blue", 0.5, 0.9)]
    assert cond.spoken(cond.shift_words(words, 0.12, 0.8)) == [("bin", 0.42, 0.62), ("blue", 0.62, 0.8)]


def test_head_motions():
    own = np.arange(30, dtype=float).reshape(5, 6)
    other = np.ones((3, 6))
    assert np.array_equal(cond.head_motion("reversed", own), own[::-1])
    assert not cond.head_motion("none", own).any()
    o = cond.head_motion("other", own, other)
    assert o.shape == own.shape and np.all(o == 1)
    with pytest.raises(Exception, match="valid: measured, from_f0, none, reversed"):
        cond.head_motion("nod", own)


def test_silent_stimulus_with_snr_is_an_error():
    from render.errors import AvstimError

    with pytest.raises(AvstimError, match="silent"):
        cond.mix_at_snr(np.zeros(10), np.ones(10), 0.0)
    assert cond.mix_at_snr(np.zeros(10), None, math.inf)[1] == 0.0


@pytest.mark.parametrize("kind", ["white", "speech-shaped"])
def test_speech_level_is_the_same_in_every_snr_condition(speech, kind):
    """Level-matched design: with speech_level_dbfs the speech part of every mix has that RMS
    (not a per-condition clip gain), and the noise sits at the SNR below it."""
    from render.errors import AvstimError

    x, sr = speech
    noise = cond.make_noise(kind, len(x), sr, cond.rng_for(0, "s", "noise"), speech=x)
    levels = []
    for snr in (math.inf, 10.0, 0.0, -6.0):
        mix, gain = cond.mix_at_snr(x, noise, snr, speech_level_dbfs=-30.0)
        s = x * 10 ** (gain / 20)  # the speech part of the mix
        levels.append(10 * np.log10(np.mean(s ** 2)))
        if not math.isinf(snr):
            assert 10 * np.log10(np.mean(s ** 2) / np.mean((mix - s) ** 2)) == pytest.approx(snr, abs=1e-6)
    assert np.allclose(levels, -30.0, atol=1e-9)
    # a level whose mix would clip is an error that says how low to go, not a silent gain change
    with pytest.raises(AvstimError, match=r"speech_level_dbfs = -3 the mix \(SNR -6 dB\) peaks at .* lower "
                                          r"speech_level_dbfs to -\d+(\.\d)? or below"):
        cond.mix_at_snr(x, noise, -6.0, speech_level_dbfs=-3.0)
    with pytest.raises(AvstimError, match="silent stimulus to speech_level_dbfs"):
        cond.mix_at_snr(np.zeros(10), None, math.inf, speech_level_dbfs=-20.0)


def test_job_speech_level_reaches_every_stimulus_plan(tmp_path, arctic, farm):
    """speech_level_dbfs in [job] sets the speech RMS of every planned stimulus (all SNRs, offsets)."""
    from render.farm import plan as planmod
    from render.farm.spec import load_job

    job = farm.make_job(tmp_path, arctic)
    job.write_text(job.read_text().replace("spp = 1\n", "spp = 1\nspeech_level_dbfs = -32\n"))
    plan = planmod.build(load_job(job))
    assert len(plan.stimuli) == 8
    x = None
    for s in plan.stimuli:
        if s.condition["snr_db"] == math.inf and s.condition["av_offset_ms"] == 0:
            x = s.audio
            assert 10 * np.log10(np.mean(s.audio ** 2)) == pytest.approx(-32.0, abs=1e-9)
    assert x is not None
    gains = {s.gain_db for s in plan.stimuli if s.condition["av_offset_ms"] == 0}
    assert len(gains) == 1  # one speech gain for every SNR condition of the utterance


def test_a_clipping_speech_level_names_the_level_that_fits_the_whole_job(tmp_path, arctic, farm):
    import re

    from render.errors import AvstimError
    from render.farm import plan as planmod
    from render.farm.spec import load_job

    job = farm.make_job(tmp_path, arctic)
    job.write_text(job.read_text().replace("spp = 1\n", "spp = 1\nspeech_level_dbfs = -1\n"))
    with pytest.raises(AvstimError, match=r"speech_level_dbfs = -1: the mixes of \d+ stimuli would clip") as ei:
        planmod.build(load_job(job))
    level = float(re.search(r"set speech_level_dbfs to (-?[\d.]+) or below", str(ei.value)).group(1))
    job.write_text(job.read_text().replace("speech_level_dbfs = -1\n", f"speech_level_dbfs = {level}\n"))
    plan = planmod.build(load_job(job))  # that level fits every stimulus at once
    assert max(np.max(np.abs(s.audio)) for s in plan.stimuli) <= 0.999
