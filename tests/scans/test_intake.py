"""Scan intake: bad scans fail loudly with the measured problem (table-driven)."""

import json
import logging

import numpy as np
import pytest

from render.errors import AvstimError
from scans.intake import check_landmarks_on_surface, detect_uv_origin, load_landmarks, load_scan
from tests.scans.conftest import face_like, write_ply


def _good(tmp_path):
    V, F = face_like()
    return write_ply(tmp_path / "good.ply", V, F), V


def _empty(tmp_path):
    p = tmp_path / "empty.ply"
    p.write_bytes(b"")
    return p


def _cloud(tmp_path):
    V, _ = face_like()
    return write_ply(tmp_path / "cloud.ply", V)


def _nan(tmp_path):
    V, F = face_like()
    V = V.copy()
    V[5] = np.nan
    p = tmp_path / "nan.obj"
    p.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in V) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in F))
    return p


def _cm(tmp_path):
    V, F = face_like()
    return write_ply(tmp_path / "cm.ply", V / 10.0, F)


def _missing(tmp_path):
    return tmp_path / "nope.ply"


@pytest.mark.parametrize("make, match", [
    (_empty, r"empty \(0 bytes\)"),
    (_cloud, r"point cloud \(\d+ vertices, no faces\)"),
    (_nan, r"1 of \d+ vertices have NaN"),
    (_cm, r"measures \d+\.\d mm across .*10x too small .*--units cm"),
    (_missing, r"not found"),
])
def test_bad_scans(tmp_path, make, match):
    with pytest.raises(AvstimError, match=match):
        load_scan(make(tmp_path))


def test_good_scan_cleaned_and_units(tmp_path):
    p, V = _good(tmp_path)
    s = load_scan(p)
    assert s.faces.shape[1] == 3 and len(s.vertices) == len(V)
    assert s.boundary.any() and not s.boundary.all()  # the cut rim
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1, atol=1e-6)
    s_cm = load_scan(_cm(tmp_path), units="cm")
    assert s_cm.diag_mm == pytest.approx(s.diag_mm, rel=1e-5)
    assert load_scan(_cm(tmp_path), units="auto").report["units_scale_to_mm"] == 10.0


def test_small_components_removed(tmp_path):
    V, F = face_like()
    # a floating speck: one extra triangle far away
    V2 = np.vstack([V, [[300, 0, 0], [301, 0, 0], [300, 1, 0]]])
    F2 = np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]])
    s = load_scan(write_ply(tmp_path / "speck.ply", V2, F2), check_units=False)
    assert s.report["small_component_faces_removed"] == 1
    assert s.vertices[:, 0].max() < 200


def _lm(tmp_path, pts, name="lm.json"):
    p = tmp_path / name
    p.write_text(json.dumps({"landmarks": {k: list(map(float, v)) for k, v in pts.items()}}))
    return p


@pytest.mark.parametrize("content, required, match", [
    ({"a": [0, 0, 1], "b": [1, 2, 3]}, ["a", "b", "c"], r"\['c'\] are missing"),
    ({"a": [0, 0], "b": [1, 2, 3]}, None, r"landmark 'a' is .*three finite numbers"),
    ("not json", None, r"not valid JSON"),
])
def test_bad_landmark_files(tmp_path, content, required, match):
    p = tmp_path / "bad.json"
    p.write_text(content if isinstance(content, str) else json.dumps({"landmarks": content}))
    with pytest.raises(AvstimError, match=match):
        load_landmarks(p, required=required)


def test_landmarks_off_surface(tmp_path, caplog):
    p, V = _good(tmp_path)
    s = load_scan(p)
    on = {f"m{i}": V[i] for i in range(0, len(V), max(1, len(V) // 10))}
    lm = load_landmarks(_lm(tmp_path, on))
    assert max(check_landmarks_on_surface(s, lm).values()) < 0.5
    one_off = dict(on, m0=V[0] * 1.3)
    with caplog.at_level(logging.WARNING, logger="scans.intake"):
        d = check_landmarks_on_surface(s, load_landmarks(_lm(tmp_path, one_off)))
    assert d["m0"] > 20 and "off the scan surface" in caplog.text and "m0" in caplog.text
    # all of them 10x too large: wrong units -> error naming the measured distance
    big = {k: 10 * v for k, v in on.items()}
    with pytest.raises(AvstimError, match=r"landmarks lie > 3.0 mm off the scan surface \(median \d+"):
        check_landmarks_on_surface(s, load_landmarks(_lm(tmp_path, big)))


def test_uv_origin_detection():
    # a smooth image, UVs of a grid mesh: only the right V convention gives smooth vertex colours
    H = W = 64
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([yy * 4, xx * 2, (yy * xx) % 255], -1).astype(np.uint8)
    n = 20
    u, v = np.meshgrid(np.linspace(0.05, 0.95, n), np.linspace(0.05, 0.45, n))
    uv_top = np.c_[u.ravel(), v.ravel()]
    idx = np.arange(n * n).reshape(n, n)
    F = np.concatenate([np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()]])
    # the mesh's neighbours are neighbours in (u, v_top); with the flipped v they'd be mirrored, still
    # neighbours — so scramble: vertex order along v reversed in 3D means nothing; use a non-mirror-symmetric
    # map: jump of colours is the same under a flip, unless the UV layout is not symmetric. Put the charts
    # in the top half only: flipped samples land in the bottom half where the image is noisy.
    rng = np.random.default_rng(0)
    img[H // 2:] = rng.integers(0, 255, (H - H // 2, W, 3))
    assert detect_uv_origin(F, uv_top, img)[0] == "top"
    assert detect_uv_origin(F, np.c_[uv_top[:, 0], 1 - uv_top[:, 1]], img)[0] == "bottom"
