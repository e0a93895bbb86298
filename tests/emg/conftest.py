import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("AVSTIM_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))


@pytest.fixture(scope="session")
def emg_dir():
    d = SHARED / "data" / "grid_s1_emg"
    if not (d / "manifest.json").is_file():
        pytest.skip(f"{d} not present")
    return d
