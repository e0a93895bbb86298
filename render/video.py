"""Stimulus video: encode display frames + mux the audio (PyAV), and verify a stimulus.

Timing contract: frame ``i`` is presented at ``i / fps``; audio sample 0 is at time 0;
the frames cover the whole audio (``n_frames == round(fps * audio_duration)``).
Colour: BT.709 matrix and primaries are always tagged, the transfer tag matches the
display encoding (sRGB -> IEC 61966-2-1), limited ("tv") range for H.264.
"""

from __future__ import annotations

import fractions
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)

# ffmpeg enum values (libavutil/pixfmt.h)
PRI_BT709, TRC_BT709, TRC_SRGB, SPC_BT709, RANGE_MPEG = 1, 1, 13, 1, 1
TRC_FOR_DISPLAY = {"srgb": TRC_SRGB, "bt709": TRC_BT709}
LOSSLESS_AUDIO = {"flac", "pcm_s16le", "pcm_s24le", "pcm_s32le", "pcm_f32le", "alac"}


@dataclass
class VideoPreset:
    name: str
    container: str
    vcodec: str
    pix_fmt: str
    vopts: dict
    acodec: str


PRESETS = {
    # H.264 yuv420p, BT.709 tags, constant frame rate; lossless FLAC audio (exact duration).
    "playback": VideoPreset("playback", "mp4", "libx264", "yuv420p",
                            {"crf": "16", "preset": "medium", "x264-params": "force-cfr=1"}, "flac"),
}


class StimulusWriter:
    """Streamed encoder: ``add_frame`` per frame (the audio up to that frame's end is muxed
    alongside, so the streams stay interleaved), then ``finish()``; writes to a temp file
    beside ``path`` and renames it into place only when complete.

    audio : (n,) float in [-1, 1], mono, starting at time 0.
    """

    def __init__(self, path: Path, *, width: int, height: int, fps: float, audio: np.ndarray,
                 sample_rate: int, preset: str = "playback", display: str = "srgb"):
        import av

        if preset not in PRESETS:
            raise AvstimError(f"video preset {preset!r} is not known; valid: {', '.join(PRESETS)}")
        if width % 2 or height % 2:
            raise AvstimError(f"video size {width}x{height}: width and height must be even for yuv420p")
        self.path = Path(path)
        self.p = PRESETS[preset]
        self.fps = fractions.Fraction(fps).limit_denominator(1001)
        fd, self.tmp = tempfile.mkstemp(prefix=".tmp-", suffix="." + self.p.container, dir=self.path.parent)
        os.close(fd)
        self.out = av.open(self.tmp, "w", format=self.p.container)
        vs = self.out.add_stream(self.p.vcodec, rate=self.fps)
        vs.width, vs.height, vs.pix_fmt = width, height, self.p.pix_fmt
        # keep our own copy: the muxer may change the stream's time base once the header is written
        self.tb = 1 / self.fps
        vs.time_base = self.tb
        cc = vs.codec_context
        cc.color_primaries, cc.color_trc, cc.colorspace, cc.color_range = (
            PRI_BT709, TRC_FOR_DISPLAY[display], SPC_BT709, RANGE_MPEG)
        vs.options = dict(self.p.vopts)
        self.vs = vs
        self.as_ = self.out.add_stream(self.p.acodec, rate=int(sample_rate))
        self.as_.layout = "mono"
        self.sample_rate = int(sample_rate)
        self.pcm = np.clip(np.round(np.asarray(audio, dtype=np.float64) * 32767.0), -32768, 32767).astype(np.int16)
        self.audio_done = 0
        self.n = 0

    def _mux_audio(self, until: int) -> None:
        import av

        until = min(until, len(self.pcm))
        step = 4096
        while self.audio_done < until:
            end = min(self.audio_done + step, until)
            af = av.AudioFrame.from_ndarray(self.pcm[None, self.audio_done:end], format="s16", layout="mono")
            af.sample_rate = self.sample_rate
            af.pts = self.audio_done
            af.time_base = fractions.Fraction(1, self.sample_rate)
            for pkt in self.as_.encode(af):
                self.out.mux(pkt)
            self.audio_done = end

    def add_frame(self, rgb8: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb8), format="rgb24")
        frame = frame.reformat(format=self.p.pix_fmt, src_colorspace="ITU709", dst_colorspace="ITU709",
                               src_color_range="JPEG", dst_color_range="MPEG")
        frame.pts = self.n
        frame.time_base = self.tb
        for pkt in self.vs.encode(frame):
            self.out.mux(pkt)
        self.n += 1
        self._mux_audio(int(round(self.n * self.sample_rate / self.fps)))

    def finish(self) -> Path:
        """Flush both encoders (all remaining audio), close and rename into place."""
        for pkt in self.vs.encode():
            self.out.mux(pkt)
        self._mux_audio(len(self.pcm))
        for pkt in self.as_.encode():
            self.out.mux(pkt)
        self.out.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self.out.close()
        except Exception:  # noqa: BLE001 - closing a half-written file may fail; it is removed anyway
            pass
        Path(self.tmp).unlink(missing_ok=True)


