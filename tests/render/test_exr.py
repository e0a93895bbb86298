"""EXR storage (issue 19, item 5): compressed by default and lossless, every compression reads
back bit for bit, half floats on request (lossy, within half precision) with the video made from
the same half-rounded frames; bad options are one-line errors.  Real renders, real files."""

import json

import numpy as np
import pytest

from render.errors import AvstimError
from render.exr import DEFAULT_COMPRESSION, EXR_COMPRESSION, as_stored, read_exr, write_exr


@pytest.fixture(scope="module")
def frame(face):
    """A real frame: the default face in the perception scene, 64x48, 4 spp, denoised."""
    from render.frames import FaceRenderer
    from scenes import presets

    r = FaceRenderer(face, presets.get("perception", width=64, height=48, spp=4))
    img = r.render(r.posed_vertices(np.zeros(face.n_modes), np.zeros(6)), seed=1)
    assert img.shape == (48, 64, 3) and img.dtype == np.float32 and np.isfinite(img).all()
    return img


def _write(path, img, **kw):
    return write_exr(path, img, frame=3, fps=25.0, inputs_sha256="ab" * 32, **kw)


def _compression(path) -> str:
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return str(f.header()["compression"]).rsplit(".", 1)[-1]


def test_default_is_compressed_lossless_and_smaller(tmp_path, frame):
    p = _write(tmp_path / "default.exr", frame)
    raw = _write(tmp_path / "none.exr", frame, compression="none")
    assert DEFAULT_COMPRESSION == "zip" and _compression(p) == "ZIP_COMPRESSION"
    back, header = read_exr(p)
    assert back.dtype == np.float32 and np.array_equal(back, frame)  # lossless, bit for bit
    assert header["avstim_inputs_sha256"] == "ab" * 32 and header["framenumber"] == 3
    assert p.stat().st_size < raw.stat().st_size


@pytest.mark.parametrize("compression", list(EXR_COMPRESSION))
def test_every_compression_reads_back_identical(tmp_path, frame, compression):
    p = _write(tmp_path / f"{compression}.exr", frame, compression=compression)
    assert _compression(p) == EXR_COMPRESSION[compression]
    assert np.array_equal(read_exr(p)[0], frame)


@pytest.mark.parametrize("compression", ["zip", "piz"])
def test_half_is_at_least_2x_smaller_and_within_half_precision(tmp_path, frame, compression):
    raw = _write(tmp_path / "none.exr", frame, compression="none")
    p = _write(tmp_path / "half.exr", frame, compression=compression, half=True)
    assert 2 * p.stat().st_size <= raw.stat().st_size  # measured at 64x48: zip 3.0x, piz 2.7x
    back = read_exr(p)[0]
    assert back.dtype == np.float32
    assert np.array_equal(back, as_stored(frame, half=True))  # exactly what the video is made from
    # round to nearest half: relative error <= 2**-11 (normal halves), absolute 2**-25 (subnormal)
    assert np.all(np.abs(back - frame) <= 2.0 ** -11 * np.abs(frame) + 2.0 ** -25)
    assert not np.array_equal(back, frame)  # it is lossy, and says so


BAD = [
    ("unknown compression", dict(compression="lzma"), r"EXR compression 'lzma' is not known; use one of none, zip"),
    ("lossy compression", dict(compression="dwaa"), r"'dwaa' is not known.*all lossless"),
    ("half not a bool", dict(half="yes"), r"half-float 'yes' is not true or false"),
]


@pytest.mark.parametrize("name,kw,match", BAD, ids=[b[0] for b in BAD])
def test_bad_exr_options(tmp_path, frame, name, kw, match):
    from render.frameout import ExrSink

    with pytest.raises(AvstimError, match=match):
        _write(tmp_path / "x.exr", frame, **kw)
    with pytest.raises(AvstimError, match=match):
        ExrSink(tmp_path, fps=25.0, inputs_sha256="x", **kw)
    assert list(tmp_path.iterdir()) == []


def test_render_exr_half_archive_is_bit_exact_to_its_half_frames(tmp_path, capsys, speech_wav, track_file):
    """``avstim render`` (half floats by default): half-float frames, and an archive video bit-exact to the display
    frames ``avstim verify`` re-derives from them (the video is made from the half-rounded image)."""
    import OpenEXR

    from render.cli import main

    out = tmp_path / "out"
    assert main(["render", "--audio", str(speech_wav), "--track", str(track_file), "--size", "32x24", "--spp", "1",
                 "--out", str(out), "--quiet", "--preset", "archive", "--bits", "16",
                 "--exr-compression", "piz"]) == 0
    side = json.loads((out / "speech.json").read_text())
    assert side["inputs"]["exr_half"] is True
    exr = out / "speech_exr" / "000004.exr"
    with OpenEXR.File(str(exr)) as f:
        assert f.channels()["RGB"].pixels.dtype == np.float16
    assert _compression(exr) == "PIZ_COMPRESSION"
    capsys.readouterr()
    assert main(["verify", str(out / "speech.mkv")]) == 0
    assert "bit-exact to the display frames re-derived from 30 EXR frames" in capsys.readouterr().out


def test_exr_options_with_no_exr_are_refused(tmp_path, capsys, speech_wav, track_file):
    from render.cli import main

    assert main(["render", "--audio", str(speech_wav), "--track", str(track_file), "--out", str(tmp_path / "o"),
                 "--no-exr", "--exr-float32"]) == 2
    assert "--exr-compression / --exr-float32 set how the EXR frames are stored; leave them out with --no-exr" in \
        capsys.readouterr().err
    assert not (tmp_path / "o").exists()
