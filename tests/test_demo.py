"""End to end: `avstim demo` at a tiny size -> a verified stimulus and a complete sidecar;
`avstim verify` fails on a broken copy."""

import json

import av
import numpy as np
import soundfile as sf

from render.cli import main


def test_demo_end_to_end(tmp_path, capsys, arctic):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--size", "64x48", "--spp", "2", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    video, sidecar = out / "demo.mp4", out / "demo.json"
    meta = json.loads(sidecar.read_text())
    x, sr = sf.read(arctic)
    assert meta["audio_samples"] == len(x) and meta["audio_sample_rate"] == sr
    assert meta["frame_count"] == round(25 * len(x) / sr) and len(x) / sr >= 2.0
    for key in ("inputs", "versions", "variant", "spp", "resolution", "fps", "outputs"):
        assert key in meta
    assert meta["resolution"] == [64, 48] and meta["spp"] == 2
    import hashlib

    for name, digest in meta["outputs"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest
    assert len([n for n in meta["outputs"] if n.endswith(".exr")]) == meta["frame_count"]
    with av.open(str(video)) as c:
        assert [s.type for s in c.streams] == ["video", "audio"]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == meta["frame_count"]
    # the face moves: frames differ beyond encoding noise somewhere in the sequence
    diffs = [np.abs(frames[i].astype(int) - frames[0]).mean() for i in range(1, len(frames))]
    assert max(diffs) > 1.0
    assert main(["verify", str(video)]) == 0
    capsys.readouterr()
    # a broken copy (one frame dropped, same sidecar) must fail verify
    broken = tmp_path / "broken.mp4"
    with av.open(str(video)) as src, av.open(str(broken), "w") as dst:
        vin, ain = src.streams.video[0], src.streams.audio[0]
        vout = dst.add_stream_from_template(vin)
        aout = dst.add_stream_from_template(ain)
        dropped = False
        for pkt in src.demux(vin, ain):
            if pkt.dts is None:
                continue
            if pkt.stream is vin and not dropped and pkt.is_keyframe is False:
                dropped = True  # drop one non-key packet: one frame fewer (decoding may smear)
                continue
            pkt.stream = vout if pkt.stream is vin else aout
            dst.mux(pkt)
    (tmp_path / "broken.json").write_text(sidecar.read_text())
    assert main(["verify", str(broken)]) == 1
    assert "frames" in capsys.readouterr().err
