import numpy as np
import pytest

from estimation.emg.io import read_emg
from render.errors import AvstimError

NAMES = ["OOS", "OOI", "LLS"]


def _sig(n=2000, c=3):
    rng = np.random.default_rng(0)
    return 0.2 * rng.normal(size=(n, c))


def test_npz(tmp_path):
    x = _sig()
    p = tmp_path / "take.npz"
    np.savez(p, emg=x.astype(np.float16), emg_rate=np.float64(1000), emg_channels=np.array(NAMES))
    rec = read_emg(p)
    assert rec.rate == 1000 and rec.channels == tuple(NAMES) and rec.markers is None
    assert np.allclose(rec.emg, x, atol=1e-3)
    sel = rec.select(["LLS", "oos"])
    assert sel.channels == ("LLS", "oos") and np.allclose(sel.emg, rec.emg[:, [2, 0]])
    with pytest.raises(AvstimError, match=r"has 3 EMG channels .* the model needs 4: .* \(missing: ZYG\)"):
        rec.select(NAMES + ["ZYG"])
    np.savez(tmp_path / "bad.npz", emg=x)
    with pytest.raises(AvstimError, match="missing field 'emg_rate'"):
        read_emg(tmp_path / "bad.npz")


@pytest.mark.parametrize("suffix", [".edf", ".bdf"])
def test_edf_bdf(tmp_path, suffix):
    pyedflib = pytest.importorskip("pyedflib")
    from pyedflib import highlevel

    x = _sig()
    hdr = highlevel.make_signal_headers(NAMES, sample_frequency=1000, physical_min=-2, physical_max=2)
    p = tmp_path / f"take{suffix}"
    ft = pyedflib.FILETYPE_BDFPLUS if suffix == ".bdf" else pyedflib.FILETYPE_EDFPLUS
    highlevel.write_edf(str(p), np.ascontiguousarray(x.T), hdr, file_type=ft)
    rec = read_emg(p)
    assert rec.rate == 1000 and rec.channels == tuple(NAMES) and rec.emg.shape == x.shape
    step = 4 / 65534  # physical range / digital range (make_signal_headers: +-32767)
    assert np.abs(rec.emg - x).max() <= 1.01 * step  # one quantisation step


def test_edf_mixed_rates_rejected(tmp_path):
    pytest.importorskip("pyedflib")
    from pyedflib import highlevel

    hdr = highlevel.make_signal_headers(["A", "B"], sample_frequency=1000, physical_min=-2, physical_max=2)
    hdr[1]["sample_frequency"] = 500
    p = tmp_path / "mixed.edf"
    highlevel.write_edf(str(p), [np.zeros(2000), np.zeros(1000)], hdr)
    with pytest.raises(AvstimError, match="differs between signals"):
        read_emg(p)


def test_c3d_analogs(tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    x = _sig(n=2000)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(NAMES)
    c["data"]["points"] = np.zeros((4, 0, 200))
    c["data"]["analogs"] = x.T[None]
    p = tmp_path / "take.c3d"
    c.write(str(p))
    rec = read_emg(p)
    assert rec.rate == 1000 and rec.channels == tuple(NAMES)
    assert np.allclose(rec.emg, x, atol=1e-6)


def test_unknown_and_missing(tmp_path):
    with pytest.raises(AvstimError, match="EMG file not found"):
        read_emg(tmp_path / "nope.edf")
    (tmp_path / "a.wav").write_bytes(b"")
    with pytest.raises(AvstimError, match="unknown EMG file type '.wav'"):
        read_emg(tmp_path / "a.wav")
