"""Helpers for the render tests (imported by conftest.py and the tests)."""

import numpy as np


def synthetic_track(face, n_frames, fps=25.0):
    """A FaceTrack whose markers are the face model's (in the GRID frame) moving sinusoidally."""
    from estimation.track import FaceTrack
    from scans.facemodel import grid_to_model

    M = len(face.marker_names)
    mean = grid_to_model(face.marker_positions())
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(2, M, 3))
    basis /= np.linalg.norm(basis.reshape(2, -1), axis=1)[:, None, None]
    t = np.arange(n_frames) / fps
    pcs = np.stack([3.0 * np.sin(2 * np.pi * 3 * t), 2.0 * np.cos(2 * np.pi * 2 * t)], 1)
    pose = np.zeros((n_frames, 6))
    pose[:, 1] = 2.0 * np.sin(2 * np.pi * 0.5 * t)
    tr = FaceTrack(fps=fps, face_pcs=pcs, head_pose=pose, pca_mean=mean, pca_basis=basis,
                   marker_names=face.marker_names, source="synthetic test track")
    return tr


def save_track(tr, path, *, nan_at=None):
    """Save a track; ``nan_at=(row, col)`` writes a NaN into face_pcs (bypassing validation)."""
    if nan_at is None:
        return tr.save(path)
    pcs = tr.face_pcs.copy()
    pcs[nan_at] = np.nan
    np.savez(path, fps=tr.fps, face_pcs=pcs, head_pose=tr.head_pose, pca_mean=tr.pca_mean,
             pca_basis=tr.pca_basis, marker_names=np.array(tr.marker_names))
    return path
