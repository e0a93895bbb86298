"""Pieces of the one-scan talking face: UV transfer, posture transfer."""

import numpy as np
from scipy.spatial.transform import Rotation

from scans.align import Similarity
from scans.hero import transfer_postures, transfer_uv
from scans.intake import Scan


def test_transfer_uv_is_the_closest_points_uv():
    n = 30
    x, y = np.meshgrid(np.linspace(0, 100, n), np.linspace(0, 100, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    F = np.r_[np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()],
              np.c_[idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()]]
    scan = Scan(vertices=V, faces=F, normals=np.tile([0, 0, 1.0], (n * n, 1)), boundary=np.zeros(n * n, bool),
                uv=V[:, :2] / 100.0)
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(5, 95, (50, 2)), rng.normal(0, 0.5, 50)]
    uv, info = transfer_uv(scan, P, np.array([[0, 1, 2]]))
    assert np.allclose(uv, P[:, :2] / 100.0, atol=1e-6)  # linear uv: exact, not the nearest vertex's
    assert info["far_vertices"] == 0


def test_transfer_postures_rotates_and_scales():
    R = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    T = Similarity(R, np.array([5.0, 0, 0]), 1.5)
    d = np.random.default_rng(1).normal(size=(10, 3))
    out = transfer_postures({"a": d}, T, method="similarity")["a"]
    assert np.allclose(out, 1.5 * d @ R.T)
