"""The demo head (MakeHuman, CC0, from the registry) through the same registration code."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scans.intake import load_scan
from scans.nicp import NonRigidICP
from scans.register import register
from scans.template import from_arrays
from tests.scans.conftest import write_ply


@pytest.fixture(scope="module")
def mh():
    from render.errors import AvstimError
    from scans import assets, makehuman
    from scans.default_face import LANDMARKS

    try:
        root = assets.makehuman_assets()
    except AvstimError as exc:
        pytest.skip(f"MakeHuman assets unavailable: {exc}")
    t = makehuman.load_template(root / "base.obj")
    local = {int(b): i for i, b in enumerate(t.base_index)}
    lm = {n: local[int(v["base_index"])] for n, v in json.loads(LANDMARKS.read_text())["markers"].items()}
    smile = sum(t.target_offsets(root / "faceunits" / f"mouthSmile{s}.target") for s in ("Left", "Right"))
    return t, lm, smile


def test_makehuman_head_registers_to_a_remeshed_scan(mh, tmp_path):
    import pymeshlab

    t, lm, smile = mh
    tpl = from_arrays(t.vertices, t.faces, lm, face_part=t.face_part)  # fit region: the landmarks' piece (skin)
    assert tpl.fit_mask.sum() < len(t.vertices)  # eyes / teeth / tongue are separate pieces, not fitted
    # the "person": a wider face, smiling, in another pose, scanned from the front, re-tessellated
    R = Rotation.from_euler("xyz", [5, -8, 2], degrees=True).as_matrix()
    truth = (t.vertices * [1.06, 0.97, 1.0] + smile) @ R.T + [4.0, -6.0, 10.0]
    skin = t.faces[t.face_part == 0]
    front = skin[(truth[skin][:, :, 2] > truth[:, 2].max() - 90).all(1)]
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=truth, face_matrix=front.astype(np.int32)))
    ms.meshing_remove_unreferenced_vertices()
    ms.meshing_isotropic_explicit_remeshing(iterations=3, targetlen=pymeshlab.PureValue(2.0))
    m = ms.current_mesh()
    scan = load_scan(write_ply(tmp_path / "mh.ply", m.vertex_matrix(), m.face_matrix()), max_hole_edges=0)
    rng = np.random.default_rng(0)
    pts = {n: truth[i] + rng.normal(0, 0.2, 3) for n, i in lm.items()}
    lms = {"points": pts, "in_scan": {n: True for n in pts}}
    rig = register(tpl, scan, lms, method="similarity")
    reg = register(tpl, scan, lms, nicp=NonRigidICP(stiffness=(20.0, 5.0, 2.0), max_dist_mm=(15, 6, 3), n_inner=4))
    d, _ = scan.tree().query(truth)
    seen = tpl.fit_mask & (d < 1.0)
    e = np.linalg.norm(reg.vertices[seen] - truth[seen], axis=1).mean()
    e_rig = np.linalg.norm(rig.vertices[seen] - truth[seen], axis=1).mean()
    assert e < 0.5 * e_rig, (e, e_rig)
    assert e < 3.0, e  # measured 2.2 mm (rigid baseline larger by > 2x)
