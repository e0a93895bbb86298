"""The MakeHuman base mesh (hm08, CC0) and the Face Units targets (CC0) as a template.

``base.obj`` is a whole body in decimetres with helper geometry in named OBJ groups
(eyes, teeth, tongue, ...).  pymeshlab drops OBJ groups, so this module reads the few
OBJ records it needs itself.  The head is cut at the neck; the eyes, teeth and tongue
helpers are kept as their own parts.  A ``.target`` file lists ``index dx dy dz``
(decimetres) per moved vertex of the base mesh.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)

DM_TO_MM = 100.0
NECK_Y_DM = 5.5  # vertices above this height (dm) belong to the head (the cut lies below the frame)
PART_GROUPS = {
    "skin": ("body",),
    "eyes": ("helper-l-eye", "helper-r-eye"),
    "teeth": ("helper-upper-teeth", "helper-lower-teeth"),
    "mouth": ("helper-tongue",),
}


@dataclass
class Template:
    """A head template cut from the base mesh.

    vertices : (N, 3) mm, model frame (origin at the nose bridge)
    faces : (F, 3) int, face_part : (F,) int, part_names : tuple
    base_index : (N,) int  index of each vertex in ``base.obj`` (targets refer to these)
    origin_dm : (3,) the base-mesh point (dm) that became the origin
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    part_names: tuple[str, ...]
    base_index: np.ndarray
    origin_dm: np.ndarray

    def target_offsets(self, path: Path) -> np.ndarray:
        """(N, 3) mm offsets of one ``.target`` file on this template's vertices."""
        d = read_target(path)
        remap = np.full(int(max(self.base_index.max(), d[0].max())) + 1, -1)
        remap[self.base_index] = np.arange(len(self.base_index))
        local = remap[d[0]]
        keep = local >= 0
        out = np.zeros_like(self.vertices)
        out[local[keep]] = d[1][keep] * DM_TO_MM
        return out


def read_obj_groups(path: Path) -> tuple[np.ndarray, dict[str, list[list[int]]]]:
    """Vertices (V, 3) and polygon vertex indices per OBJ group."""
    verts: list[list[float]] = []
    groups: dict[str, list[list[int]]] = {}
    current = "default"
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("v "):
                    verts.append([float(x) for x in line.split()[1:4]])
                elif line.startswith("g "):
                    current = line.split(maxsplit=1)[1].strip() if len(line.split()) > 1 else "default"
                elif line.startswith("f "):
                    groups.setdefault(current, []).append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    except (OSError, ValueError) as exc:
        raise AvstimError(f"{path}: cannot read OBJ ({exc}); pass the MakeHuman base.obj") from None
    if not verts or not groups:
        raise AvstimError(f"{path}: OBJ has no vertices or no faces; pass the MakeHuman base.obj")
    return np.asarray(verts), groups


def read_target(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(indices (n,), offsets (n, 3) dm) of a MakeHuman ``.target`` file."""
    try:
        d = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise AvstimError(f"{path}: cannot read target file ({exc}); expected lines 'index dx dy dz'") from None
    if d.shape[1] != 4:
        raise AvstimError(f"{path}: target rows have {d.shape[1]} columns; expected 'index dx dy dz'")
    return d[:, 0].astype(np.int64), d[:, 1:]


def _triangulate(polys: list[list[int]]) -> np.ndarray:
    tris = [[p[0], p[i], p[i + 1]] for p in polys for i in range(1, len(p) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def load_template(base_obj: Path) -> Template:
    """Cut the head out of ``base.obj`` (mm, origin at the nose bridge)."""
    V, groups = read_obj_groups(base_obj)
    missing = [g for gs in PART_GROUPS.values() for g in gs if g not in groups]
    if missing:
        raise AvstimError(f"{base_obj}: OBJ groups {missing} are missing; pass the MakeHuman hm08 base.obj")
    tris, parts = [], []
    for part_id, (part, gnames) in enumerate(PART_GROUPS.items()):
        t = _triangulate([p for g in gnames for p in groups[g]])
        if part == "skin":
            t = t[(V[t][:, :, 1] > NECK_Y_DM).all(axis=1)]
        tris.append(t)
        parts.append(np.full(len(t), part_id))
    tris = np.concatenate(tris)
    used = np.unique(tris)
    local = np.full(len(V), -1)
    local[used] = np.arange(len(used))
    # origin: nose bridge = front-most midline skin point at the height of the eye centres
    eyes = np.unique(_triangulate([p for g in PART_GROUPS["eyes"] for p in groups[g]]))
    eye_y = V[eyes, 1].mean()
    skin = np.unique(tris[np.concatenate(parts) == 0])
    mid = skin[(np.abs(V[skin, 0]) < 0.02) & (np.abs(V[skin, 1] - eye_y) < 0.15)]
    if len(mid) == 0:
        raise AvstimError(f"{base_obj}: found no midline vertices at eye height; is this the hm08 base mesh?")
    nb = mid[np.argmax(V[mid, 2])]
    origin = np.array([0.0, V[nb, 1], V[nb, 2]])
    return Template(
        vertices=(V[used] - origin) * DM_TO_MM,
        faces=local[tris],
        face_part=np.concatenate(parts),
        part_names=tuple(PART_GROUPS),
        base_index=used,
        origin_dm=origin,
    )


def face_unit_targets(folder: Path) -> list[Path]:
    files = sorted(Path(folder).glob("*.target"))
    if not files:
        raise AvstimError(f"{folder}: no .target files; fetch the Face Units with 'make demo' (or scans.assets)")
    return files
