"""Real PyAV/ffmpeg streams: the writer's output passes verify; broken files fail it."""

import fractions

import av
import numpy as np
import pytest

from render.video import StimulusWriter, verify

FPS, SR, W, H = 25, 16000, 64, 48


def _frames(n):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _audio(n_frames):
    t = np.arange(int(n_frames * SR / FPS)) / SR
    return 0.3 * np.sin(2 * np.pi * 220 * t)


def _write(path, frames, audio):
    w = StimulusWriter(path, width=W, height=H, fps=FPS, audio=audio, sample_rate=SR)
    for f in frames:
        w.add_frame(f)
    return w.finish()


def _raw(path, frames, audio, *, tag=True, audio_offset=0):
    """Encode without the writer (for deliberately broken files)."""
    out = av.open(str(path), "w")
    vs = out.add_stream("libx264", rate=FPS)
    vs.width, vs.height, vs.pix_fmt = W, H, "yuv420p"
    if tag:
        cc = vs.codec_context
        cc.color_primaries, cc.color_trc, cc.colorspace = 1, 13, 1
    a = out.add_stream("flac", rate=SR)
    a.layout = "mono"
    for i, f in enumerate(frames):
        fr = av.VideoFrame.from_ndarray(f, format="rgb24")
        fr.pts = i
        for p in vs.encode(fr):
            out.mux(p)
    for p in vs.encode():
        out.mux(p)
    pcm = (np.concatenate([np.zeros(audio_offset), audio]) * 32767).astype(np.int16)
    af = av.AudioFrame.from_ndarray(pcm[None], format="s16", layout="mono")
    af.sample_rate, af.pts, af.time_base = SR, 0, fractions.Fraction(1, SR)
    for p in a.encode(af):
        out.mux(p)
    for p in a.encode():
        out.mux(p)
    out.close()
    return path


@pytest.mark.parametrize("n", [30, 150])
def test_writer_output_verifies(tmp_path, n):
    p = _write(tmp_path / "ok.mp4", _frames(n), _audio(n))
    problems, facts = verify(p, audio_samples=len(_audio(n)), sample_rate=SR, fps=FPS)
    assert problems == []
    assert facts["frames"] == n and facts["audio_samples"] == len(_audio(n))
    assert facts["color_primaries"] == 1 and facts["colorspace"] == 1 and facts["color_trc"] == 13
    assert not list(tmp_path.glob(".tmp-*"))


def test_dropped_frame_fails(tmp_path):
    n = 30
    p = _raw(tmp_path / "drop.mp4", _frames(n - 1), _audio(n))
    problems, _ = verify(p, audio_samples=len(_audio(n)), sample_rate=SR)
    assert any("frames" in m for m in problems)


