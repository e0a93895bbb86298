"""Face estimation under other voices, the voice report, and adaptation to a new talker (issue 17).

    .venv/bin/python benchmarks/voice_robustness.py --models BASE AUG [--n-test 160] [--adapt 10,25,50,100]
        [--json OUT]

The held-out utterances are the last 20 % of the sha1-sorted ids of ``../shared/data/grid_s1`` (160; the
split of ``avstim estimate train --holdout 0.2``).  Each is scored with its own voice and under the four
voice changes of the issue, made here with Praat's "Change gender" (parselmouth; formant ratio / pitch
median Hz / pitch range: 1.18/210/1, 0.90/85/1, 1.00/190/1.3, 1.12/keep/1) and a child-like one beyond the
training augmentation's range (1.30/250/1, to check the voice report's warning), the motion unchanged.
Every ``--models`` folder (trained with ``estimate train --holdout 0.2``: the first one is the baseline,
e.g. ``--augment 0``, the next ones e.g. the default ``--augment 3``) is scored with the default face
method: ``r_T`` of the estimator alone (``r_T_without_closure``, the issue's number), ``r_T`` of the
default pipeline (closure head + rest in pauses), the mouth numbers of
:func:`estimation.analysis.closure_scores` on the own voice, and each voice's ratio of ``r_T`` to the
baseline's, measured in the same run.  The voice report (:func:`estimation.voice.voice_report`) of every
held-out utterance and voice gives the share flagged ``outside``.

``--adapt``: a "new talker" is a voice of the training-split utterances (``--adapt-voice``, default the
child-like one, outside what the augmented models cover); the last models folder is adapted
(:func:`estimation.adapt.adapt_models`) on the first N of them and scored on the held-out utterances in that
voice (the learning curve; N = 0 is the unadapted model).
"""

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimation.models import load_closure_model, load_face_model, load_head_model, load_pca  # noqa: E402
from estimation.train import (SAMPLE_RATE, Dataset, list_ids, load_utterance, score_models,  # noqa: E402
                              split_ids, voice_copy)
from estimation.voice import TEST_VOICES, voice_report  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "grid_s1"
VOICES = {"own": None, **TEST_VOICES, "child": (1.30, 250.0, 1.0)}  # child: beyond the augmentation's range


def voiced_sets(data, ids, voices):
    """{voice: Dataset} of utterances ``ids`` with their audio voice-changed (the motion the recording's), and
    {voice: [(audio, f0)]} for the voice report."""
    from estimation.audio import load_audio

    sets, audio = {v: [] for v in voices}, {v: [] for v in voices}
    names = fps = None
    for uid in ids:
        u, names, fps = load_utterance(data, uid)
        x = load_audio(u.audio_path, target_rate=SAMPLE_RATE)[0]
        for v, p in voices.items():
            if p is None:
                sets[v].append(u)
                audio[v].append((x, u.f0))
                continue
            c, y = voice_copy(u, p, fps=fps, suffix=v, audio=x)
            sets[v].append(c)
            audio[v].append((y, c.f0))
    return {v: Dataset(us, names, fps, {"data_dir": str(data)}) for v, us in sets.items()}, audio


def model_set(d):
    pca = load_pca(models_dir=d)
    return {"pca": pca, "face": {"context-mlp": load_face_model("context-mlp", models_dir=d)},
            "head": {"context-mlp": load_head_model("context-mlp", models_dir=d)},
            **({"closure": c} if (c := load_closure_model(models_dir=d, pca=pca)) is not None else {})}


def scores(models, ds):
    r = score_models(ds, models)
    m = r["methods"]["context-mlp"]
    out = {"r_T_face": m.get("r_T_without_closure", m["r_T"]), "r_T_default": m["r_T"],
           "r_head": r["head"]["context-mlp"]["r_head"]}
    if "lips" in m:
        lp, ms = m["lips"], r["lips"]["measured"]
        out["lips"] = {"bilabial_closed": lp["bilabial_closure_rate"],
                       "b_g_contrast_of_measured": lp["bilabial_velar_contrast_mm"] / ms["bilabial_velar_contrast_mm"],
                       "silence_closed": lp["silence_rest_share"]}
    return out


