import os
from pathlib import Path

import numpy as np
import pytest


def shared_dir() -> Path:
    return Path(os.environ.get("AVSTIM_SHARED") or Path(__file__).resolve().parents[2].parent / "shared")


@pytest.fixture
def scan_sim():
    d = shared_dir() / "data" / "scan-sim"
    if not (d / "sim01" / "neutral.ply").is_file():
        pytest.skip("../shared/data/scan-sim not available")
    return d


@pytest.fixture
def ict():
    d = shared_dir() / "data" / "scans" / "ict-facekit"
    if not (d / "neutral.obj").is_file():
        pytest.skip("../shared/data/scans/ict-facekit not available")
    return d


def write_ply(path: Path, V, F=None, *, binary=False) -> Path:
    """A plain ASCII PLY (the tests' own bad files)."""
    V = np.asarray(V, float)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x", "property float y",
             "property float z"]
    if F is not None:
        lines += [f"element face {len(F)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    lines += [" ".join(repr(float(c)) for c in v) for v in V]
    if F is not None:
        lines += ["3 " + " ".join(str(int(i)) for i in f) for f in F]
    path.write_text("\n".join(lines) + "\n")
    return path


def face_like(radius=90.0, subdiv=4):
    """(V, F) front half of a sphere of face size (mm): a stand-in for a face scan."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.create_sphere(radius=radius, subdiv=subdiv)
    m = ms.current_mesh()
    V, F = m.vertex_matrix(), m.face_matrix()
    keep = (V[F][:, :, 2] > -10).all(1)
    F = F[keep]
    used = np.unique(F)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]
