"""Farm jobs with a textured face model: textures resolve beside the face file (not the
worker's working directory) and take part in the face's hash."""

import copy

import numpy as np
import pytest

from render import backend
from render.errors import AvstimError
from render.farm import plan as farm_plan
from render.farm.spec import load_job
from render.farm.worker import _renderer


@pytest.fixture(scope="module")
def face():
    """The untextured MakeHuman face, given a texture of its own here."""
    from scans.default_face import load_face

    return load_face("makehuman")


def _textured_face(face, folder, rgb=(200, 120, 100)):
    folder.mkdir(parents=True, exist_ok=True)
    backend.mitsuba("rgb").Bitmap(np.ascontiguousarray(np.broadcast_to(np.asarray(rgb, np.uint8), (8, 8, 3)))) \
        .write(str(folder / "albedo.png"))
    f = copy.copy(face)
    v = face.vertices
    f.uv = np.stack([(v[:, 0] - v[:, 0].min()) / np.ptp(v[:, 0]), (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])], 1)
    f.texture = "albedo.png"
    return f.save(folder / "face.npz")


def test_textured_face_in_a_job(tmp_path, arctic, face, farm, monkeypatch):
    face_path = _textured_face(face, tmp_path / "j" / "faces")
    text = (farm.make_job(tmp_path / "j", arctic).read_text()
            .replace('[job]\n', '[job]\nface = "faces/face.npz"\n'))
    job = load_job(farm.make_job(tmp_path / "j", arctic, text=text))
    p1 = farm_plan.build(job)
    # the worker resolves the relative texture against the face's folder, from anywhere
    monkeypatch.chdir(tmp_path)
    r, _ = _renderer(str(p1.face_path), p1.face_sha256, p1.spec, 1)
    assert r.material_summary["textures"]["albedo"] == str(face_path.parent / "albedo.png")
    # the plan records the skin-map lookups the worker chose (an 8 x 8 map is magnified: bilinear)
    assert p1.materials["texture_filter"] == r.material_summary["texture_filter"]
    assert p1.materials["texture_filter"]["maps"] == {"albedo": "bilinear"}
    # a new texture is a new face: frames rendered with the old one are not reused
    _textured_face(face, tmp_path / "j" / "faces", rgb=(90, 60, 50))
    assert farm_plan.build(job).face_sha256 != p1.face_sha256
    (face_path.parent / "albedo.png").unlink()
    with pytest.raises(AvstimError, match=r"face\.npz: the face model's albedo texture .*albedo\.png is missing"):
        farm_plan.build(job)


def test_shipped_faces_by_name_in_a_job(tmp_path, arctic, farm):
    from scans.default_face import default_face_path, face_path

    plain = load_job(farm.make_job(tmp_path / "a", arctic))
    assert plain.face is None and farm_plan.build(plain).face_path == default_face_path()
    for name, want in (("lee-perry-smith", None), ("makehuman", face_path("makehuman"))):
        text = farm.make_job(tmp_path / name, arctic).read_text().replace('[job]\n', f'[job]\nface = "{name}"\n')
        job = load_job(farm.make_job(tmp_path / name, arctic, text=text))
        assert job.face == want
    mh = farm_plan.build(job)
    assert mh.face_path == face_path("makehuman") and mh.face_sha256 != farm_plan.build(plain).face_sha256
