"""Marker residual field (scans.markerfield): surface kriging of what the modes leave at the markers."""

import numpy as np
import pytest

from render.errors import AvstimError
from scans.basis import build_face_model, choose_field
from scans.facemodel import FaceModel
from scans.markerfield import gain_matrix, marker_gain, surface_covariance


def _grid(nx=41, ny=41, step=1.0, slit=None):
    """Flat (nx*ny) grid mesh in the z=0 plane, mm.  slit=(row, x_max): the triangles between
    that row and the next are left out for x < x_max (two lips, joined beyond x_max)."""
    xs, ys = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step)
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], 1)
    F = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            if slit is not None and j == slit[0] and i * step < slit[1]:
                continue
            a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
            F += [[a, b, d], [a, d, c]]
    return V, np.array(F)


def test_surface_covariance_is_positive_definite_and_decays_with_distance():
    V, F = _grid()
    centre = 20 * 41 + 20
    # clustered markers (2 mm apart) and spread ones: a covariance matrix, whatever the layout
    src = np.array([centre, centre + 2, centre + 4, centre + 2 * 41, 5 * 41 + 5, 35 * 41 + 35])
    C = surface_covariance(V, F, src, length_mm=8.0)
    assert C.shape == (len(V), len(src))
    Cmm = C[src]
    np.testing.assert_allclose(Cmm, Cmm.T, atol=1e-9 * np.abs(Cmm).max())
    assert np.linalg.eigvalsh(Cmm).min() > 0
    assert np.mean(np.diag(Cmm)) == pytest.approx(1.0)
    C4 = surface_covariance(V, F, src[:1], length_mm=4.0)
    row = C4[20 * 41 + np.arange(20, 41), 0]  # along +x from the centre to the border
    assert np.all(np.diff(row) < 0) and row[-1] < 0.05 * row[0]  # range ~ 2.8 lengths (Matérn 1)
    with pytest.raises(AvstimError, match="length -1"):
        surface_covariance(V, F, src, length_mm=-1.0)


def test_gain_interpolates_without_noise_and_shrinks_with_it():
    V, F = _grid()
    src = np.array([5 * 41 + 5, 20 * 41 + 20, 35 * 41 + 30])
    r = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, -1.5]])
    G0 = marker_gain(V, F, src, length_mm=6.0, sd_mm=1.0, noise_mm=0.0)
    assert G0.shape == (len(V), 3)
    assert np.allclose(G0[src] @ r, r, atol=1e-6)  # exact at the markers
    G = marker_gain(V, F, src, length_mm=6.0, sd_mm=1.0, noise_mm=0.5)
    at = G[src] @ r
    assert np.all(np.linalg.norm(at, axis=1) < 0.9 * np.linalg.norm(r, axis=1))  # noise: shrunk
    assert np.all(np.linalg.norm(at, axis=1) > 0.5 * np.linalg.norm(r, axis=1))
    G3 = marker_gain(V, F, src, length_mm=3.0, sd_mm=1.0, noise_mm=0.5)
    far = np.linalg.norm(V[:, None, :2] - V[src][None, :, :2], axis=2).min(1) > 15
    assert far.any() and np.abs(G3[far] @ r).max() < 0.02 * np.abs(r).max()  # far from every marker: ~untouched


def test_a_lip_residual_does_not_drag_the_other_lip():
    V, F = _grid(slit=(20, 30.0))
    upper, lower = 21 * 41 + 10, 20 * 41 + 10  # 1 mm apart, on either side of the slit
    src = np.array([upper])
    G = gain_matrix(surface_covariance(V, F, src, length_mm=8.0), src, sd_mm=2.0, noise_mm=0.1)
    assert G[upper, 0] > 0.9
    assert G[21 * 41 + 12, 0] > 0.6  # same lip, 2 mm away: moves along
    assert G[lower, 0] < 0.1  # the other lip, 1 mm away in space: nearly stays
    V2, F2 = _grid()  # without the slit the same point follows
    G2 = gain_matrix(surface_covariance(V2, F2, src, length_mm=8.0), src, sd_mm=2.0, noise_mm=0.1)
    assert G2[lower, 0] > 0.6


class _Mesh:
    def __init__(self, V, F):
        self.vertices, self.faces = V, F
        self.face_part = np.zeros(len(F), np.int64)
        self.part_names = ("skin",)


def _bump_postures(V, centres, rng, width=5.0):
    """One posture per centre: a smooth local bump (mostly +z, a little sideways), each its own
    region, so a posture left out is not a blend of the others."""
    out = {}
    for i, c in enumerate(centres):
        g = np.exp(-0.5 * (np.linalg.norm(V[:, :2] - c, axis=1) / width) ** 2)
        out[f"p{i}"] = g[:, None] * (np.array([0.0, 0.0, 3.0]) + rng.normal(0, 0.5, 3))
    return out


