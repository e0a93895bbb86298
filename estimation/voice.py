"""Voice changes, the formant ratio of a voice and the voice-distance report.

The shipped face models were trained on one talker (GRID s1).  Another voice - a woman's, a
child's, a shorter or longer vocal tract - moves the formants, and with them the LSP and mel
inputs, away from everything the models saw.  This module holds what makes the estimators
hold up and what tells a user when a voice is far off:

* :func:`change_gender`: Praat's "Change gender" (via parselmouth, optional extra ``voice``): a
  formant ratio (> 1: shorter vocal tract, formants up) and a new pitch median / range, duration
  unchanged.  Used to augment the training audio and to measure robustness.
* :func:`warp_factor`: the talker's formant ratio against a reference long-term average spectrum
  (LTAS): the shift, on a log-frequency axis, that best aligns the utterance's LTAS (voiced,
  louder half of the frames, spectral tilt removed) with the reference's.  A formant ratio
  ``alpha`` moves every formant from ``F`` to ``alpha F``, i.e. shifts the log spectrum by
  ``log alpha``; the grid step is 1/96 octave (0.7 %), refined by a parabola.
* :func:`voice_report`: median F0 and the estimated formant ratio of an input against the training
  range stored with the models (``meta["voice"]`` of the face PCA), with a warning when outside.

Arrays: audio (N,) float mono at ``sample_rate``; LTAS (B,) on :data:`LTAS_GRID_HZ`.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

from .features import PRE_EMPHASIS, RMS_FLOOR, _framed

log = logging.getLogger(__name__)

#: the voice changes the robustness is measured with: name -> (formant ratio, pitch median Hz (0: keep),
#: pitch range factor); Praat "Change gender" (issue 17's acceptance voices)
TEST_VOICES = {"female": (1.18, 210.0, 1.0), "deeper": (0.90, 85.0, 1.0), "pitch190": (1.00, 190.0, 1.3),
               "short-tract": (1.12, 0.0, 1.0)}
#: ranges the training augmentation draws from (uniform in log formant ratio and log pitch median)
AUGMENT_FORMANT = (0.85, 1.25)
AUGMENT_PITCH_HZ = (80.0, 260.0)
AUGMENT_RANGE = (0.8, 1.4)
#: the log-frequency grid of the LTAS (Hz): 1/96 octave from 150 Hz to 6 kHz
LTAS_STEP_OCT = 1.0 / 96
LTAS_GRID_HZ = 150.0 * 2.0 ** (np.arange(int(np.log2(6000 / 150) / LTAS_STEP_OCT) + 1) * LTAS_STEP_OCT)
WARP_SEARCH = (0.8, 1.35)  # the formant ratios warp_factor searches
WARP_PRIOR = 0.5  # warp_factor's penalty on (log2 alpha)^2, subtracted from the correlation


def require_parselmouth():
    """The ``parselmouth`` module, or an AvstimError saying how to install it."""
    try:
        import parselmouth
    except ImportError:
        raise AvstimError("voice changes need Praat's parselmouth: pip install 'avstim[voice]' "
                          "(or pip install praat-parselmouth)") from None
    return parselmouth


def change_gender(audio: np.ndarray, sample_rate: float, formant_ratio: float, pitch_median_hz: float = 0.0,
                  pitch_range: float = 1.0, *, pitch_floor: float = 75.0, pitch_ceiling: float = 600.0) -> np.ndarray:
    """Praat's "Change gender" of ``audio`` (N,): the formants scaled by ``formant_ratio``, the pitch median
    set to ``pitch_median_hz`` (0: kept) and its range scaled by ``pitch_range``; duration unchanged.

    Returns (N,) float64 at ``sample_rate`` (Praat's output padded or cut to N samples), its peak scaled to
    the input's peak (so a full-scale recording stays unclipped)."""
    pm = require_parselmouth()
    from parselmouth.praat import call

    x = np.asarray(audio, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < int(0.1 * sample_rate):
        raise AvstimError(f"change_gender: audio has shape {x.shape}; expected mono (N,) of at least 0.1 s")
    if not (0.5 <= formant_ratio <= 2.0) or pitch_median_hz < 0 or pitch_range <= 0:
        raise AvstimError(f"change_gender: formant ratio {formant_ratio}, pitch median {pitch_median_hz} Hz, range "
                          f"{pitch_range}; use a ratio in [0.5, 2], a median >= 0 (0 keeps it) and a range > 0")
    snd = pm.Sound(x, sampling_frequency=float(sample_rate))
    out = call(snd, "Change gender", float(pitch_floor), float(pitch_ceiling), float(formant_ratio),
               float(pitch_median_hz), float(pitch_range), 1.0)
    y = np.asarray(out.values, dtype=np.float64).mean(axis=0)
    if abs(out.sampling_frequency - sample_rate) > 1e-6:
        from .audio import resample

        y = resample(y, out.sampling_frequency, sample_rate)
    y = np.pad(y, (0, max(0, x.shape[0] - y.shape[0])))[: x.shape[0]]
    peak_in, peak_out = float(np.max(np.abs(x))), float(np.max(np.abs(y)))
    return y * (peak_in / peak_out) if peak_out > 0 else y


def random_voice(rng: np.random.Generator) -> tuple[float, float, float]:
    """(formant ratio, pitch median Hz, pitch range) drawn from the augmentation ranges."""
    lo, hi = np.log(AUGMENT_FORMANT)
    plo, phi = np.log(AUGMENT_PITCH_HZ)
    return (float(np.exp(rng.uniform(lo, hi))), float(np.exp(rng.uniform(plo, phi))),
            float(rng.uniform(*AUGMENT_RANGE)))


# -- long-term average spectrum and the formant ratio -----------------------------------------------------
def ltas(audio: np.ndarray, sample_rate: float, *, window_s: float = 0.025, hop_s: float = 0.01,
         n_fft: int = 512) -> np.ndarray | None:
    """(B,) log LTAS on :data:`LTAS_GRID_HZ` of the louder half of the non-silent frames, tilt removed.

    Pre-emphasised, Hann-windowed frames every ``hop_s``; power spectra averaged over the frames whose
    energy is above the median of the non-silent ones, the log interpolated onto the grid, and a straight
    line in log frequency (the spectral tilt) and the mean removed.  None when fewer than 10 frames qualify.
    """
    x = np.asarray(audio, dtype=np.float64)
    if x.ndim != 1:
        raise AvstimError(f"ltas: audio has shape {x.shape}; expected mono (N,)")
    n_win = int(round(window_s * sample_rate))
    pre = np.concatenate([x[:1], x[1:] - PRE_EMPHASIS * x[:-1]])
    starts = np.arange(0, max(1, x.shape[0] - n_win), int(round(hop_s * sample_rate)))
    frames = _framed(pre, starts, n_win) * np.hanning(n_win + 2)[1:-1]
    raw_rms = np.sqrt(np.mean(_framed(x, starts, n_win) ** 2, axis=1))
    keep = raw_rms > max(RMS_FLOOR, 1e-3 * (raw_rms.max() if raw_rms.size else 0))
    if keep.sum() < 10:
        return None
    e = raw_rms[keep]
    sel = np.flatnonzero(keep)[e >= np.median(e)]
    power = (np.abs(np.fft.rfft(frames[sel], n_fft, axis=1)) ** 2).mean(axis=0)
    f = np.arange(power.shape[0]) * sample_rate / n_fft
    g = LTAS_GRID_HZ[LTAS_GRID_HZ < 0.5 * sample_rate]
    s = np.log(np.interp(g, f, power) + 1e-12)
    u = np.log2(g)
    s = s - np.polyval(np.polyfit(u, s, 1), u)
    if s.shape[0] < LTAS_GRID_HZ.shape[0]:
        s = np.concatenate([s, np.zeros(LTAS_GRID_HZ.shape[0] - s.shape[0])])
    return s


def warp_factor(spectrum: np.ndarray, reference: np.ndarray, *, search=WARP_SEARCH, prior: float = WARP_PRIOR) -> float:
    """The formant ratio alpha (input formants = alpha x reference's) of LTAS ``spectrum`` (B,) against
    ``reference`` (B,): the log-frequency shift with the highest correlation over the overlap less
    ``prior`` x (log2 alpha)^2, within ``search``.

    The prior keeps 3-s utterances from locking onto a harmonic or a neighbouring formant: measured on 60
    held-out GRID s1 utterances, the talker's own voice gives 0.96-1.07 (5-95th percentile; 0.93-1.46
    without it) and Praat voices of ratio 1.18 / 0.90 / 1.12 give medians 1.18 / 0.91 / 1.12."""
    s = np.asarray(spectrum, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if s.shape != r.shape or s.ndim != 1:
        raise AvstimError(f"warp_factor: spectrum {s.shape} and reference {r.shape}; expected matching (B,)")
    kmax = int(np.ceil(np.log2(search[1]) / LTAS_STEP_OCT))
    kmin = int(np.floor(np.log2(search[0]) / LTAS_STEP_OCT))
    ks = np.arange(kmin, kmax + 1)
    cc = np.array([_shift_corr(s, r, int(k)) for k in ks]) - prior * (ks * LTAS_STEP_OCT) ** 2
    j = int(np.nanargmax(cc))
    k = float(ks[j])
    if 0 < j < len(ks) - 1:
        a, b, c = cc[j - 1], cc[j], cc[j + 1]
        den = a - 2 * b + c
        if den < 0:
            k += 0.5 * (a - c) / den
    return float(2.0 ** (k * LTAS_STEP_OCT))


def _shift_corr(s: np.ndarray, r: np.ndarray, k: int) -> float:
    """Correlation of s[i + k] with r[i] over their overlap (s shifted down by k grid steps)."""
    n = s.shape[0]
    a, b = (s[k:], r[: n - k]) if k >= 0 else (s[: n + k], r[-k:])
    if a.shape[0] < n // 2:
        return float("nan")
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt(np.sum(a * a) * np.sum(b * b))
    return float(np.sum(a * b) / den) if den > 0 else float("nan")


# -- how far a voice lies from the training talker(s) ---------------------------------------------------------
#: the report warns when the input's formant ratio lies outside the range the models were trained on (the
#: talker's own scatter, widened to the augmentation's range) by more than FORMANT_MARGIN, or its median F0 by
#: more than F0_MARGIN (factors; see voice_report).  Measured on 160 held-out GRID s1 utterances
#: (benchmarks/voice_robustness.py): the augmented face keeps r_T >= 0.853 for the voices inside 0.85-1.25 and
#: falls to 0.817 for a child-like 1.30 / 250 Hz, so the line is the range's edge; per 3-s file it flags 59 % of
#: that voice and 2.5-9 % of the voices inside (the per-file estimate scatters: 5-95th percentile 0.96-1.05 on
#: the talker's own voice).  F0 moves the face little (r_T 0.868 vs 0.873 at 190 Hz unaugmented): 15 % margin.
FORMANT_MARGIN = 1.0
F0_MARGIN = 1.15


def median_f0(f0: np.ndarray) -> float:
    """Median of the voiced (> 0) frames of an F0 track (T,) Hz; NaN when none is voiced."""
    f0 = np.asarray(f0, dtype=np.float64)
    v = f0[f0 > 0]
    return float(np.median(v)) if v.size else float("nan")


def training_profile(spectra, f0s, augment: dict | None = None) -> dict:
    """The training talker's voice, stored with the face PCA (``meta["voice"]``).

    spectra : per original (not voice-changed) training utterance its :func:`ltas` (B,) (None entries are
    skipped); f0s : their F0 tracks (T_i,) Hz; augment : ``Dataset.meta["augment"]`` when the training had
    voice-changed copies.  Holds the reference LTAS (their mean), the 5/50/95th percentiles of the
    utterances' median F0 and of their own :func:`warp_factor` against the reference (the estimate's scatter
    on the talker), and the ranges the models cover: the talker's 5-95th percentiles, widened to the
    augmentation's formant ratios and pitch medians."""
    spectra = [np.asarray(s, dtype=np.float64) for s in spectra if s is not None]
    if not spectra:
        raise AvstimError("training_profile: no utterance with enough non-silent frames for a spectrum")
    ref = np.mean(spectra, axis=0)
    alphas = np.array([warp_factor(s, ref) for s in spectra])
    meds = np.array([m for m in (median_f0(f) for f in f0s) if np.isfinite(m)])
    q = (5, 50, 95)
    fr = np.percentile(alphas, q)
    f0q = np.percentile(meds, q) if meds.size else np.array([np.nan] * 3)
    cover_fr, cover_f0 = [float(fr[0]), float(fr[2])], [float(f0q[0]), float(f0q[2])]
    if augment:  # the talker's own voice estimates at ~1 (its reference), so the augmentation's ratios are the range
        cover_fr = [min(cover_fr[0], augment["formant_ratio"][0]), max(cover_fr[1], augment["formant_ratio"][1])]
        cover_f0 = [min(cover_f0[0], augment["pitch_median_hz"][0]), max(cover_f0[1], augment["pitch_median_hz"][1])]
    return {"ltas_reference": ref.round(5).tolist(), "ltas_grid": {"start_hz": float(LTAS_GRID_HZ[0]),
                                                                   "step_octave": LTAS_STEP_OCT,
                                                                   "n": int(LTAS_GRID_HZ.shape[0])},
            "n_utterances": len(spectra), "f0_median_hz_percentiles": [float(x) for x in f0q],
            "formant_ratio_percentiles": [float(x) for x in fr], "percentiles": list(q),
            "covered": {"formant_ratio": cover_fr, "f0_median_hz": cover_f0}, "augmented": bool(augment)}


def voice_report(audio: np.ndarray, sample_rate: float, f0: np.ndarray, profile: dict | None,
                 source: str = "audio") -> dict:
    """How far the voice of ``audio`` (N,) (F0 track ``f0`` (T,) Hz) lies from the training talker(s)
    described by ``profile`` (:func:`training_profile`; None: models trained before it, an empty report).

    Returns ``{"f0_median_hz", "formant_ratio" (:func:`warp_factor` against the reference LTAS: > 1 a
    shorter vocal tract, formants up), "distance_octaves": {"formant", "f0"} (log2 of the ratio to the
    nearest end of the covered range, 0 inside it), "covered": the ranges, "outside": bool, "advice"}``.
    ``outside`` when the formant ratio lies beyond the covered range by more than :data:`FORMANT_MARGIN`
    or the median F0 by more than :data:`F0_MARGIN` (each a factor); a warning says so and how to adapt."""
    if not profile:
        return {}
    ref = np.asarray(profile["ltas_reference"], dtype=np.float64)
    s = ltas(audio, sample_rate)
    alpha = warp_factor(s, ref) if s is not None and ref.shape == s.shape else float("nan")
    f0m = median_f0(f0)
    cov = profile["covered"]

    def dist(x, lo_hi):
        lo, hi = lo_hi
        if not np.isfinite(x):
            return 0.0
        return float(np.log2(x / hi)) if x > hi else float(np.log2(x / lo)) if x < lo else 0.0

    d = {"formant": dist(alpha, cov["formant_ratio"]), "f0": dist(f0m, cov["f0_median_hz"])}
    outside = abs(d["formant"]) > np.log2(FORMANT_MARGIN) or abs(d["f0"]) > np.log2(F0_MARGIN)
    rep = {"f0_median_hz": round(f0m, 1) if np.isfinite(f0m) else None,
           "formant_ratio": round(alpha, 3) if np.isfinite(alpha) else None,
           "distance_octaves": {k: round(v, 3) for k, v in d.items()},
           "covered": cov, "outside": bool(outside)}
    if outside:
        rep["advice"] = ("the voice lies outside the training range; mouth motion may be less accurate - adapt the "
                         "models to this talker with 'avstim estimate adapt --data RECORDINGS --out MODELS'")
        log.warning("%s: voice outside the models' training range (formant ratio %s, covered %.2f-%.2f; median F0 "
                    "%s Hz, covered %.0f-%.0f Hz); %s", source, rep["formant_ratio"], *cov["formant_ratio"],
                    rep["f0_median_hz"], *cov["f0_median_hz"], rep["advice"].split("; ", 1)[1])
    return rep


def voice_meta(audio: np.ndarray, sample_rate: float, f0: np.ndarray, pca, source: str = "audio") -> dict:
    """``{"voice": voice_report(...)}`` for a track's ``meta`` against the profile stored with the face ``pca``
    (``pca.meta["voice"]``); {} for models trained without one.  Called by
    :func:`estimation.pipeline.estimate_track`."""
    rep = voice_report(audio, sample_rate, f0, getattr(pca, "meta", {}).get("voice"), source)
    return {"voice": rep} if rep else {}
