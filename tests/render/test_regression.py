"""Image regression against the stored 96x72 references (render/references/): real renders,
FLIP + pooled mean with tolerances from noise-only runs (see render/regression.py).

Set AVSTIM_UPDATE_REFERENCES=1 (or run 'python -m render.regression --update-references')
to re-render the references after an intended change."""

import os

import pytest

pytest.importorskip("flip_evaluator", reason="flip-evaluator (NVIDIA FLIP) is not installed")

from render import regression  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def maybe_update():
    if os.environ.get("AVSTIM_UPDATE_REFERENCES") == "1":
        regression.update_references(progress=False)


@pytest.mark.parametrize("case", list(regression.CASES))
def test_passes_on_five_seeds(case, tmp_path):
    for seed in range(1, 6):
        ok, rep = regression.check(case, seed=seed, diff_dir=tmp_path)
        assert ok, f"seed-only noise failed the regression check: {rep}"
    assert list(tmp_path.iterdir()) == []  # no diff images for passing checks


@pytest.mark.parametrize("case", list(regression.CASES))
@pytest.mark.parametrize("scale", [1.02, 0.98])
def test_fails_on_two_percent_albedo_change(case, scale, tmp_path):
    ok, rep = regression.check(case, seed=1, albedo_scale=scale, diff_dir=tmp_path)
    assert not ok and "pooled" in rep["failed"], rep
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(f"{case}_seed1_{k}" for k in ("flip.png", "test.png", "ref.png", "absdiff.exr"))


def test_tolerances_were_derived_from_noise_runs():
    import json

    tol = json.loads((regression.REF_DIR / "tolerances.json").read_text())
    for case in regression.CASES:
        t = tol[case]
        assert len(t["noise_seeds"]) == regression.NOISE_RUNS and min(t["noise_seeds"]) >= regression.NOISE_SEED0
        for k in ("flip", "pooled"):
            m = t[k]
            assert m["tolerance"] == pytest.approx(max(m["noise_mean"] + 5 * m["noise_sd"], 1.25 * m["noise_max"]))


def test_missing_reference_is_a_clear_error(tmp_path):
    from render.errors import AvstimError

    with pytest.raises(AvstimError, match="update-references"):
        regression.check("perception", seed=1, ref_dir=tmp_path)
