"""Condition manipulations: the audio (dubbing, audio-video offset, noise at an SNR) and
the head motion (measured, from F0, none, time-reversed, another utterance's).

Audio order per stimulus: dub (``audio_from``) -> offset (``av_offset_ms``) -> noise
(``snr_db`` / ``noise``); the result keeps the length of the video's own audio, so the
frame count never depends on a condition.

SNR: ``10 log10(P_speech / P_noise)``, powers being mean squares over the whole stimulus
(after dubbing and offset).  If the mix would clip, the whole mix is scaled down (the SNR
is unchanged) and the gain is reported; with ``speech_level_dbfs`` the speech is first
brought to that RMS level in every stimulus and a clipping mix is an error instead.  Noise
is deterministic: its random generator is seeded from the job seed and the stimulus id.

* ``white``: Gaussian white noise;
* ``speech-shaped``: white noise filtered to the utterance's long-term average spectrum
  (Welch PSD, ``scipy.signal.welch``; linear-phase FIR, ``scipy.signal.firwin2``);
* a file: read (resampled to the speech rate), repeated to length.
"""

from __future__ import annotations

import hashlib
import logging
import math
from pathlib import Path

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)


def rng_for(seed: int, *names: str) -> np.random.Generator:
    h = hashlib.sha256("\0".join([str(seed), *names]).encode()).digest()
    return np.random.default_rng(int.from_bytes(h[:8], "little"))


