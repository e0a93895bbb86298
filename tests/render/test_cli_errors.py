"""Bad input to `avstim render` / `avstim demo`: one-line error naming the file, exit 2,
no partial output left behind."""

import numpy as np
import pytest

from render.cli import main


def _track(tmp_path, speech_wav, *, n_frames=None, nan=False, name="t.npz"):
    import soundfile as sf

    from estimation.pipeline import estimate_track

    x, sr = sf.read(speech_wav)
    tr = estimate_track(x, sr, fps=25.0, n_frames=n_frames)
    if nan:
        tr.face_pcs[3, 1] = np.nan
        p = tmp_path / name
        np.savez(p, fps=tr.fps, face_pcs=tr.face_pcs, head_pose=tr.head_pose, pca_mean=tr.pca_mean,
                 pca_basis=tr.pca_basis, marker_names=np.array(tr.marker_names))
        return p
    return tr.save(tmp_path / name)


def _run(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


CASES = [
    ("missing audio", lambda tp, wav: ["--audio", str(tp / "nope.wav")], r"nope\.wav"),
    ("non-audio file", lambda tp, wav: ["--audio", str((tp / "notes.wav").write_text("not audio") and tp / "notes.wav")],
     r"notes\.wav"),
    ("NaN track", lambda tp, wav: ["--audio", str(wav), "--track", str(_track(tp, wav, nan=True))], r"t\.npz.*NaN"),
    ("short track", lambda tp, wav: ["--audio", str(wav), "--track", str(_track(tp, wav, n_frames=10))],
     r"t\.npz.*10 frames"),
    ("zero spp", lambda tp, wav: ["--audio", str(wav), "--spp", "0"], r"spp"),
    ("unknown scene", lambda tp, wav: ["--audio", str(wav), "--scene", "disco"], r"disco.*perception"),
]


@pytest.mark.parametrize("name,args,match", CASES, ids=[c[0] for c in CASES])
def test_render_bad_input(tmp_path, capsys, speech_wav, name, args, match):
    import re

    out = tmp_path / "out"
    argv = args(tmp_path, speech_wav)
    if "--spp" not in argv:
        argv += ["--spp", "1"]
    rc, err = _run(capsys, ["render", *argv, "--size", "32x24", "--out", str(out)])
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("avstim: error:")
    assert re.search(match, err[0]), err[0]
    assert not out.exists() or list(out.iterdir()) == []


def test_demo_bad_audio(tmp_path, capsys):
    bad = tmp_path / "x.flac"
    bad.write_bytes(b"\0" * 100)
    out = tmp_path / "demo"
    rc, err = _run(capsys, ["demo", "--audio", str(bad), "--out", str(out), "--size", "32x24", "--spp", "1"])
    assert rc == 2 and len(err) == 1 and "x.flac" in err[0]
    assert not out.exists() or list(out.iterdir()) == []
