"""Audio file loading for the estimators.

``load_audio`` reads any file soundfile understands (WAV, FLAC, OGG, ...), mixes it to
mono (mean of the channels) and optionally resamples it with
``scipy.signal.resample_poly`` (logging a warning when it does).
"""

from __future__ import annotations

import logging
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)


def resample(audio: np.ndarray, rate_in: float, rate_out: float) -> np.ndarray:
    """Resample a mono signal (N,) from ``rate_in`` to ``rate_out`` Hz (polyphase)."""
    from scipy.signal import resample_poly

    audio = np.asarray(audio, dtype=np.float64)
    if audio.ndim != 1:
        raise AvstimError(f"audio has shape {audio.shape}; expected a mono (N,) signal - mix the channels first")
    if rate_in == rate_out:
        return audio
    frac = Fraction(float(rate_out) / float(rate_in)).limit_denominator(10000)
    return resample_poly(audio, frac.numerator, frac.denominator)


def load_audio(path: str | os.PathLike, *, target_rate: float | None = None) -> tuple[np.ndarray, int]:
    """Read an audio file as mono float64 in [-1, 1].

    Parameters
    ----------
    path : file path
    target_rate : if given and different from the file's rate, the signal is resampled
        to it (a warning is logged).

    Returns
    -------
    audio : (N,) float64
    sample_rate : int
    """
    import soundfile as sf

    path = Path(path)
    if path.is_dir():
        raise AvstimError(f"{path}: is a folder, not an audio file; pass a .wav/.flac file")
    if not path.is_file():
        raise AvstimError(f"{path}: audio file not found; pass an existing .wav/.flac file")
    try:
        data, rate = sf.read(str(path), dtype="float64", always_2d=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise AvstimError(f"{path}: not a readable audio file ({exc.__class__.__name__}: {exc}); "
                          "convert it to WAV or FLAC (e.g. with ffmpeg)") from None
    if data.shape[0] == 0:
        raise AvstimError(f"{path}: audio file holds no samples; pass a non-empty recording")
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise AvstimError(f"{path}: the audio holds {int(bad.sum())} NaN/inf samples (first at "
                          f"{int(np.flatnonzero(bad)[0]) / rate:.3f} s); repair or re-export the recording")
    if data.shape[1] > 1:
        log.warning("%s: %d audio channels mixed to mono (their mean); avstim reads and writes mono speech",
                    path, data.shape[1])
    audio = data.mean(axis=1) if data.shape[1] > 1 else data[:, 0]
    rate = int(rate)
    if target_rate is not None and int(round(target_rate)) != rate:
        log.warning("%s: resampled audio from %d Hz to %d Hz", path, rate, int(round(target_rate)))
        audio = resample(audio, rate, int(round(target_rate)))
        rate = int(round(target_rate))
    return audio, rate


def clipped_fraction(audio: np.ndarray, *, run: int = 3, rel: float = 0.999) -> float:
    """Share of samples (N,) in flat tops: runs of >= ``run`` consecutive samples whose
    magnitude is within ``rel`` of the signal's peak (the signature of clipping)."""
    a = np.abs(np.asarray(audio, dtype=np.float64))
    if a.size == 0:
        return 0.0
    peak = a.max()
    if not peak > 0:
        return 0.0
    at = np.concatenate([[False], a >= rel * peak, [False]])
    d = np.diff(at.astype(np.int8))
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    lengths = ends - starts
    return float(lengths[lengths >= run].sum() / a.size)


def warn_clipping(audio: np.ndarray, where: str = "audio", *, max_fraction: float = 1e-4) -> bool:
    """Log a warning (and return True) when more than ``max_fraction`` of the samples
    sit in clipped flat tops; processing goes on (the features still come out finite)."""
    frac = clipped_fraction(audio)
    if frac > max_fraction:
        log.warning("%s: audio looks clipped (%.2f %% of samples in flat tops at the peak); "
                    "estimates may be less accurate - re-record or lower the gain if you can", where, 100 * frac)
        return True
    return False


def is_silent(audio: np.ndarray, *, floor: float = 1e-4) -> bool:
    """True when the RMS of (N,) is below ``floor`` (full scale 1)."""
    a = np.asarray(audio, dtype=np.float64)
    return bool(a.size == 0 or np.sqrt(np.mean(a * a)) < floor)