def report_shares(models, audio):
    prof = models["pca"].meta.get("voice")
    if not prof:
        return None
    out = {}
    for v, items in audio.items():
        reps = [voice_report(x, 16000, f0, prof) for x, f0 in items]
        out[v] = {"outside": float(np.mean([r["outside"] for r in reps])),
                  "formant_ratio_median": float(np.median([r["formant_ratio"] for r in reps])),
                  "f0_median_hz": float(np.nanmedian([r["f0_median_hz"] or np.nan for r in reps]))}
    return out


def learning_curve(models_dir, data, train_ids, test_ds, ns, voice):
    from estimation.adapt import adapt_models

    pool, _ = voiced_sets(data, train_ids[: max(ns)], {"new": VOICES[voice]})
    pool = pool["new"]
    base = model_set(models_dir)
    curve = {0: scores(base, test_ds)["r_T_face"]}
    for n in ns:
        ad = adapt_models(pool.subset([u.id for u in pool.utterances[:n]]), models_dir)
        m = {**base, "face": ad["face"], **({"closure": ad["closure"]} if ad["closure"] is not None else {})}
        curve[n] = scores(m, test_ds)["r_T_face"]
        print(f"adapt n={n}: r_T {curve[n]:.3f} (unadapted {curve[0]:.3f})", flush=True)
    return curve


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", nargs="+", required=True, help="model folders (first: the baseline)")
    ap.add_argument("--data", default=str(SHARED))
    ap.add_argument("--n-test", type=int, default=None, help="score the first N held-out utterances (default all)")
    ap.add_argument("--adapt", default="", help="learning curve sizes, e.g. 10,25,50,100 (adapts the last --models)")
    ap.add_argument("--adapt-voice", default="child", choices=[v for v in VOICES if v != "own"])
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    t0 = time.perf_counter()
    train_ids, test_ids = split_ids(list_ids(a.data), 0.2)
    test_ids = test_ids[: a.n_test] if a.n_test else test_ids
    sets, audio = voiced_sets(a.data, test_ids, VOICES)
    print(f"{len(test_ids)} held-out utterances x {len(VOICES)} voices ({time.perf_counter() - t0:.0f} s)", flush=True)
    res = {"n_test": len(test_ids), "voices": {k: v for k, v in VOICES.items()}, "models": {}}
    base = None
    for d in a.models:
        models = model_set(d)
        r = {v: scores(models, ds) for v, ds in sets.items()}
        base = base or r
        for v in r:
            r[v]["ratio_to_baseline"] = r[v]["r_T_face"] / base[v]["r_T_face"]
        res["models"][d] = {"scores": r, "report": report_shares(models, audio),
                            "augment": models["pca"].meta.get("augment")}
        print(d, " ".join(f"{v}: {s['r_T_face']:.3f} ({s['ratio_to_baseline']:.3f}x)" for v, s in r.items()),
              flush=True)
        if "lips" in r["own"]:
            print("  own voice mouth:", json.dumps({k: round(x, 3) for k, x in r["own"]["lips"].items()}))
        if res["models"][d]["report"]:
            print("  report outside share:", {v: round(x["outside"], 3) for v, x in res["models"][d]["report"].items()})
    if a.adapt:
        ns = [int(n) for n in a.adapt.split(",")]
        res["adapt"] = {"models": a.models[-1], "voice": a.adapt_voice,
                        "r_T_face": learning_curve(a.models[-1], a.data, train_ids, sets[a.adapt_voice], ns,
                                                   a.adapt_voice)}
    res["seconds"] = time.perf_counter() - t0
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    print(f"done in {res['seconds']:.0f} s")


if __name__ == "__main__":
    main()
