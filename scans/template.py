"""A registration template: any triangle mesh with named landmark vertices.

``load_template(mesh_path, landmarks_path)`` reads the mesh with pymeshlab (vertex order
kept; polygons fan-triangulated in file order) and a landmark file
``{"landmarks": {name: vertex_index}}`` (0-based).  Optional sidecar ``regions.json`` next
to the mesh (the ICT-FaceKit layout: ``geometries: {name: {vertices: [a, b], polygons:
[a, b], material}}``) gives the parts; without it the whole mesh is skin.

The *fit region* is the part of the template that the scan can show: the geometries
named in ``FIT_GEOMETRIES`` when a regions file exists, else every vertex of the
connected pieces that carry landmarks.  Interior geometry (mouth socket, teeth, eyes)
is not fitted; it follows the fitted surface (:func:`scans.register.carry_along`).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from render.errors import AvstimError
from scans.intake import UNIT_SCALE, parse_units, read_mesh

log = logging.getLogger(__name__)

FIT_GEOMETRIES = ("face", "head_and_neck", "skin", "head")
# material/geometry name fragments -> FaceModel part (first match wins); None = not rendered
PART_RULES = (("lash", None), ("occlusion", None), ("lacrimal", None), ("blend", None),
              ("teeth", "teeth"), ("gum", "mouth"), ("tongue", "mouth"), ("eye", "eyes"), ("sclera", "eyes"),
              ("iris", "eyes"), ("socket", "skin"), ("", "skin"))
PART_NAMES = ("skin", "eyes", "teeth", "mouth")


@dataclass
class Template:
    """vertices (N, 3) mm; faces (F, 3); face_part (F,) into PART_NAMES (-1: not rendered);
    uv (N, 2) | None (image-top); landmarks {name: vertex}; fit_mask (N,) bool."""

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    landmarks: dict
    fit_mask: np.ndarray
    uv: np.ndarray | None = None
    part_names: tuple = PART_NAMES
    path: Path | None = None
    info: dict = field(default_factory=dict)

    @property
    def landmark_names(self) -> list[str]:
        return list(self.landmarks)

    @property
    def landmark_index(self) -> np.ndarray:
        return np.array(list(self.landmarks.values()), dtype=np.int64)


def _part_of(name: str) -> int:
    low = name.lower()
    for frag, part in PART_RULES:
        if frag in low:
            return -1 if part is None else PART_NAMES.index(part)
    return 0


def read_template_landmarks(path: str | os.PathLike, n_vertices: int) -> dict:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise AvstimError(f"{path}: template landmark file not found; pass --template-landmarks") from None
    except (OSError, ValueError) as exc:
        raise AvstimError(f"{path}: template landmark file is not valid JSON ({exc})") from None
    lm = data.get("landmarks", data) if isinstance(data, dict) else None
    if not isinstance(lm, dict) or not lm:
        raise AvstimError(f"{path}: field 'landmarks' must map names to vertex indices")
    out = {}
    for name, v in lm.items():
        if isinstance(v, dict):
            v = v.get("vertex", v.get("index"))
        if not isinstance(v, (int, np.integer)) or not 0 <= int(v) < n_vertices:
            raise AvstimError(f"{path}: landmark '{name}' = {v!r} is not a vertex index in [0, {n_vertices}); "
                              "indices are 0-based into the template mesh")
        out[name] = int(v)
    if len(out) < 4:
        raise AvstimError(f"{path}: {len(out)} landmarks; at least 4 (not all on a line) are needed to align")
    return out


def from_arrays(vertices, faces, landmarks: dict, *, face_part=None, uv=None, fit_mask=None,
                path=None) -> Template:
    """Template from arrays (vertices (N, 3) mm, faces (F, 3), landmarks {name: index})."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise AvstimError(f"template: vertices {V.shape} / faces {F.shape}; expected (N, 3) / (F, 3)")
    fp = np.zeros(len(F), np.int64) if face_part is None else np.asarray(face_part, np.int64)
    if fit_mask is None:
        fit_mask = landmark_components(V, F[fp >= 0], landmarks)
    return Template(vertices=V, faces=F, face_part=fp, landmarks=dict(landmarks),
                    fit_mask=np.asarray(fit_mask, bool), uv=uv, path=path)


