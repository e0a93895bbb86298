import numpy as np
import pytest

from estimation.emg.ar2 import AR2
from estimation.emg.methods import EMG_METHODS, make_emg_estimator
from estimation.emg.recurrent import lagged
from estimation.emg.rnn import RecurrentNN
from estimation.emg.storage import load_emg_model, save_emg_model
from render.errors import AvstimError


def _arx(rng, n_utt=6, T=80, K=2, F=3, nonlinear=False):
    A1 = np.array([[1.2, 0.1], [0.0, 1.0]])[:K, :K]
    A2 = np.array([[-0.4, 0.0], [0.05, -0.3]])[:K, :K]
    B = rng.normal(size=(K, F)) * 0.5
    Es, Ys = [], []
    for _ in range(n_utt):
        E = np.abs(rng.normal(size=(T, F)))
        Y = np.zeros((T, K))
        for n in range(2, T):
            drive = np.tanh(3 * (E[n - 1] - 0.8)) if nonlinear else E[n - 1]
            Y[n] = A1 @ Y[n - 1] + A2 @ Y[n - 2] + B @ drive + 0.01 * rng.normal(size=K)
        Es.append(E)
        Ys.append(Y)
    return Es, Ys, (A1, A2, B)


def test_ar2_equals_closed_form_lstsq():
    rng = np.random.default_rng(0)
    Es, Ys, _ = _arx(rng)
    Ys[1][10] = np.nan  # a missing frame drops the rows that use it
    est = AR2().fit(Es, Ys)
    rows, tg = [], []
    for E, Y in zip(Es, Ys):
        for n in range(2, len(Y)):
            r = np.concatenate([Y[n - 1], Y[n - 2], E[n - 1], [1.0]])
            if np.all(np.isfinite(r)) and np.all(np.isfinite(Y[n])):
                rows.append(r)
                tg.append(Y[n])
    W, *_ = np.linalg.lstsq(np.array(rows), np.array(tg), rcond=None)
    K = 2
    assert len(rows) == sum(len(y) - 2 for y in Ys) - 3
    assert np.allclose(est.A1_, W[:K].T) and np.allclose(est.A2_, W[K:2 * K].T)
    assert np.allclose(est.B1_, W[2 * K:-1].T) and np.allclose(est.c_, W[-1])


def test_ar2_recovers_true_coefficients_and_free_runs():
    rng = np.random.default_rng(1)
    Es, Ys, (A1, A2, B) = _arx(rng)
    est = AR2().fit(Es, Ys)
    assert np.allclose(est.A1_, A1, atol=0.02) and np.allclose(est.A2_, A2, atol=0.02)
    assert np.allclose(est.B1_, B, atol=0.02)
    yh = est.predict(Es[0], Ys[0][:2])
    assert np.corrcoef(yh[:, 0], Ys[0][:, 0])[0, 1] > 0.95


def test_lagged_edges():
    E = np.arange(5.0)[:, None]
    assert np.allclose(lagged(E, (1, -1))[:, 0], [0, 0, 1, 2, 3]) and np.allclose(lagged(E, (1, -1))[:, 1],
                                                                                   [1, 2, 3, 4, 4])


def test_rnn_deterministic_and_beats_ar2_on_nonlinear_system():
    rng = np.random.default_rng(2)
    Es, Ys, _ = _arx(rng, n_utt=8, T=60, nonlinear=True)
    kw = dict(n_hidden=6, horizon=10, stride=3, max_iter=120, seed=3)
    a = RecurrentNN(**kw).fit(Es[:6], Ys[:6])
    b = RecurrentNN(**kw).fit(Es[:6], Ys[:6])
    for k in ("L_", "W_", "A_", "c_"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    ar = AR2().fit(Es[:6], Ys[:6])

    def err(est):
        return np.mean([np.mean((est.predict(E, Y[:2]) - Y) ** 2) for E, Y in zip(Es[6:], Ys[6:])])

    assert err(a) < 0.8 * err(ar)


def test_not_fitted_and_shape_errors():
    with pytest.raises(AvstimError, match="not fitted"):
        AR2().predict(np.zeros((5, 3)))
    rng = np.random.default_rng(4)
    Es, Ys, _ = _arx(rng, n_utt=2)
    est = AR2().fit(Es, Ys)
    with pytest.raises(AvstimError, match=r"expected \(T, 3\)"):
        est.predict(np.zeros((10, 4)))
    with pytest.raises(AvstimError, match=r"y_init has shape \(3, 2\)"):
        est.simulate(Es[0], np.zeros((3, 2)))
    with pytest.raises(AvstimError, match="frames"):
        AR2().fit(Es[0], Ys[0][:-1])


def test_dispatcher_lists_methods():
    for m in EMG_METHODS:
        assert make_emg_estimator(m).get_params()
    with pytest.raises(AvstimError, match="choose one of: ar2, recurrent-nn, recurrent-nn-ctx"):
        make_emg_estimator("lstm")


def test_storage_roundtrip(tmp_path):
    rng = np.random.default_rng(5)
    Es, Ys, _ = _arx(rng, n_utt=3, T=40)
    for est in (AR2().fit(Es, Ys), RecurrentNN(n_hidden=3, max_iter=5, emg_lags=(0, 1)).fit(Es, Ys)):
        p = save_emg_model(est, tmp_path / "m.npz", meta={"method": "x"})
        back = load_emg_model(p)
        assert back.get_params() == est.get_params() and back.meta == {"method": "x"}
        assert np.allclose(back.predict(Es[0], Ys[0][:2]), est.predict(Es[0], Ys[0][:2]))
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(AvstimError, match="not a readable EMG model file"):
        load_emg_model(tmp_path / "bad.npz")
