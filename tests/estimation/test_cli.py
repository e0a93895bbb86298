import argparse

import numpy as np
import pytest

from estimation.cli import register
from estimation.models import MODELS_DIR
from estimation.track import FaceTrack
from render.errors import AvstimError


def _parser():
    p = argparse.ArgumentParser(prog="avstim")
    register(p.add_subparsers(dest="command"))
    return p


def test_parser_structure():
    p = _parser()
    a = p.parse_args(["estimate", "run", "--audio", "x.wav", "--out", "t.npz", "--fps", "30"])
    assert a.fps == 30 and callable(a.func)
    a = p.parse_args(["estimate", "train", "--data", "d", "--out", "o"])
    assert a.func.__name__ == "cmd_train"
    with pytest.raises(SystemExit):
        p.parse_args(["estimate", "run", "--audio", "x", "--out", "y", "--face-method", "bogus"])


def test_train_bad_data_dir(tmp_path):
    a = _parser().parse_args(["estimate", "train", "--data", str(tmp_path / "none"), "--out", str(tmp_path)])
    with pytest.raises(AvstimError, match="not a folder"):
        a.func(a)
    a = _parser().parse_args(["estimate", "train", "--data", str(tmp_path), "--out", str(tmp_path)])
    with pytest.raises(AvstimError, match="manifest"):
        a.func(a)


@pytest.mark.skipif(not (MODELS_DIR / "face_pca.npz").is_file(), reason="shipped models missing")
def test_run_writes_track(tmp_path):
    import soundfile as sf

    t = np.arange(16000) / 16000
    sf.write(tmp_path / "a.wav", 0.3 * np.sin(2 * np.pi * 140 * t), 16000)
    a = _parser().parse_args(["estimate", "run", "--audio", str(tmp_path / "a.wav"), "--out", str(tmp_path / "t.npz")])
    assert a.func(a) == 0
    tr = FaceTrack.load(tmp_path / "t.npz")
    assert tr.n_frames == 25
    assert not list(tmp_path.glob(".tmp-*"))
