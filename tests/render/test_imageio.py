"""8-bit image files of the base layer (render.imageio): a PNG round trip, the header size, and
the errors that name the file."""

import numpy as np
import pytest

from render.errors import AvstimError
from render.imageio import image_size, read_image, write_png


def test_png_round_trip_and_size(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    p = write_png(tmp_path / "a.png", rgb)
    assert np.array_equal(read_image(p), rgb)
    assert image_size(p) == (53, 37)
    assert not list(tmp_path.glob(".*"))  # written through a temp file, nothing left over


BAD_READS = [
    ("missing", lambda d: d / "nope.png", "nope.png: albedo file not found"),
    ("not an image", lambda d: (d / "x.png").write_text("not a png") and d / "x.png",
     "x.png: cannot read the albedo"),
]


@pytest.mark.parametrize("name,make,match", BAD_READS, ids=[b[0] for b in BAD_READS])
@pytest.mark.parametrize("fn", [image_size, read_image], ids=["image_size", "read_image"])
def test_bad_image_names_the_file(tmp_path, name, make, match, fn):
    with pytest.raises(AvstimError, match=match):
        fn(make(tmp_path), what="albedo")


@pytest.mark.parametrize("name,path,rgb,match", [
    ("float pixels", "a.png", np.zeros((4, 4, 3), np.float32), r"expected \(H, W, 3\) uint8"),
    ("grey", "a.png", np.zeros((4, 4), np.uint8), r"expected \(H, W, 3\) uint8"),
    ("jpeg name", "a.jpg", np.zeros((4, 4, 3), np.uint8), "end the file name in .png"),
], ids=lambda x: x if isinstance(x, str) and " " in x else None)
def test_write_png_refuses_what_it_cannot_write(tmp_path, name, path, rgb, match):
    with pytest.raises(AvstimError, match=match):
        write_png(tmp_path / path, rgb)
    assert not (tmp_path / path).exists()
