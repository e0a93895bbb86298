"""The job manifest is written with the mode of the job's other outputs (was mkstemp's 0600)."""

import os
import stat

import pytest

from render.farm.manifest import Manifest


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_manifest_mode_follows_the_umask_like_other_outputs(tmp_path, umask):
    from render.atomic import write_text

    old = os.umask(umask)
    try:
        m = Manifest(tmp_path / "manifest.jsonl")  # compacted on open: temp file + rename
        m.add({"kind": "stimulus", "id": "a", "path": "stimuli/a.mp4", "sha256": "0" * 64})
        m.close()
        Manifest(tmp_path / "manifest.jsonl").close()  # reopened: rewritten again
        write_text(tmp_path / "stimuli.csv", "id\na\n")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "manifest.jsonl").stat().st_mode)
    assert mode == 0o666 & ~umask == stat.S_IMODE((tmp_path / "stimuli.csv").stat().st_mode)
