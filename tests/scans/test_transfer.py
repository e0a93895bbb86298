"""Posture transfer (scans.transfer): deformation transfer against closed forms."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from render.errors import AvstimError
from scans.align import Similarity
from scans.transfer import deformation_transfer, transfer_postures


def _patch(n=12, seed=0):
    """A bumpy n x n grid patch (mm) and a second, separate patch: two components."""
    x, y = np.meshgrid(np.linspace(0, 40, n), np.linspace(0, 40, n))
    z = 4 * np.exp(-((x - 20) ** 2 + (y - 20) ** 2) / 150)
    V = np.c_[x.ravel(), y.ravel(), z.ravel()]
    idx = np.arange(n * n).reshape(n, n)
    F = np.r_[np.c_[idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel()],
              np.c_[idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()]]
    V2 = V[: 4 * n] * 0.3 + [60.0, 0, 0]  # a small strip far away (e.g. the teeth)
    F2 = F[F.max(1) < 4 * n] + len(V)
    return np.r_[V, V2], np.r_[F, F2]


def _posture(V, seed=1):
    """A smooth non-rigid posture: a local bulge plus a shear."""
    rng = np.random.default_rng(seed)
    d = np.zeros_like(V)
    d[:, 2] = 3 * np.exp(-((V[:, 0] - 15) ** 2 + (V[:, 1] - 25) ** 2) / 60)
    d[:, 0] = 0.05 * V[:, 1]
    return d + rng.normal(0, 0.01, V.shape)


def test_target_equal_to_source_reproduces_the_posture():
    V, F = _patch()
    d = _posture(V)
    out = deformation_transfer(V, {"p": d}, V, F)["p"]
    assert np.allclose(out, d, atol=1e-6)


def test_similarity_copy_gets_the_similarity_offsets():
    V, F = _patch()
    d = _posture(V)
    T = Similarity(Rotation.from_euler("xyz", [10, -20, 5], degrees=True).as_matrix(), np.array([3.0, -7, 11]), 1.3)
    deform = transfer_postures({"p": d}, T, method="deformation", template_vertices=V, fitted_vertices=T.apply(V),
                               faces=F)["p"]
    sim = transfer_postures({"p": d}, T, method="similarity")["p"]
    assert np.allclose(deform, sim, atol=1e-6)
    assert np.allclose(sim, 1.3 * d @ T.R.T)


def test_a_rigid_posture_stays_rigid_on_a_differently_shaped_face():
    """Source posture = the whole mesh turned by 12 deg; the target is the source stretched
    1.4x in x (another face): every triangle's gradient is the rotation, so the target's
    posture is the target turned by the same rotation (up to a translation per part) —
    unlike carrying the source offsets over, which shears it."""
    V, F = _patch()
    R = Rotation.from_euler("z", 12, degrees=True).as_matrix()
    d = V @ R.T - V
    X = V * [1.4, 1.0, 1.0]
    out = deformation_transfer(V, {"rot": d}, X, F)["rot"]
    main = np.arange(len(V) - 48)  # the first component
    Xp = X[main] + out[main]
    c = Xp.mean(0) - X[main].mean(0) @ R.T
    assert np.allclose(Xp, X[main] @ R.T + c, atol=1e-3)
    naive = X[main] + d[main]
    assert not np.allclose(naive, X[main] @ R.T + (naive.mean(0) - X[main].mean(0) @ R.T), atol=0.5)


@pytest.mark.parametrize("kw, match", [
    (dict(method="poisson"), r"method 'poisson' is unknown; choose one of: similarity, deformation"),
    (dict(method="deformation"), r"needs template_vertices, fitted_vertices and faces"),
])
def test_transfer_bad_arguments(kw, match):
    with pytest.raises(AvstimError, match=match):
        transfer_postures({"p": np.zeros((3, 3))}, Similarity(np.eye(3), np.zeros(3), 1.0), **kw)


def test_deformation_transfer_bad_shapes():
    V, F = _patch(4)
    with pytest.raises(AvstimError, match=r"source .* and target .* neutrals"):
        deformation_transfer(V, {}, V[:-1], F)
    with pytest.raises(AvstimError, match=r"posture 'p' offsets have shape \(3, 3\)"):
        deformation_transfer(V, {"p": np.zeros((3, 3))}, V, F)
    with pytest.raises(AvstimError, match=r"degenerate"):
        Vd = V.copy()
        Vd[F[0, 1]] = Vd[F[0, 0]]
        Vd[F[0, 2]] = Vd[F[0, 0]]
        deformation_transfer(Vd, {"p": np.zeros_like(V)}, V, F)


def test_folded_target_triangles_take_the_template_edge_changes():
    """A vertex of the target pushed past its neighbour folds its fan of triangles.  Their
    edges cannot carry the source's strong local stretch (a 10 mm bulge centred there), so
    they take the source's edge changes; the rest of the mesh gets the exact posture (the
    target equals the source outside the fan).  Applying the gradients to the folded
    triangles instead would spread errors of ~2.7 mm over the neighbourhood."""
    V, F = _patch()
    k = 5 * 12 + 5  # an interior vertex of the grid
    d = np.zeros_like(V)
    d[:, 2] = 10 * np.exp(-((V[:, 0] - V[k, 0]) ** 2 + (V[:, 1] - V[k, 1]) ** 2) / 15)
    d[:, 0] = 0.3 * d[:, 2]
    X = V.copy()
    X[k] = X[k] + (X[k - 1] - X[k]) * 2.5 + [0, 0, -0.5]
    out = deformation_transfer(V, {"p": d}, X, F)["p"]
    fan = np.isin(np.arange(len(V)), F[(F == k).any(1)].ravel())
    assert np.isfinite(out).all()
    assert np.abs(out - d)[~fan].max() < 0.05, np.abs(out - d)[~fan].max()