def test_audio_shifted_by_one_frame_fails(tmp_path):
    n = 30
    p = _raw(tmp_path / "shift.mp4", _frames(n), _audio(n), audio_offset=SR // FPS)
    problems, _ = verify(p, audio_samples=len(_audio(n)), sample_rate=SR)
    assert any("audio has" in m for m in problems)


def test_untagged_h264_fails(tmp_path):
    n = 10
    p = _raw(tmp_path / "untagged.mp4", _frames(n), _audio(n), tag=False)
    problems, _ = verify(p, audio_samples=len(_audio(n)), sample_rate=SR)
    assert any("colour tags" in m for m in problems)


def test_not_a_video(tmp_path):
    p = tmp_path / "x.mp4"
    p.write_text("hello")
    problems, _ = verify(p)
    assert problems and "cannot be opened" in problems[0]


def test_abort_leaves_nothing(tmp_path):
    w = StimulusWriter(tmp_path / "a.mp4", width=W, height=H, fps=FPS, audio=_audio(1), sample_rate=SR)
    w.add_frame(_frames(1)[0])
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_odd_size_rejected(tmp_path):
    from render.errors import AvstimError

    with pytest.raises(AvstimError, match="must be even"):
        StimulusWriter(tmp_path / "a.mp4", width=63, height=48, fps=FPS, audio=_audio(1), sample_rate=SR)


# ---------------------------------------------------------------- presets: archive, playback, prores
def _frames_bits(n, bits):
    rng = np.random.default_rng(bits)
    dtype = np.uint8 if bits == 8 else np.uint16
    return [rng.integers(0, 1 << bits, (H, W, 3)).astype(dtype) for _ in range(n)]


def _write_preset(path, frames, audio, preset, bits):
    w = StimulusWriter(path, width=W, height=H, fps=FPS, audio=audio, sample_rate=SR, preset=preset, bits=bits)
    for f in frames:
        w.add_frame(f)
    w.finish()
    return w


SUFFIX = {"archive": "mkv", "playback": "mp4", "prores": "mov"}
CODECS = {"archive": ("ffv1", "flac"), "playback": ("h264", "flac"), "prores": ("prores", "pcm_s16le")}


@pytest.mark.parametrize("preset", ["archive", "playback", "prores"])
@pytest.mark.parametrize("bits", [8, 10, 16])
def test_every_preset_verifies(tmp_path, preset, bits):
    n = 20
    frames = _frames_bits(n, bits)
    p = tmp_path / f"s.{SUFFIX[preset]}"
    w = _write_preset(p, frames, _audio(n), preset, bits)
    problems, facts = verify(p, audio_samples=len(_audio(n)), sample_rate=SR, fps=FPS,
                             reference=frames if preset == "archive" else None)
    assert problems == [], problems
    assert (facts["vcodec"], facts["acodec"]) == CODECS[preset]
    assert facts["frames"] == n and facts["audio_samples"] == len(_audio(n))
    assert facts["color_primaries"] == 1 and facts["color_trc"] == 13
    if preset == "archive":
        assert facts["bit_exact"] is True and facts["colorspace"] == 0  # RGB planes
        # the sidecar's per-frame digests work as the reference too
        assert verify(p, audio_samples=len(_audio(n)), sample_rate=SR, reference=w.frame_sha256)[0] == []
    if preset == "prores":
        with av.open(str(p)) as c:
            assert c.streams.video[0].codec_context.profile == "4444"


def test_archive_not_bit_exact_fails(tmp_path):
    n = 10
    frames = _frames_bits(n, 8)
    p = tmp_path / "a.mkv"
    _write_preset(p, frames, _audio(n), "archive", 8)
    changed = [f.copy() for f in frames]
    changed[4][3, 5, 1] ^= 1  # one code value in one pixel
    problems, facts = verify(p, audio_samples=len(_audio(n)), sample_rate=SR, reference=changed)
    assert any("archive frame 4 differs" in m for m in problems) and facts["bit_exact"] is False
    problems, _ = verify(p, audio_samples=len(_audio(n)), sample_rate=SR)
    assert any("no reference frames" in m for m in problems)


@pytest.mark.parametrize("preset", ["archive", "playback", "prores"])
def test_every_preset_dropped_frame_and_shifted_audio_fail(tmp_path, preset):
    n = 20
    frames = _frames_bits(n, 8)
    audio = _audio(n)
    p = tmp_path / f"drop.{SUFFIX[preset]}"
    _write_preset(p, frames[:-1], audio, preset, 8)
    problems, _ = verify(p, audio_samples=len(audio), sample_rate=SR, reference=frames if preset == "archive" else None)
    assert any(f"video has {n - 1} frames" in m for m in problems), problems
    p = tmp_path / f"shift.{SUFFIX[preset]}"
    shifted = np.concatenate([np.zeros(SR // FPS), audio])  # audio late by one frame
    _write_preset(p, frames, shifted, preset, 8)
    problems, _ = verify(p, audio_samples=len(audio), sample_rate=SR, reference=frames if preset == "archive" else None)
    assert any("audio has" in m and "+1.00 frames" in m for m in problems), problems


def test_wrong_frame_dtype_rejected(tmp_path):
    from render.errors import AvstimError

    w = StimulusWriter(tmp_path / "a.mkv", width=W, height=H, fps=FPS, audio=_audio(1), sample_rate=SR,
                       preset="archive", bits=16)
    with pytest.raises(AvstimError, match="expected uint16"):
        w.add_frame(_frames(1)[0])
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_unknown_preset(tmp_path):
    from render.errors import AvstimError

    with pytest.raises(AvstimError, match="'webm' is not known; valid: archive, playback, prores"):
        StimulusWriter(tmp_path / "a.webm", width=W, height=H, fps=FPS, audio=_audio(1), sample_rate=SR,
                       preset="webm")


@pytest.mark.parametrize("preset", ["playback", "prores"])
def test_a_16_bit_source_is_muxed_sample_exact(tmp_path, preset):
    import soundfile as sf

    from estimation.audio import load_audio

    n = 10
    pcm = np.random.default_rng(5).integers(-32768, 32768, int(n * SR / FPS)).astype(np.int16)
    pcm[:2] = (-32768, 32767)  # both rails
    sf.write(tmp_path / "a.wav", pcm, SR, subtype="PCM_16")
    audio, _ = load_audio(tmp_path / "a.wav")
    p = _write_preset(tmp_path / f"s.{SUFFIX[preset]}", _frames(n), audio, preset, 8)
    with av.open(str(p.path)) as c:
        got = np.concatenate([f.to_ndarray().ravel() for f in c.decode(audio=0)])
    assert got.dtype == np.int16 and np.array_equal(got[:len(pcm)], pcm)


def test_over_range_audio_is_clipped_with_a_warning(tmp_path, caplog):
    n = 5
    a = _audio(n) * 5.0  # peaks 1.5
    with caplog.at_level("WARNING"):
        _write(tmp_path / "loud.mp4", _frames(n), a)
    assert any("outside [-1, 1)" in r.getMessage() and "clipped" in r.getMessage() for r in caplog.records)