def landmark_components(V, F, landmarks: dict) -> np.ndarray:
    n = len(V)
    A = sp.coo_matrix((np.ones(3 * len(F)), (F.ravel(), np.roll(F, 1, axis=1).ravel())), shape=(n, n))
    _, lab = connected_components(A, directed=False)
    keep = np.unique(lab[list(landmarks.values())])
    used = np.zeros(n, bool)
    used[F.ravel()] = True
    return np.isin(lab, keep) & used


def load_template(mesh_path: str | os.PathLike, landmarks_path: str | os.PathLike, *, units="auto",
                  fit_region: list[str] | None = None) -> Template:
    """Template from a mesh file + landmark file (see module doc). units as in load_scan."""
    mesh_path = Path(mesh_path)
    units = parse_units(units, "template units")
    ms = read_mesh(mesh_path)
    m = ms.current_mesh()
    if m.face_number() == 0:
        raise AvstimError(f"{mesh_path}: the template has no faces; pass a triangle/quad mesh")
    V = np.array(m.vertex_matrix(), np.float64)
    F = np.array(m.face_matrix(), np.int64)
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    if units == "auto":
        scale = min(UNIT_SCALE.values(), key=lambda s: abs(np.log(diag * s / 350.0)))
        if scale != 1.0:
            log.info("%s: template units taken as %g mm per unit (%.4g units across)", mesh_path, scale, diag)
    else:
        scale = UNIT_SCALE[units] if isinstance(units, str) else float(units)
    V *= scale
    uv = None
    wedge_uv = None
    if m.has_wedge_tex_coord() or m.has_vertex_tex_coord():
        from scans.intake import _uv_from_mesh

        uv = _uv_from_mesh(m, mesh_path)
        if uv is not None:
            uv[:, 1] = 1.0 - uv[:, 1]  # OBJ: bottom-origin -> image-top
        if m.has_wedge_tex_coord():
            wuv = np.array(m.wedge_tex_coord_matrix(), np.float64).reshape(-1, 3, 2)
            wuv[..., 1] = 1.0 - wuv[..., 1]
            wedge_uv = wuv  # (F, 3, 2) image-top, per triangle corner (UV seams kept)
    lm = read_template_landmarks(landmarks_path, len(V))
    regions = mesh_path.with_name("regions.json")
    face_part = np.zeros(len(F), np.int64)
    fit_mask = None
    info = {"file": str(mesh_path), "units_scale_to_mm": scale}
    if regions.is_file():
        geo = json.loads(regions.read_text()).get("geometries", {})
        # polygon ranges count file polygons; pymeshlab fans them in order: map via polygon sizes
        sizes = _polygon_sizes(mesh_path)
        tri_start = np.concatenate([[0], np.cumsum(np.maximum(sizes - 2, 0))])
        wanted = [g.lower() for g in (fit_region or FIT_GEOMETRIES)]
        fit_mask = np.zeros(len(V), bool)
        for name, g in geo.items():
            a, b = g["polygons"]
            face_part[tri_start[a]:tri_start[b + 1]] = _part_of(name + " " + str(g.get("material", "")))
            if name.lower() == "face":
                info["face_region"] = np.arange(g["vertices"][0], g["vertices"][1] + 1)
            if name.lower() in wanted:
                va, vb = g["vertices"]
                fit_mask[va:vb + 1] = True
        info["regions"] = str(regions)
        if not fit_mask.any():
            raise AvstimError(f"{regions}: none of the geometries {wanted} exist; pass --fit-region with names "
                              f"from {sorted(geo)}")
    t = from_arrays(V, F, lm, face_part=face_part, uv=uv, fit_mask=fit_mask, path=mesh_path)
    t.info = info
    if wedge_uv is not None:
        t.info["wedge_uv"] = wedge_uv
    log.info("template %s: %d vertices (%d fitted), %d landmarks", mesh_path, len(V), t.fit_mask.sum(), len(lm))
    return t


def _polygon_sizes(path: Path) -> np.ndarray:
    """Vertex count of each ``f`` record of an OBJ, in file order (pymeshlab keeps no polygon ids)."""
    sizes = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("f "):
                sizes.append(len(line.split()) - 1)
    return np.asarray(sizes, np.int64)
