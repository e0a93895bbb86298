"""Retargeting between marker layouts; face model build from registered postures; uv field."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from render.errors import AvstimError
from scans.facemodel import FaceModel
from scans.fit import REG_FORMAT, build_from_registered
from scans.retarget import face_size, retarget_offsets


def _layout(rng, M=8):
    return rng.normal(size=(M, 3)) * [40, 50, 20]


def test_retarget_rotates_and_scales_offsets():
    rng = np.random.default_rng(0)
    src = _layout(rng)
    R = Rotation.from_euler("y", 25, degrees=True).as_matrix()
    dst = 0.8 * src @ R.T + [5, 0, 0]
    off = rng.normal(size=(4, len(src), 3))
    names = [f"m{i}" for i in range(len(src))]
    out = retarget_offsets(off, src, names, dst, names)
    assert face_size(dst) / face_size(src) == pytest.approx(0.8)
    assert np.allclose(out, 0.8 * off @ R.T)
    # a destination layout with other names (mapped) and one marker the source lacks
    dnames = [f"d{i}" for i in range(len(src))] + ["extra"]
    dst2 = np.vstack([dst, dst[0] + [0.5, 0, 0]])
    out2 = retarget_offsets(off, src, names, dst2, dnames, name_map={f"d{i}": f"m{i}" for i in range(len(src))})
    assert np.allclose(out2[:, :-1], out)
    assert np.allclose(out2[:, -1], out[:, 0], atol=0.05 * np.abs(out).max())  # nearest source marker
    with pytest.raises(AvstimError, match="share 0 marker names"):
        retarget_offsets(off, src, names, dst, dnames[:-1])


def _registered(tmp_path, P=5, N=300):
    rng = np.random.default_rng(3)
    V0 = rng.normal(size=(N, 3)) * 30
    F = np.array([[i, i + 1, i + 2] for i in range(N - 2)])
    basis = rng.normal(size=(2, N, 3))
    W = rng.normal(size=(P - 1, 2)) * 2
    V = np.concatenate([V0[None], V0[None] + np.tensordot(W, basis, axes=1)])
    p = tmp_path / "reg.npz"
    np.savez(p, format=np.array(REG_FORMAT), postures=np.array(["neutral"] + [f"p{i}" for i in range(P - 1)]),
             vertices=V.astype(np.float32), faces=F, face_part=np.zeros(len(F), np.int8),
             part_names=np.array(["skin", "eyes", "teeth", "mouth"]), landmark_names=np.array([f"m{i}" for i in range(10)]),
             landmark_vertex=np.arange(0, 300, 30), uv=rng.uniform(size=(N, 2)).astype(np.float32),
             provenance=np.array(json.dumps({"test": True})))
    return p, V


def test_build_from_registered_roundtrip(tmp_path):
    p, V = _registered(tmp_path)
    face = build_from_registered(p)
    assert face.n_modes == 2  # two true modes explain the postures
    for i in range(1, len(V)):  # every posture is reproduced by its marker offsets
        off = V[i, face.marker_vertex] - V[0, face.marker_vertex]
        rec = face.deform(face.weights_from_marker_offsets(off[None])[0])
        assert np.abs(rec - V[i]).max() < 0.05
    out = face.save(tmp_path / "face.npz")
    back = FaceModel.load(out)
    assert back.uv is not None and np.allclose(back.uv, face.uv, atol=1e-6)


def test_build_registered_errors(tmp_path):
    with pytest.raises(AvstimError, match="registered postures file not found"):
        build_from_registered(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, format=np.array("other"))
    with pytest.raises(AvstimError, match="field 'format'"):
        build_from_registered(bad)


def test_facemodel_uv_shape_checked():
    V = np.zeros((4, 3))
    V[1, 0] = V[2, 1] = V[3, 2] = 1
    kw = dict(vertices=V, faces=[[0, 1, 2]], face_part=[0], part_names=["skin"], modes=np.zeros((1, 4, 3)),
              marker_vertex=[0], marker_names=["a"], marker_map=np.zeros((1, 3)), marker_map_bias=[0.0],
              weight_limit=[1.0])
    FaceModel(**kw)  # no uv: old files load
    with pytest.raises(AvstimError, match="field 'uv' has shape"):
        FaceModel(**kw, uv=np.zeros((3, 2)))


def test_place_markers_glues_the_layout_onto_the_face():
    """A layout that is a turned, scaled copy of points of the face lands exactly on them."""
    from scans.retarget import SPEAKER_TO_LANDMARKS, place_markers

    rng = np.random.default_rng(3)
    V = rng.normal(0, 40, (300, 3))
    F = np.arange(300).reshape(100, 3)
    names = list(SPEAKER_TO_LANDMARKS) + ["extra_a", "extra_b"]
    at = rng.choice(300, len(names), replace=False)
    R = Rotation.from_euler("xyz", [20, -10, 5], degrees=True).as_matrix()
    layout = (V[at] - [1.0, 2.0, 3.0]) @ R / 1.3  # the face's points in another pose and size
    landmarks = {SPEAKER_TO_LANDMARKS[n]: V[i] for n, i in zip(names, at) if n in SPEAKER_TO_LANDMARKS}
    mv, d = place_markers(V, F, landmarks, names, layout)
    assert [mv[n] for n in names] == at.tolist() and np.allclose(d, 0, atol=1e-6)
    with pytest.raises(AvstimError, match=r"3 of the marker layout's names map to the face's landmarks"):
        place_markers(V, F, dict(list(landmarks.items())[:3]), names, layout)
