"""``avstim scans`` subcommands: bad input -> one line, exit 2."""

import json

import pytest

from render.cli import main
from tests.scans.conftest import face_like, write_ply


def _tpl(tmp_path):
    V, F = face_like(subdiv=3)
    obj = tmp_path / "t.obj"
    obj.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in V) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in F))
    lm = tmp_path / "t.json"
    lm.write_text(json.dumps({"landmarks": {f"m{i}": i * 7 for i in range(6)}}))
    return obj, lm


@pytest.mark.parametrize("setup, match", [
    (lambda d: [], "scan folder not found"),
    (lambda d: [d.mkdir(), write_ply(d / "jawOpen.ply", *face_like(subdiv=2))], "no neutral.ply"),
])
def test_evaluate_bad_folder(tmp_path, capsys, setup, match):
    obj, lm = _tpl(tmp_path)
    d = tmp_path / "subj"
    setup(d)
    rc = main(["scans", "evaluate", "--scans", str(d), "--template", str(obj), "--template-landmarks", str(lm),
               "--json", str(tmp_path / "o.json")])
    err = capsys.readouterr().err
    assert rc == 2 and match in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.json").exists()


def test_template_landmark_index_out_of_range(tmp_path, capsys):
    obj, lm = _tpl(tmp_path)
    lm.write_text(json.dumps({"landmarks": {"a": 0, "b": 1, "c": 2, "d": 10 ** 6}}))
    d = tmp_path / "subj"
    d.mkdir()
    write_ply(d / "neutral.ply", *face_like())
    rc = main(["scans", "fit", "--scans", str(d), "--template", str(obj), "--template-landmarks", str(lm),
               "--out", str(tmp_path / "r.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "landmark 'd' = 1000000 is not a vertex index" in err


def test_build_registered_needs_out(tmp_path, capsys):
    rc = main(["scans", "build", "--registered", str(tmp_path / "x.npz")])
    assert rc == 2 and "--out" in capsys.readouterr().err
