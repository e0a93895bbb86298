import numpy as np
import pytest

from estimation.emg.resets import marker_error_mm, run_closed_loop
from render.errors import AvstimError

# one PC; two markers moving 1 and 2 mm per PC unit -> marker error = 2 * |PC error|
BASIS = np.array([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]])


def drift(y1, y2, u):
    return y1 + u[:, :1]


def test_marker_error_is_max_euclidean():
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, 5, 3))
    d = rng.normal(size=(4, 3))
    want = [max(np.linalg.norm(sum(d[i, k] * basis[k, m] for k in range(3))) for m in range(5)) for i in range(4)]
    assert np.allclose(marker_error_mm(d, basis), want)


@pytest.mark.parametrize("thr", [4.0, 5.0, 7.5])
def test_reset_exactly_when_error_crosses_threshold(thr):
    T = 30
    u = np.ones((T, 1))  # the model drifts 1 PC unit (2 mm) per frame away from the measured 0
    measured = np.zeros((T, 1))
    yhat, resets = run_closed_loop(drift, u, np.zeros((2, 1)), measured=measured, threshold_mm=thr, basis=BASIS)
    # replay independently: error of the un-reset prediction at every frame
    y = np.zeros(T)
    expected = []
    for n in range(2, T):
        p = y[n - 1] + 1.0
        err = 2 * abs(p - 0.0)
        if err > thr:
            expected.append(n)
            p = 0.0
        y[n] = p
    assert resets.tolist() == expected and len(expected) > 2
    assert np.allclose(yhat[:, 0], y)
    # error == threshold is not a crossing: with thr = 4 the 2-step error (4 mm) must not reset
    if thr == 4.0:
        assert 3 not in resets.tolist() and 4 in resets.tolist()
    # between resets every kept estimate is within the threshold
    kept = np.setdiff1d(np.arange(2, T), resets)
    assert np.all(marker_error_mm(yhat[kept] - measured[kept], BASIS) <= thr)


def test_no_threshold_no_resets_and_missing_frames_not_checked():
    T = 12
    u = np.ones((T, 1))
    measured = np.zeros((T, 1))
    y, r = run_closed_loop(drift, u, np.zeros((2, 1)))
    assert r.size == 0 and np.allclose(y[:, 0], [0, 0] + list(range(1, T - 1)))
    measured[2:8] = np.nan
    y, r = run_closed_loop(drift, u, np.zeros((2, 1)), measured=measured, threshold_mm=1.0, basis=BASIS)
    assert r.tolist() == list(range(8, T))


def test_reset_needs_measurements():
    with pytest.raises(AvstimError, match="needs the measured PCs"):
        run_closed_loop(drift, np.ones((5, 1)), np.zeros((2, 1)), threshold_mm=2.0)
    with pytest.raises(AvstimError, match="threshold_mm=-1"):
        run_closed_loop(drift, np.ones((5, 1)), np.zeros((2, 1)), measured=np.zeros((5, 1)),
                        threshold_mm=-1, basis=BASIS)