# ---------------------------------------------------------------------------- words
def load_words(path: Path) -> list[tuple[str, float, float]]:
    """(label, onset s, offset s) of every word, from an .npz with ``word_labels`` (N,) and
    ``word_times`` (N, 2) (the GRID motion files carry them)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            labels, times = z["word_labels"], np.asarray(z["word_times"], dtype=np.float64)
    except KeyError:
        raise AvstimError(f"{path}: has no word_labels / word_times arrays; pass an alignment .npz like the GRID "
                          "motion files or drop the alignment") from None
    except Exception as exc:  # noqa: BLE001
        raise AvstimError(f"{path}: not a readable .npz alignment ({exc.__class__.__name__}); pass an .npz with "
                          "word_labels and word_times") from None
    if times.ndim != 2 or times.shape != (len(labels), 2):
        raise AvstimError(f"{path}: word_times has shape {times.shape}; expected ({len(labels)}, 2) start/end seconds")
    return [(str(lab), float(a), float(b)) for lab, (a, b) in zip(labels.tolist(), times)]


def spoken(words) -> list[tuple[str, float, float]]:
    """Words without the silence / pause labels."""
    return [w for w in words if w[0].lower() not in ("sil", "sp", "pau", "")]


def shift_words(words, shift_s: float, duration_s: float) -> list[tuple[str, float, float]]:
    """Move words by ``shift_s`` and keep those overlapping [0, duration_s], clipped."""
    out = []
    for lab, a, b in words:
        a, b = a + shift_s, b + shift_s
        if b <= 0 or a >= duration_s:
            continue
        out.append((lab, round(max(a, 0.0), 6), round(min(b, duration_s), 6)))
    return out


# ---------------------------------------------------------------------------- audio
def speech_onset(x: np.ndarray, sr: int, *, floor_db: float = -30.0, win_s: float = 0.01) -> float:
    """Time (s) of the first 10 ms window whose RMS is within ``floor_db`` of the loudest."""
    x = np.asarray(x, dtype=np.float64)
    n = max(1, int(round(win_s * sr)))
    m = len(x) // n
    if m == 0:
        return 0.0
    rms = np.sqrt(np.mean(x[: m * n].reshape(m, n) ** 2, axis=1) + 1e-20)
    db = 20 * np.log10(rms / rms.max())
    return float(np.argmax(db > floor_db) * n / sr)


def place(src: np.ndarray, n: int, shift: int) -> np.ndarray:
    """``src`` moved ``shift`` samples later (earlier if negative) in a length-``n`` signal of zeros."""
    out = np.zeros(n, dtype=np.float64)
    a, b = max(0, shift), min(n, shift + len(src))
    if b > a:
        out[a:b] = src[a - shift:b - shift]
    return out


def make_noise(kind: str, n: int, sr: int, rng: np.random.Generator, *, speech: np.ndarray | None = None,
               path: Path | None = None) -> np.ndarray:
    """(n,) noise of ``kind`` ('white', 'speech-shaped', 'file')."""
    if kind == "white":
        return rng.standard_normal(n)
    if kind == "speech-shaped":
        from scipy import signal

        if speech is None or not np.any(speech):
            raise AvstimError("speech-shaped noise needs a non-silent utterance; use noise = ['white']")
        nper = min(512, len(speech))
        f, psd = signal.welch(speech, fs=sr, nperseg=nper)
        gain = np.sqrt(psd / psd.max())
        numtaps = 2 * (nper // 2) + 1
        fir = signal.firwin2(numtaps, f / (sr / 2.0), gain)
        white = rng.standard_normal(n + numtaps)
        return signal.lfilter(fir, [1.0], white)[numtaps:]
    if kind == "file":
        from estimation.audio import load_audio

        noise, _ = load_audio(path, target_rate=sr)
        if not np.any(noise):
            raise AvstimError(f"{path}: noise file is silent; pass a recording of the masker")
        return np.resize(noise, n)
    raise AvstimError(f"noise kind {kind!r} is not known; valid: white, speech-shaped, file")


def mix_at_snr(speech: np.ndarray, noise: np.ndarray, snr_db: float, *,
               speech_level_dbfs: float | None = None) -> tuple[np.ndarray, float]:
    """speech + noise scaled to ``snr_db``; returns (mix, gain dB applied).

    ``speech_level_dbfs`` None: the speech as recorded; if the mix would clip, the whole mix
    is scaled down (the SNR is kept) and that gain is returned.  A level (dBFS, RMS over the
    whole stimulus, 0 dBFS = RMS 1): the speech is first scaled to it, so its level is the
    same in every stimulus and condition (level-matched designs), and a mix that would clip
    is an error instead of being scaled (which would change the speech level); the gain
    returned is the speech's.
    """
    speech = np.asarray(speech, dtype=np.float64)
    ps = float(np.mean(speech ** 2)) if len(speech) else 0.0
    pre = 1.0
    if speech_level_dbfs is not None:
        if ps <= 0:
            raise AvstimError("cannot bring a silent stimulus to speech_level_dbfs; check the audio file and "
                              "start_s/end_s")
        pre = 10 ** (speech_level_dbfs / 20) / math.sqrt(ps)
        speech = speech * pre
        ps = ps * pre * pre
    if math.isinf(snr_db):
        mix = speech.copy()
    else:
        pn = np.mean(noise ** 2)
        if ps <= 0:
            raise AvstimError("cannot set an SNR on a silent stimulus; check the audio file and start_s/end_s")
        mix = speech + noise * math.sqrt(ps / (pn * 10 ** (snr_db / 10)))
    peak = float(np.max(np.abs(mix))) if len(mix) else 0.0
    if speech_level_dbfs is not None:
        if peak > 0.999:
            top = speech_level_dbfs - 20 * math.log10(peak / 0.999)
            err = AvstimError(f"at speech_level_dbfs = {speech_level_dbfs:g} the mix (SNR {snr_db:g} dB) peaks at "
                              f"{peak:.3f} and would clip; lower speech_level_dbfs to {math.floor(top * 10) / 10:g} "
                              "or below")
            err.limit_dbfs = top  # the highest level at which this mix fits (peaks scale with the level)
            raise err
        return mix, 20 * math.log10(pre)
    gain = 1.0
    if peak > 0.999:
        gain = 0.999 / peak
        mix = mix * gain
    return mix, 20 * math.log10(gain)


# ---------------------------------------------------------------------------- head motion
def head_motion(kind: str, own: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
    """(T, 6) head poses for condition ``kind`` from the stimulus's own motion (T, 6)."""
    own = np.asarray(own, dtype=np.float64)
    if own.ndim != 2 or own.shape[1] != 6:
        raise AvstimError(f"head motion has shape {own.shape}; expected (T, 6)")
    if kind in ("measured", "from_f0"):
        return own.copy()
    if kind == "none":
        return np.zeros_like(own)
    if kind == "reversed":
        return own[::-1].copy()
    if kind == "other":
        other = np.asarray(other, dtype=np.float64)
        idx = np.minimum(np.arange(len(own)), len(other) - 1)  # hold the last pose if it is shorter
        return other[idx].copy()
    raise AvstimError(f"head motion {kind!r} is not known; valid: measured, from_f0, none, reversed, other:<id>")
