"""Smooth-displacement refinement (scans.smooth): the tangential placement comes from the landmarks
and the bending energy, not from closest points."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from render.errors import AvstimError
from scans.intake import load_scan
from scans.smooth import bending_refine, cotangent_laplacian
from tests.scans.conftest import face_like, write_ply


def test_cotangent_laplacian_is_symmetric_and_kills_linear_fields_on_a_plane():
    g = np.arange(12, dtype=float)
    X, Y = np.meshgrid(g, g)
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    V[:, :2] += np.random.default_rng(0).uniform(-0.2, 0.2, (len(V), 2))  # irregular, still planar
    idx = np.arange(144).reshape(12, 12)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    L, area = cotangent_laplacian(V, F)
    assert abs(L - L.T).max() < 1e-12 and np.allclose(np.asarray(L.sum(1)).ravel(), 0)
    inner = idx[1:-1, 1:-1].ravel()
    f = 2.0 * V[:, 0] - 3.0 * V[:, 1] + 1.0
    assert np.abs((L @ f)[inner]).max() < 1e-9  # linear precision (cotangent weights)
    Lu, _ = cotangent_laplacian(V, F, uniform=True)
    assert np.abs((Lu @ f)[inner]).max() > 1e-3  # uniform weights lack it on an irregular mesh
    tri = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    assert area.sum() == pytest.approx(tri.sum())


def test_bending_refine_undoes_a_slide_along_the_surface(tmp_path):
    # the template lies on the scan (a sphere) but rotated along it by 4 degrees: closest points say
    # nothing about that; 8 landmarks and the smooth displacement must put every vertex back
    V, F = face_like(subdiv=4)
    Vs, Fs = face_like(subdiv=6)  # the scan: another tessellation of the same sphere
    scan = load_scan(write_ply(tmp_path / "scan.ply", Vs, Fs), max_hole_edges=0)
    R = Rotation.from_euler("y", 4, degrees=True).as_matrix()
    truth = V @ R.T
    pick = [int(np.argmin(np.linalg.norm(V - p, axis=1))) for p in
            90 * np.array([[0, 0, 1], [0.5, 0, 0.85], [-0.5, 0, 0.85], [0, 0.5, 0.85], [0, -0.5, 0.85],
                           [0.6, 0.6, 0.5], [-0.6, -0.6, 0.5], [0.6, -0.6, 0.5]])]
    front = V[:, 2] > 20  # away from the cut edge, where the rotated truth leaves the scan
    e0 = np.linalg.norm(V - truth, axis=1)[front].mean()
    X, ok = bending_refine(V, F, scan, reference=V, landmark_index=pick, landmark_target=truth[pick])
    e = np.linalg.norm(X - truth, axis=1)[front]
    assert e0 > 4.0, e0
    assert e.mean() < 0.2 * e0, (e.mean(), e0)  # 0.71 of 5.16 mm measured
    assert np.abs(np.linalg.norm(X[front], axis=1) - 90.0).max() < 0.3  # still on the sphere
    assert ok[front].mean() > 0.95


def test_bending_refine_checks_shapes(tmp_path):
    V, F = face_like(subdiv=3)
    scan = load_scan(write_ply(tmp_path / "s.ply", V, F), max_hole_edges=0)
    with pytest.raises(AvstimError, match="reference"):
        bending_refine(V, F, scan, reference=V[:-1])
    with pytest.raises(AvstimError, match="landmark_target"):
        bending_refine(V, F, scan, reference=V, landmark_index=[0, 1], landmark_target=np.zeros((3, 3)))
