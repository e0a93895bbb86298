import os
import stat

import pytest

from render import atomic


def test_atomic_write_replaces_and_keeps_umask_permissions(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("old")
    atomic.write_text(p, "new")
    assert p.read_text() == "new"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    assert [x.name for x in tmp_path.iterdir()] == ["a.txt"]


def test_failure_keeps_old_file_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.npz"
    p.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(p) as tmp:
            assert tmp.suffix == ".npz" and tmp.parent == tmp_path
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.npz"]


def test_check_output_file_refuses_a_path_below_a_dangling_link(tmp_path):
    import pytest

    from render.atomic import check_output_file
    from render.errors import AvstimError

    (tmp_path / "dl").symlink_to(tmp_path / "gone" / "sub")
    with pytest.raises(AvstimError, match=r"--json .*dl/x.json: .*dl is a symbolic link to a missing place"):
        check_output_file(tmp_path / "dl" / "x.json", "--json")
    (tmp_path / "gone" / "sub").mkdir(parents=True)  # once the target exists, it is a folder like any other
    assert check_output_file(tmp_path / "dl" / "x.json", "--json") == tmp_path / "dl" / "x.json"
