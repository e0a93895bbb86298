"""The denoiser on tiny real renders: 'off' gives the raw frame, OIDN lowers the error
against a high-spp reference without shifting the mean, the fixed sample seed removes
frame-to-frame noise, one thread is bit-identical, bad input names the field."""

import os
import subprocess
import sys

import numpy as np
import pytest

from render import denoise
from render.errors import AvstimError
from render.frames import FaceRenderer
from scenes import presets

W, H = 48, 36


def _renderer(face, **kw):
    r = FaceRenderer(face, presets.get("perception", width=W, height=H, **kw))
    r.set_vertices(r.posed_vertices(np.zeros(face.n_modes), np.zeros(6)))
    return r


@pytest.fixture(scope="module")
def reference(face):
    return _renderer(face, spp=256, denoise="off", sampler="stratified").render_current(seed=99)


def test_off_is_the_raw_path_traced_frame(face):
    off = _renderer(face, spp=4, denoise="off", sample_seed="frame")
    on = _renderer(face, spp=4, denoise="oidn", sample_seed="frame")
    a = off.render_current(seed=5)
    b = on.render_current(seed=5)
    assert off.denoise_summary["denoiser"] == "off"
    assert off.last_raw is a
    # the denoised renderer path traces the same frame (same seed), then filters it
    assert np.array_equal(on.last_raw, a)
    assert not np.array_equal(b, a)
    assert b.shape == a.shape == (H, W, 3) and b.dtype == np.float32


def test_oidn_lowers_error_and_keeps_the_mean(face, reference):
    r = _renderer(face, spp=4, sample_seed="frame")
    assert r.denoise == presets.get("perception")["denoise"] == "oidn"
    errs_raw, errs_dn = [], []
    for seed in (1, 2, 3):
        dn = r.render_current(seed=seed)
        errs_raw.append(np.sqrt(np.mean((r.last_raw - reference) ** 2)))
        errs_dn.append(np.sqrt(np.mean((dn - reference) ** 2)))
        assert abs(dn.mean() / reference.mean() - 1.0) < 0.02
    # measured at 48x36, 4 spp: RMSE about 0.4x the raw frame's
    assert np.mean(errs_dn) < 0.7 * np.mean(errs_raw)


def test_fixed_sample_seed_has_no_frame_to_frame_noise(face):
    fixed = _renderer(face, spp=4, denoise="off", sample_seed="fixed")
    per_frame = _renderer(face, spp=4, denoise="off", sample_seed="frame")
    assert presets.get("perception")["sample_seed"] == "fixed"
    assert np.array_equal(fixed.render_current(seed=1), fixed.render_current(seed=2))
    assert np.abs(per_frame.render_current(seed=1) - per_frame.render_current(seed=2)).max() > 1e-3


def test_summary_says_what_was_used(face):
    s = _renderer(face, spp=9, sampler="stratified").denoise_summary
    assert s["denoiser"] == "oidn" and s["library"] == "Intel Open Image Denoise"
    assert s["version"].count(".") == 2 and s["version"][0].isdigit()
    assert s["guides"] == ["albedo", "normal"] and s["spp"] == 9 and s["guide_spp"] == denoise.GUIDE_SPP
    assert s["sample_seed"].startswith("fixed")
    assert "threads" not in s  # the sidecar's own 'threads' has them; the inputs hash must not depend on them


def test_one_thread_denoised_frames_are_bit_identical():
    code = (
        "import numpy as np\n"
        "from scans.default_face import load_default_face\n"
        "from render.frames import FaceRenderer\n"
        "from scenes import presets\n"
        "f = load_default_face()\n"
        "r = FaceRenderer(f, presets.get('perception', width=48, height=36, spp=4, sample_seed='frame'))\n"
        "v = r.posed_vertices(np.zeros(f.n_modes))\n"
        "a = [r.render(v, seed=7) for _ in range(6)]\n"
        "raw = r.last_raw.copy()\n"
        "print(r._denoiser.threads, sum(int(not np.array_equal(x, a[0])) for x in a),"
        " int(np.array_equal(a[0], raw)))\n")
    env = dict(os.environ, AVSTIM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.returncode == 0, out.stderr
    threads, differing, same_as_raw = out.stdout.split()[-3:]
    assert threads == "1"
    assert differing == "0"
    assert same_as_raw == "0"  # it was denoised


def test_a_reused_filter_gives_what_a_new_one_gives():
    # the filter keeps its image buffers between calls (new contents, no commit): each call's result
    # must be that of a fresh filter on the same input, and must not change with the next call
    rng = np.random.default_rng(0)
    frames = [(rng.random((H, W, 3), dtype=np.float32) * 2, rng.random((H, W, 3), dtype=np.float32),
               rng.random((H, W, 3), dtype=np.float32) * 2 - 1) for _ in range(3)]
    d = denoise.make("oidn", threads=1, quality="fast")
    out = [d(*f) for f in frames]
    kept = [o.copy() for o in out]
    for f, o in zip(frames, out):
        assert np.array_equal(o, denoise.denoise(*f, threads=1, quality="fast"))
    assert all(np.array_equal(a, b) for a, b in zip(out, kept))  # not overwritten by later calls
    assert not np.array_equal(out[0], out[1])
    # another shape, then the first again
    small = frames[0][0][:20, :30], frames[0][1][:20, :30], frames[0][2][:20, :30]
    assert d(*small).shape == (20, 30, 3)
    assert np.array_equal(d(*frames[2]), out[2])
    d.close()


def test_bad_fields_name_the_field_and_the_fix():
    with pytest.raises(AvstimError, match=r"scene field 'denoise' is 'nlm'.*oidn, off"):
        presets.get("perception", denoise="nlm")
    with pytest.raises(AvstimError, match=r"scene field 'sample_seed' is 'random'.*'fixed'.*'frame'"):
        presets.get("perception", sample_seed="random")
    d = denoise.make("oidn")
    try:
        with pytest.raises(AvstimError, match=r"albedo image has shape \(4, 4, 3\); expected \(4, 5, 3\)"):
            d(np.zeros((4, 5, 3), np.float32), np.zeros((4, 4, 3), np.float32))
        with pytest.raises(AvstimError, match=r"colour image has shape \(4, 5\)"):
            d(np.zeros((4, 5), np.float32))
    finally:
        d.close()


def test_spec_without_the_fields_is_read_as_before():
    """Sidecars written before the fields existed hold raw, per-frame-seeded renders."""
    spec = presets.get("perception")
    del spec["denoise"], spec["sample_seed"]
    presets.validate(spec)
    assert presets.denoise_method(spec) == "off" and presets.sample_seed_mode(spec) == "frame"
