"""Display profiles through colour-science, bit depths, clipping, and the EXR header."""

import json

import numpy as np
import pytest

from render.errors import AvstimError
from render.exr import read_exr, write_exr
from render.output import display_profile, to_display

RNG = np.random.default_rng(1)
X = RNG.random((6, 8, 3)) * 1.2  # white-relative linear RGB, some pixels above white


def _decode(prof, v):
    """The display's EOTF (code value -> cd/m2), forward direction, from colour-science."""
    import colour

    if prof.name == "srgb":
        return colour.cctf_decoding(v, function="sRGB")
    if prof.name == "bt1886":
        return colour.models.eotf_BT1886(v, L_B=prof.L_B, L_W=prof.L_W)
    if prof.name == "gamma":
        g = prof.gamma
        return g["a"] + (g["b"] + g["k"] * v) ** g["gamma"]
    return prof._lut.apply(v)


def _target(prof, x):
    """What the display should emit: reference white -> display white, clipped to its range."""
    x = np.clip(x, 0, 1)
    if prof.name == "srgb":
        return x
    if prof.name == "bt1886":
        return np.clip(x * prof.L_W, prof.L_B, prof.L_W)
    lo = (prof.gamma["a"] + np.clip(prof.gamma["b"], 0, None) ** prof.gamma["gamma"]) if prof.name == "gamma" \
        else prof._L_min
    return np.clip(x * prof._L_max, lo, prof._L_max)


@pytest.fixture(scope="module")
def lut_file(tmp_path_factory):
    """A 'measured' LUT: 17 photometer readings of a display with gamma 2.4 and 0.3 cd/m2 black."""
    p = tmp_path_factory.mktemp("lut") / "display.txt"
    V = np.linspace(0, 1, 17)
    np.savetxt(p, np.stack([V * 255, 0.3 + 119.7 * V ** 2.4], 1), header="V L(cd/m2)")
    return p


PROFILES = ["srgb", "bt1886", "bt1886:L_W=120,L_B=0.05", "gamma:a=0.3,b=0.0,k=1.8,gamma=2.2",
            "gamma:a=0.2,b=0.05/0.04/0.03,k=3/7/1.5,gamma=2.1/2.2/2.3"]


@pytest.mark.parametrize("spec", PROFILES + ["LUT"])
def test_profile_round_trip(spec, lut_file):
    """Encoding then the display's own EOTF gives the target luminance (float, before quantising)."""
    prof = display_profile(f"lut:{lut_file}" if spec == "LUT" else spec)
    v, clipped = prof.encode(X)
    assert v.min() >= 0 and v.max() <= 1
    assert clipped.highlights == pytest.approx(np.mean((X > 1).any(-1)))
    assert clipped.shadows == pytest.approx(np.mean((X < prof.black_level()).any(-1)))
    got, want = _decode(prof, v), _target(prof, X)
    tol = 2e-3 * np.max(want) if spec == "LUT" else 1e-9 * np.max(want)  # LUT: piecewise-linear inverse
    assert np.abs(got - want).max() <= tol


