"""The frame loop: load the scene once, update the face vertices per frame, render.

Per frame: vertices from the face model's basis and mode weights, the head pose applied
(rigid, about the head-frame origin), ``params.update()``, ``mi.render`` with a seed
derived from (stimulus, frame).  No scene reload and no recompilation after frame 1.
"""

from __future__ import annotations

import hashlib
import logging

import numpy as np
from scipy.spatial.transform import Rotation

from render import backend
from render.errors import AvstimError
from scans.facemodel import GRID_TO_MODEL, FaceModel
from scenes import materials, presets

log = logging.getLogger(__name__)


def frame_seed(stimulus_id: str, frame: int) -> int:
    """Deterministic 32-bit render seed from the stimulus id and frame index."""
    h = hashlib.sha256(f"{stimulus_id}\0{int(frame)}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def pose_matrix(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t 3) in the model frame from a GRID-convention pose (rx, ry, rz deg, tx, ty, tz mm).

    GRID's head frame is the model frame reflected in x (S = diag(-1, 1, 1)), so
    R_model = S R_grid S and t_model = S t_grid.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (6,):
        raise AvstimError(f"head pose has shape {pose.shape}; expected (6,) = rx, ry, rz (deg), tx, ty, tz (mm)")
    R = Rotation.from_euler("xyz", pose[:3], degrees=True).as_matrix()
    S = GRID_TO_MODEL
    return S @ R @ S, S @ pose[3:]


class FaceRenderer:
    """Renders a face model in a scene preset; the scene is loaded once.

    Parameters
    ----------
    face : FaceModel
    scene : dict   a spec from :func:`scenes.presets.get`
    """

    def __init__(self, face: FaceModel, scene: dict):
        presets.validate(scene)
        self.face = face
        self.spec = scene
        self.info = backend.init("rgb")
        mi = backend.mitsuba("rgb")
        self._mi = mi
        # split the model into one mesh per part (own BSDF each)
        self._parts = []
        shapes = {}
        for pid, part in enumerate(face.part_names):
            tris = face.faces[face.face_part == pid]
            if len(tris) == 0:
                continue
            vidx = np.unique(tris)
            local = np.full(len(face.vertices), -1, dtype=np.int64)
            local[vidx] = np.arange(len(vidx))
            props = mi.Properties()
            props["bsdf"] = mi.load_dict(materials.for_part(part))
            mesh = mi.Mesh(f"face_{part}", len(vidx), len(tris), props=props,
                           has_vertex_normals=True, has_vertex_texcoords=False)
            mp = mi.traverse(mesh)
            mp["vertex_positions"] = mi.Float(face.vertices[vidx].ravel().astype(np.float32))
            mp["faces"] = mi.UInt32(local[tris].ravel().astype(np.uint32))
            mp.update()
            shapes[f"face_{part}"] = mesh
            self._parts.append((f"face_{part}", vidx))
        self.scene = mi.load_dict(presets.mitsuba_dict(scene, shapes, mi=mi))
        self.params = mi.traverse(self.scene)
        self._keys = [f"{name}.vertex_positions" for name, _ in self._parts]
        self.spp = int(scene["spp"])

    def posed_vertices(self, weights: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) world vertices for mode weights (K,) and a head pose (6,)."""
        v = self.face.deform(weights)
        if pose is not None:
            R, t = pose_matrix(pose)
            v = v @ R.T + t
        return v

    def set_vertices(self, vertices: np.ndarray) -> None:
        mi = self._mi
        for key, (_, vidx) in zip(self._keys, self._parts):
            self.params[key] = mi.Float(vertices[vidx].ravel().astype(np.float32))
        self.params.update()

    def render(self, vertices: np.ndarray, seed: int) -> np.ndarray:
        """Linear RGB (H, W, 3) float32 for the given world vertices."""
        import drjit as dr

        self.set_vertices(vertices)
        img = self._mi.render(self.scene, spp=self.spp, seed=int(seed))
        out = np.array(img, dtype=np.float32)
        dr.eval()
        return out
