"""ColorChecker calibration: real Mitsuba renders (spectral and RGB variants) scored in CIEDE2000."""

import json

import numpy as np
import pytest

from render import calibration
from render.cli import main


@pytest.fixture(scope="module")
def spectral():
    return calibration.run("spectral", spp=16)


def test_spectral_variant_meets_acceptance(spectral):
    assert spectral["variant"].endswith("_spectral")
    assert len(spectral["patches"]) == 24
    assert spectral["mean_de2000"] <= 0.5, spectral["mean_de2000"]
    assert spectral["max_de2000"] <= 1.5, spectral["max_de2000"]
    des = np.array([p["de2000"] for p in spectral["patches"]])
    assert np.isclose(des.mean(), spectral["mean_de2000"]) and np.isclose(des.max(), spectral["max_de2000"])


def test_reference_lab_is_colour_science(spectral):
    import colour

    names, lab, white, _ = calibration.reference("D65")
    sd = colour.SDS_COLOURCHECKERS["ColorChecker N Ohta"]["dark skin"]
    xyz = colour.sd_to_XYZ(sd, colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"],
                           colour.SDS_ILLUMINANTS["D65"]) / 100
    want = colour.XYZ_to_Lab(xyz, colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"])
    assert names[0] == "dark skin" and np.allclose(lab[0], want, atol=0.05)
    assert spectral["patches"][0]["reference_lab"] == pytest.approx(lab[0].tolist())


def test_a_wrong_reflectance_is_detected():
    """The score is not trivially small: render 'dark skin' with the 'light skin' spectrum."""
    import colour

    sds = colour.SDS_COLOURCHECKERS["ColorChecker N Ohta"]
    bad = calibration.run("spectral", spp=8, chart={"dark skin": sds["light skin"]})
    assert bad["patches"][0]["de2000"] > 10
    assert max(p["de2000"] for p in bad["patches"][1:]) < 1.5


def test_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "cal" / "cal.json"
    png = tmp_path / "chart.png"
    rc = main(["render", "calibration", "--json", str(out), "--spp", "8", "--image", str(png)])
    assert rc == 0 and png.stat().st_size > 1000
    text = capsys.readouterr().out
    assert "mean dE2000" in text and "dark skin" in text
    rep = json.loads(out.read_text())
    for key in ("variant", "illuminant", "patches", "mean_de2000", "max_de2000"):
        assert key in rep
    assert set(rep["patches"][0]) >= {"name", "reference_lab", "rendered_lab", "de2000"}
    assert rep["variant"].endswith("_spectral") and rep["rgb_variant"]["variant"].endswith("_rgb")
    assert rep["illuminant"] == "CIE D65"


def test_illuminant_a_spectral_holds_rgb_workflow_does_not():
    """Under CIE A an RGB workflow (reflectances as RGB under D65, illuminant as RGB) is off by
    several dE2000; the spectral variant is not."""
    spec = calibration.run("spectral", illuminant="A", spp=8)
    rgb = calibration.run("rgb", illuminant="A", spp=8)
    assert spec["illuminant"] == "CIE A" and spec["mean_de2000"] <= 0.5 and spec["max_de2000"] <= 1.5
    assert rgb["mean_de2000"] > 5 * spec["mean_de2000"]


def test_unknown_variant_and_illuminant():
    from render.errors import AvstimError

    with pytest.raises(AvstimError, match="'mono' is not known; valid: spectral, rgb"):
        calibration.run("mono")
    with pytest.raises(AvstimError, match="illuminant 'F2' is not supported"):
        calibration.run("spectral", illuminant="F2")