def test_loo_field_recovers_a_posture_outside_the_span():
    rng = np.random.default_rng(0)
    V, F = _grid()
    mesh = _Mesh(V, F)
    centres = [(8, 8), (32, 8), (8, 32), (32, 32), (20, 20), (20, 6)]
    post = _bump_postures(V, centres, rng)
    idx = [j * 41 + i for j in range(4, 40, 6) for i in range(4, 40, 6)]
    mv = {f"m{k}": v for k, v in enumerate(idx)}
    mvi = np.array(idx)
    P = np.stack(list(post.values()))
    field, scores = choose_field(P, mvi, V, F, alpha=1e-2, noise_mm=0.05, variance=0.999)
    assert field is not None and scores[f"{field[0]:g}/{field[1]:g}"] < 0.5 * scores["none"]
    assert field[2] == 0.05
    # a new bump where no posture moved: the modes alone miss it, the field follows the markers
    new = _bump_postures(V, [(28, 20)], np.random.default_rng(5))["p0"]
    for mf, limit in ((None, None), ("loo", 0.35)):
        face = build_face_model(mesh, mv, post, alpha=1e-2, variance=0.999, marker_field=mf, marker_noise_mm=0.05)
        w = face.weights_from_marker_offsets(new[mvi][None])[0]
        assert w.shape == (face.n_weights,)
        err = np.linalg.norm(face.deform(w) - face.vertices - new, axis=1).mean()
        if mf is None:
            assert face.n_weights == face.n_modes and face.marker_field is None
            base = err
        else:
            assert face.n_weights == face.n_modes + 3 * len(mv)
            assert face.provenance["marker_field"] == list(face.marker_field)
            assert err < limit * base, (err, base)
            # the first K weights alone are the modes' reconstruction
            assert np.linalg.norm(face.deform(w[:face.n_modes]) - face.vertices - new, axis=1).mean() == \
                pytest.approx(base, rel=1e-6)


def test_field_round_trips_through_the_file(tmp_path):
    rng = np.random.default_rng(2)
    V, F = _grid(21, 21)
    post = _bump_postures(V, [(5, 5), (15, 5), (10, 15)], rng, width=3.0)
    mv = {f"m{k}": v for k, v in enumerate(range(0, 441, 37))}
    face = build_face_model(_Mesh(V, F), mv, post, alpha=1e-2, marker_field=[6.0, 1.0, 0.2])
    off = rng.normal(0, 1, (2, len(mv), 3))
    w = face.weights_from_marker_offsets(off)
    back = FaceModel.load(face.save(tmp_path / "f.npz"))
    np.testing.assert_array_equal(back.marker_field, [6.0, 1.0, 0.2])
    np.testing.assert_allclose(back.deform(w[1]), face.deform(w[1]), atol=1e-4)
    plain = build_face_model(_Mesh(V, F), mv, post, alpha=1e-2)
    assert FaceModel.load(plain.save(tmp_path / "p.npz")).marker_field is None


@pytest.mark.parametrize("kwargs, match", [
    (dict(marker_field="gp"), "marker_field='gp'"),
    (dict(marker_field=[6.0, 0.0, 0.2]), "field 'marker_field'"),
    (dict(marker_field=[6.0, 1.0]), "field 'marker_field'"),
])
def test_bad_field_settings(kwargs, match):
    rng = np.random.default_rng(3)
    V, F = _grid(11, 11)
    post = _bump_postures(V, [(3, 3), (7, 7), (3, 7)], rng, width=2.0)
    with pytest.raises(AvstimError, match=match):
        build_face_model(_Mesh(V, F), {"a": 0, "b": 60, "c": 120}, post, alpha=1e-2, **kwargs)


def test_weights_of_the_wrong_length_name_both_lengths():
    rng = np.random.default_rng(4)
    V, F = _grid(11, 11)
    post = _bump_postures(V, [(3, 3), (7, 7), (3, 7)], rng, width=2.0)
    face = build_face_model(_Mesh(V, F), {"a": 0, "b": 60, "c": 120}, post, alpha=1e-2,
                            marker_field=[4.0, 1.0, 0.1])
    with pytest.raises(AvstimError, match=rf"expected \({face.n_modes},\) or \({face.n_modes + 9},\)"):
        face.deform(np.zeros(face.n_modes + 1))


def test_a_field_face_renders_a_track_and_follows_its_markers(face):
    """The default face with a field: a speech track's weights carry the residual (n_weights
    columns), the marker vertices land nearer the track's markers than with the modes alone, and
    the real frame loop renders them."""
    import dataclasses

    from estimation.models import load_pca, pca_rest
    from estimation.track import FaceTrack
    from render.frames import FaceRenderer
    from render.stimulus import mode_weights
    from scenes import presets

    ff = dataclasses.replace(face, marker_field=np.array([12.0, 2.0, 0.3]))
    pca = load_pca()
    rng = np.random.default_rng(0)
    pcs = rng.normal(0, 1, (3, pca.components_.shape[0])) * np.sqrt(pca.explained_variance_) * 2
    track = FaceTrack(fps=25.0, face_pcs=pcs, head_pose=np.zeros((3, 6)), pca_mean=pca.mean_,
                      pca_basis=pca.components_, marker_names=tuple(pca.meta["marker_names"]), rest=pca_rest(pca))
    w_modes, w = mode_weights(track, face), mode_weights(track, ff)
    K = face.n_modes
    assert w_modes.shape == (3, K) and w.shape == (3, ff.n_weights) == (3, K + 3 * len(face.marker_names))
    np.testing.assert_allclose(w[:, :K], w_modes)
    for t in range(3):
        target = w[t, K:].reshape(-1, 3) + (face.deform(w_modes[t]) - face.vertices)[face.marker_vertex]
        miss_modes = np.linalg.norm((face.deform(w_modes[t]) - face.vertices)[face.marker_vertex] - target, axis=1)
        miss_field = np.linalg.norm((ff.deform(w[t]) - face.vertices)[face.marker_vertex] - target, axis=1)
        assert miss_field.mean() < 0.5 * miss_modes.mean(), (t, miss_field.mean(), miss_modes.mean())
    r = FaceRenderer(ff, presets.get("perception", width=24, height=18, spp=2))
    img = np.asarray(r.render(r.posed_vertices(w[1], np.zeros(6)), seed=1))
    assert img.shape[:2] == (18, 24) and np.isfinite(img).all() and img.max() > 0
