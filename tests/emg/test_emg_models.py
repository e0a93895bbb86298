import numpy as np
import pytest

from estimation.emg.ar2 import AR2
from estimation.emg.ctxmlp import EMGContextMLP, time_warp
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
    with pytest.raises(AvstimError, match="choose one of: ar2, recurrent-nn, recurrent-nn-ctx, emg-ctx-mlp"):
        make_emg_estimator("lstm")


def test_storage_roundtrip(tmp_path):
    rng = np.random.default_rng(5)
    Es, Ys, _ = _arx(rng, n_utt=3, T=40)
    for est in (AR2().fit(Es, Ys), RecurrentNN(n_hidden=3, max_iter=5, emg_lags=(0, 1)).fit(Es, Ys),
                EMGContextMLP(n_context=2, n_proj=3, n_hidden=4, max_epochs=2, n_seeds=2).fit(Es, Ys)):
        p = save_emg_model(est, tmp_path / "m.npz", meta={"method": "x"})
        back = load_emg_model(p)
        assert back.get_params() == est.get_params() and back.meta == {"method": "x"}
        assert np.allclose(back.predict(Es[0], Ys[0][:2]), est.predict(Es[0], Ys[0][:2]))
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(AvstimError, match="not a readable EMG model file"):
        load_emg_model(tmp_path / "bad.npz")


def _window_system(rng, n_utt=24, T=70, F=3, lead=2):
    """Y = smooth nonlinear function of E a few frames earlier + a slowly drifting offset."""
    Es, Ys, Gs = [], [], []
    for _ in range(n_utt):
        E = rng.normal(size=(T + 8, F))
        k = np.array([0.25, 0.5, 0.25])
        S = np.stack([np.convolve(E[:, f], k, mode="same") for f in range(F)], axis=1)
        g = np.stack([np.tanh(S[:, 0] + S[:, 1]), S[:, 2] ** 2 - 0.5], axis=1)[4 - lead:4 - lead + T]
        drift = np.zeros((T, 2))
        for n in range(1, T):
            drift[n] = 0.9 * drift[n - 1] + 0.05 * rng.normal(size=2)
        Es.append(E[4:4 + T])
        Gs.append(g)
        Ys.append(g + drift)
    return Es, Ys, Gs


def test_ctx_mlp_window_model_and_carry_over():
    """The window network learns a nonlinear, lagged map; the AR(1) carry-over picks up the
    drifting error so that a measured start (or a reset) helps the following frames; deterministic."""
    rng = np.random.default_rng(6)
    Es, Ys, Gs = _window_system(rng)
    kw = dict(n_context=4, n_proj=6, n_hidden=24, max_epochs=60, patience=10, n_seeds=1, learning_rate=3e-3,
              batch_size=32, weight_decay=1e-4, seed=1, time_warps=())
    a = EMGContextMLP(**kw).fit(Es[:18], Ys[:18])
    b = EMGContextMLP(**kw).fit(Es[:18], Ys[:18])
    assert np.array_equal(a.mlp_W1_, b.mlp_W1_) and np.array_equal(a.carry_, b.carry_)
    assert a.carry_.shape == (2,) and np.all((a.carry_ > 0.3) & (a.carry_ <= 0.95))
    r = [np.corrcoef(a.window_estimate(E)[:, k], G[:, k])[0, 1] for E, G in zip(Es[18:], Gs[18:]) for k in (0, 1)]
    assert np.mean(r) > 0.85, r
    ar = AR2(emg_lags=(-1, 0, 1, 2, 3)).fit(Es[:18], Ys[:18])

    def err(est):
        return np.mean([np.mean((est.predict(E, Y[:2]) - Y)[2:] ** 2) for E, Y in zip(Es[18:], Ys[18:])])

    assert err(a) < 0.7 * err(ar)
    # a measured state (as after a reset) makes the next frame closer to the truth than the window estimate
    e_state, e_win = [], []
    for E, Y in zip(Es[18:], Ys[18:]):
        z = a.window_estimate(E)
        n = np.arange(8, 62)
        e_state.append(np.abs(z[n] + a.carry_ * (Y[n - 1] - z[n - 1]) - Y[n]).mean())
        e_win.append(np.abs(z[n] - Y[n]).mean())
    assert np.mean(e_state) < 0.8 * np.mean(e_win)
    # without resets, from any start, the output converges to the window estimate (bounded)
    yh = a.predict(Es[18], np.full((2, 2), 50.0))
    assert np.allclose(yh[-5:], a.window_estimate(Es[18])[-5:], atol=1e-3)
    with pytest.raises(AvstimError, match=r"expected \(T, 3\)"):
        a.predict(np.zeros((10, 4)))


def test_time_warp():
    x = np.stack([np.arange(10.0), np.sin(np.arange(10.0))], axis=1)
    slow = time_warp(x, 1.5)
    assert slow.shape == (14, 2) and np.allclose(slow[:, 0], np.arange(14) / 1.5)
    assert np.allclose(time_warp(x, 1.0), x) and time_warp(x, 0.5).shape == (5, 2)
    y = x.copy()
    y[4, 1] = np.nan
    w = time_warp(y, 1.5)
    assert np.isnan(w[6, 1]) and np.isfinite(w[:5, 1]).all()  # frame 4 and its interpolants only
    with pytest.raises(AvstimError, match="time_warps"):
        EMGContextMLP(time_warps=(3.0,)).fit([x[:, :1]] * 3, [x[:, 1:]] * 3)