def verify(path: Path, *, audio_samples: int | None = None, sample_rate: int | None = None,
           fps: float | None = None) -> tuple[list[str], dict]:
    """Decode a stimulus and check the timing/colour contract. Returns (problems, facts)."""
    import av

    path = Path(path)
    problems: list[str] = []
    try:
        c = av.open(str(path))
    except Exception as exc:  # noqa: BLE001
        return [f"{path}: cannot be opened as a media file ({exc.__class__.__name__})"], {}
    with c:
        vids = [s for s in c.streams if s.type == "video"]
        auds = [s for s in c.streams if s.type == "audio"]
        facts = {"video_streams": len(vids), "audio_streams": len(auds)}
        if len(vids) != 1 or len(auds) != 1 or len(c.streams) != 2:
            problems.append(f"expected exactly 1 video and 1 audio stream, found {len(vids)} video, "
                            f"{len(auds)} audio, {len(c.streams)} in all")
            return problems, facts
        vs, as_ = vids[0], auds[0]
        rate = fps or float(vs.average_rate)
        cc = vs.codec_context
        facts.update(fps=rate, vcodec=cc.name, acodec=as_.codec_context.name,
                     color_primaries=cc.color_primaries, color_trc=cc.color_trc, colorspace=cc.colorspace)
        if cc.color_primaries != PRI_BT709 or cc.colorspace != SPC_BT709 or cc.color_trc not in (TRC_BT709, TRC_SRGB):
            problems.append(f"colour tags are primaries={cc.color_primaries}, matrix={cc.colorspace}, "
                            f"transfer={cc.color_trc}; expected BT.709 primaries and matrix (1) and a "
                            "BT.709 (1) or sRGB (13) transfer tag")
        times = [float(f.pts * f.time_base) for f in c.decode(vs)]
    with av.open(str(path)) as c2:
        a_first, n_samples, sr = None, 0, None
        for f in c2.decode(audio=0):
            if a_first is None:
                a_first = float(f.pts * f.time_base) if f.pts is not None else 0.0
            n_samples += f.samples
            sr = f.sample_rate
    n = len(times)
    facts.update(frames=n, audio_samples=n_samples, sample_rate=sr,
                 video_start_s=times[0] if times else None, audio_start_s=a_first)
    if n == 0:
        problems.append("no video frames decoded")
        return problems, facts
    if abs(times[0]) > 1e-6:
        problems.append(f"first video frame is at {times[0]:.6f} s; expected 0")
    if a_first is None or abs(a_first) > 1e-6:
        problems.append(f"audio starts at {a_first} s; expected 0")
    d = np.diff(times)
    if n > 1 and np.abs(d - 1.0 / rate).max() > 0.5e-3:
        bad = int(np.argmax(np.abs(d - 1.0 / rate)))
        problems.append(f"frame timestamps are not constant 1/{rate:g} s: frame {bad + 1} follows after {d[bad]:.6f} s")
    if sample_rate and sr != sample_rate:
        problems.append(f"audio sample rate is {sr}; expected {sample_rate}")
    lossless = as_.codec_context.name in LOSSLESS_AUDIO
    if audio_samples is not None:
        tol = 0 if lossless else int(round((sr or 1) / rate))
        if abs(n_samples - audio_samples) > tol:
            problems.append(f"audio has {n_samples} samples; the source has {audio_samples} "
                            f"(allowed difference {tol})")
    if sr:
        expect = int(round(rate * (audio_samples if audio_samples is not None else n_samples) / sr))
        if n != expect:
            problems.append(f"video has {n} frames; round(fps x audio duration) = {expect}")
    return problems, facts
