"""Marker map ridge alpha chosen by leave-one-posture-out (scans.basis.choose_alpha)."""

import numpy as np
import pytest

from render.errors import AvstimError
from scans.basis import ALPHAS, build_face_model, choose_alpha


class _Mesh:
    def __init__(self, V):
        self.vertices = V
        self.faces = np.array([[i, i + 1, i + 2] for i in range(len(V) - 2)])
        self.face_part = np.zeros(len(self.faces), np.int64)
        self.part_names = ("skin",)


def _postures(rng, N=240, K=3, P=7, noise=0.0):
    basis = rng.normal(size=(K, N, 3))
    W = rng.normal(size=(P, K)) * 2
    return {f"p{i}": np.tensordot(W[i], basis, axes=1) + noise * rng.normal(size=(N, 3)) for i in range(P)}


def test_loo_alpha_reproduces_held_out_postures():
    rng = np.random.default_rng(0)
    post = _postures(rng)
    mv = {f"m{i}": i * 20 for i in range(12)}
    P = np.stack(list(post.values()))
    alpha, scores = choose_alpha(P, np.array(list(mv.values())), variance=0.999)
    assert alpha in scores and set(scores) == {float(a) for a in ALPHAS}
    assert scores[alpha] == min(scores.values())
    # linear, noise-free postures (3 modes, 6 others per fold): markers determine the weights,
    # so little shrinkage wins and the strongest penalty is clearly worse
    assert alpha <= 1e-2 and scores[alpha] < 0.5 * scores[max(scores)]
    face = build_face_model(_Mesh(rng.normal(size=(240, 3)) * 30), mv, post, alpha="loo", variance=0.999)
    assert face.provenance["marker_map_alpha"] == alpha
    for name, off in post.items():  # every posture comes back from its markers
        rec = face.deform(face.weights_from_marker_offsets(off[list(mv.values())][None])[0]) - face.vertices
        assert np.abs(rec - off).max() < 0.05 * np.abs(off).max(), name


def test_alpha_must_be_number_or_loo():
    rng = np.random.default_rng(1)
    with pytest.raises(AvstimError, match="alpha='cv'"):
        build_face_model(_Mesh(rng.normal(size=(240, 3))), {"a": 0, "b": 5, "c": 9}, _postures(rng, P=3),
                         alpha="cv")


def test_marker_pose_trusts_the_markers_the_postures_do_not_move():
    """Half the markers never move (a head); the other half move with the postures. A posture
    seen in another head pose: the motion-weighted fit finds that pose, an unweighted one does not."""
    from scipy.spatial.transform import Rotation

    from scans.align import procrustes

    rng = np.random.default_rng(4)
    N = 240
    V = rng.normal(size=(N, 3)) * 30
    mv = {f"m{i}": i * 20 for i in range(12)}
    basis = rng.normal(size=(2, N, 3))
    basis[:, [mv[f"m{i}"] for i in range(6)]] = 0.0  # m0..m5 are rigid with the head
    post = {f"p{i}": np.tensordot(rng.normal(size=2) * 3, basis, axes=1) for i in range(5)}
    face = build_face_model(_Mesh(V), mv, post, alpha=1e-3, variance=0.999)
    motion = face.marker_motion()
    assert np.allclose(motion[:6], 0) and (motion[6:] > 3).all()
    R = Rotation.from_euler("xyz", [6, -4, 3], degrees=True).as_matrix()
    shape = V + np.tensordot([4.0, -3.0], basis, axes=1)  # a posture the model can reproduce
    seen = shape[list(mv.values())] @ R.T + [10.0, -5.0, 3.0]
    T = face.marker_pose(seen)
    assert np.abs(T.R - R.T).max() < 2e-3 and T.s == 1.0  # the head pose (moving markers weigh < 0.1)
    w = face.weights_from_marker_offsets((T.apply(seen) - face.marker_positions())[None])[0]
    assert np.abs(face.deform(w) - shape).max() < 0.05 * np.abs(shape - V).max()
    plain = procrustes(seen, face.marker_positions(), scale=False)
    assert np.abs(plain.R - R.T).max() > 10 * np.abs(T.R - R.T).max()
    with pytest.raises(AvstimError, match=r"marker_pose: points have shape \(11, 3\); expected \(12, 3\)"):
        face.marker_pose(seen[:11])