@pytest.mark.parametrize("bits", [8, 10, 16])
@pytest.mark.parametrize("spec", PROFILES + ["LUT"])
def test_fast_codes_equal_the_transfer_function_rounded(spec, bits, lut_file):
    """``codes`` (decision levels + table lookup) gives exactly rint(encode(x) * top), also
    right at, just below and just above every decision level, and for NaN / inf / < 0."""
    prof = display_profile(f"lut:{lut_file}" if spec == "LUT" else spec)
    rng = np.random.default_rng(bits)
    thr = prof.thresholds(bits)
    t = thr[:, :: max(1, thr.shape[1] // 300)].T
    x = np.concatenate([rng.random((3000, 3)) * 1.2, rng.random((2000, 3)) ** 8, t, np.nextafter(t, 0),
                        np.nextafter(t, 2), [[2.0, -1.0, np.inf], [0.0, 1.0, -np.inf]]])[None]
    top = (1 << bits) - 1
    want = np.rint(prof.encode(x)[0] * top)
    got, clipped = prof.codes(x, bits)
    assert got.dtype == (np.uint8 if bits == 8 else np.uint16)
    assert np.array_equal(got, want)
    assert clipped.highlights == pytest.approx(np.mean((x > 1).any(-1)))
    assert clipped == pytest.approx(prof.encode(x)[1])  # both ways of encoding count the same pixels
    # float32 frames scaled by 1 / white, as to_display does
    x32 = (x * 1.7).astype(np.float32)
    want32 = np.rint(prof.encode(x32.astype(np.float64) * (1.0 / 1.7))[0] * top)
    assert np.array_equal(to_display(x32, white=1.7, display=prof, bits=bits)[0], want32)
    # NaN is black (colour's LUT interpolation leaves NaN undefined, so it is not compared)
    assert np.array_equal(prof.codes(np.array([[[np.nan, 0.5, np.nan]]]), bits)[0][0, 0, [0, 2]], [0, 0])


def test_reference_white_reaches_display_white():
    for spec in PROFILES:
        prof = display_profile(spec)
        v, _ = prof.encode(np.ones((1, 1, 3)))
        assert np.allclose(v, 1.0)
        if prof.name == "bt1886":
            assert np.isclose(_decode(prof, v)[0, 0, 0], prof.L_W)


@pytest.mark.parametrize("bits,dtype,top", [(8, np.uint8, 255), (10, np.uint16, 1023), (16, np.uint16, 65535)])
def test_bit_depths(bits, dtype, top):
    rgb = np.linspace(0, 2, 48).reshape(4, 4, 3)
    v, clipped = to_display(rgb, white=2.0, bits=bits)
    assert v.dtype == dtype and v.max() == top and v.min() == 0
    v8, _ = to_display(rgb, white=2.0, bits=8)
    assert np.abs(v.astype(float) / top - v8 / 255.0).max() <= 0.5 / 255 + 0.5 / top
    assert clipped == (0.0, 0.0)
    _, clipped = to_display(rgb, white=1.0, bits=bits)
    assert clipped.highlights == pytest.approx(np.mean((rgb > 1).any(-1))) and clipped.shadows == 0.0


def test_json_profile_file(tmp_path):
    p = tmp_path / "psychopy.json"
    p.write_text(json.dumps({"profile": "gamma", "a": 0.2, "b": 0.0, "k": [3.0, 7.0, 1.5], "gamma": 2.2}))
    prof = display_profile(p)
    assert prof.name == "gamma" and np.allclose(prof.gamma["k"], [3, 7, 1.5])
    again = display_profile(prof.spec())
    assert np.array_equal(again.encode(X)[0], prof.encode(X)[0])
    p.write_text(json.dumps({"profile": "nope", "a": 0.2}))
    with pytest.raises(AvstimError, match=r"psychopy.json.*field 'profile' is 'nope'; use one of srgb, bt1886"):
        display_profile(p)


BAD = [
    ("cinema", r"'cinema' is not known.*srgb.*bt1886"),
    ("bt1886:L_W=bright", r"L_W='bright' is not a number"),
    ("bt1886:L_W=10,L_B=20", r"L_B=20.0 must be below L_W"),
    ("gamma:a=0.1,k=1", r"missing b, gamma"),
    ("gamma:a=0.1,b=0,k=1,gamma=2.2,foo=1", r"unknown option\(s\) foo"),
    ("lut:/nonexistent/display.cube", r"/nonexistent/display.cube not found"),
    ("/nonexistent/profile.json", r"profile.json: file not found"),
]


@pytest.mark.parametrize("spec,match", BAD, ids=[b[0] for b in BAD])
def test_bad_profiles(spec, match):
    with pytest.raises(AvstimError, match=match):
        display_profile(spec)


def test_bad_bits_and_white():
    with pytest.raises(AvstimError, match="bit depth 12"):
        to_display(X, white=1.0, bits=12)
    with pytest.raises(AvstimError, match="reference white"):
        to_display(X, white=0.0)


def test_exr_header_time_code_and_fps(tmp_path):
    img = RNG.random((6, 8, 3)).astype(np.float32)
    # frame 1234 at 25 fps = 49.36 s -> 00:00:49:09
    p = write_exr(tmp_path / "f.exr", img, frame=1234, fps=25.0, inputs_sha256="cd" * 32)
    rgb, h = read_exr(p)
    tc = h["timeCode"]
    assert (tc.hours, tc.minutes, tc.seconds, tc.frame) == (0, 0, 49, 9)
    assert h["framesPerSecond"] == 25 and h["framenumber"] == 1234
    assert np.array_equal(rgb, img)
    p = write_exr(tmp_path / "g.exr", img, frame=90000, fps=30000 / 1001, inputs_sha256="x")
    h = read_exr(p)[1]
    assert str(h["framesPerSecond"]) == "30000/1001"
    assert (h["timeCode"].hours, h["timeCode"].minutes) == (0, 50)
    # 50 / 59.94 fps: frame pairs, the second frame of a pair flagged; above 60 fps no time code
    for frame, fps, want in ((101, 50.0, (2, 0, 1)), (100, 50.0, (2, 0, 0)), (119, 60000 / 1001, (1, 29, 1))):
        tc = read_exr(write_exr(tmp_path / "h.exr", img, frame=frame, fps=fps, inputs_sha256="x"))[1]["timeCode"]
        assert (tc.seconds, tc.frame, int(tc.fieldPhase)) == want
    h = read_exr(write_exr(tmp_path / "k.exr", img, frame=7, fps=120.0, inputs_sha256="x"))[1]
    assert "timeCode" not in h and h["framenumber"] == 7 and h["framesPerSecond"] == 120
    import os

    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


# (profile, fraction of the test frame below its black level): a measured display whose black is
# not 0 cd/m2 shows the black background at code 0, and says so apart from the highlights
SHADOWS = [("srgb", 0.0), ("bt1886:L_W=100,L_B=0.1", 0.5), ("gamma:a=0.3,b=0,k=1.8,gamma=2.2", 0.5),
           ("gamma:a=0,b=0,k=1,gamma=2.2", 0.0)]


@pytest.mark.parametrize("spec,shadows", SHADOWS, ids=[s[0] for s in SHADOWS])
def test_shadow_and_highlight_clipping_are_reported_apart(spec, shadows):
    rgb = np.zeros((4, 8, 3))  # top half: black background
    rgb[2:] = 0.5
    rgb[3, :2] = 2.0  # 2 of 32 pixels above white
    codes, clip = to_display(rgb, white=1.0, display=spec)
    assert clip.highlights == pytest.approx(2 / 32)
    assert clip.shadows == pytest.approx(shadows)
    assert np.all(codes[:2] == 0) and np.all(codes[2, :] > 0)
    black = display_profile(spec).black_level()
    if shadows:  # just above the black level is not clipped
        assert to_display(np.broadcast_to(black * 1.001, (2, 2, 3)), white=1.0, display=spec)[1].shadows == 0.0
