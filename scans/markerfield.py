"""Marker residual field: what the deformation basis cannot express, interpolated from the markers.

A basis built from a handful of scanned postures (Kuratate et al. 1998) spans only their
blends.  A marker track of a new posture (a wide jaw opening when the scans have only
half-open ones, a smile stronger than any scan) leaves a residual at the markers: measured
offset minus the basis's reconstruction of it.  This module spreads that residual over the
face by Gaussian-process regression (kriging; Rasmussen & Williams 2006, "Gaussian
Processes for Machine Learning", Eq. 2.23, the posterior mean):

    correction (N, 3) = sd^2 C(v, m) [sd^2 C(m, m) + noise^2 I]^-1 r (M, 3)

The prior covariance C lives **on the surface**: a Matérn field (smoothness 1) given as
the solution of the stochastic PDE (kappa^2 - Laplace-Beltrami) u = white noise on the
neutral mesh, discretised with linear finite elements (Lindgren, Rue & Lindström 2011,
"An explicit link between Gaussian fields and Gaussian Markov random fields: the SPDE
approach", J. R. Stat. Soc. B 73(4), Eq. 10 with alpha = 2):

    C = A^-1 M A^-1,  A = kappa^2 M + S,  kappa = 1 / length  (correlation ~0.1 at 2.8 lengths)

with M the lumped vertex areas and S the cotangent stiffness matrix
(:func:`scans.smooth.cotangent_laplacian`, cotangents clipped to [0, 5] so that S is
positive semidefinite on any mesh); its columns at the M marker vertices take one sparse
factorisation and 2M solves, scaled so that the median prior variance at the markers is 1
(near the mesh's borders it is up to ~1.5: the finite-element field's Neumann boundary).

On the surface means that the upper and lower lip, close in space but apart across the mouth
opening, do not drag each other along.  A Gaussian kernel of the geodesic distance would do
that too, but is not positive definite in general: on the MakeHuman face's markers (three
on the chin 6 mm apart) it had negative eigenvalues and the field overshot the markers by
1-2 mm; C is positive definite by construction.  ``noise`` is the per-axis SD of the marker
measurements, so the field does not chase the markers' own noise.  The three numbers
(length, sd, noise) are chosen per face model by leave-one-posture-out
(:func:`scans.basis.choose_field`); the gain is built from them and the neutral mesh at the
first :meth:`scans.facemodel.FaceModel.deform` (it is not stored), and each marker's
residual is clipped to the largest motion the modes give any marker
(:meth:`~scans.facemodel.FaceModel.residual_limit`).

On scan-sim (each posture left out of a model of the other postures and predicted from its
noisy landmarks; sim01 / sim02 / sim03; ``avstim scans evaluate``) the marker map's mean
error falls from 1.56 / 1.59 / 1.69 mm with the modes alone to 1.26 / 1.34 / 1.43 mm
(chosen: length 12 mm, sd 1-4 mm, noise 0.5 mm); the largest gain is the jaw opening,
beyond the other postures' (sim01 2.44 -> 1.60 mm).  Tried on the way, on sim01 / sim02 /
sim03: a Gaussian kernel of the geodesic distance 1.28 / 1.35 / 1.45, of the Euclidean
distance 1.31 on sim01; with the geodesic kernel an assumed noise of 0.3 / 0.5 / 0.8 mm per
axis gave 1.450 / 1.447 / 1.456 on sim03; a smoother surface field (Lindgren's alpha = 3,
C = A^-1 M A^-1 M A^-1) 1.44 against 1.43 on sim03.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from render.errors import AvstimError


def surface_covariance(vertices: np.ndarray, faces: np.ndarray, sources: np.ndarray, *,
                       length_mm: float) -> np.ndarray:
    """Columns of the surface Matérn covariance at the source vertices.

    vertices : (N, 3) float mm, faces : (F, 3) int, sources : (M,) int  ->  (N, M) float,
    scaled to mean variance 1 at the sources; 0 on pieces of the mesh without a source.
    """
    from scans.smooth import cotangent_laplacian

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    src = np.asarray(sources, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise AvstimError(f"surface_covariance: vertices {V.shape} / faces {F.shape}; expected (N, 3) / (F, 3)")
    if src.ndim != 1 or len(src) == 0 or src.min() < 0 or src.max() >= len(V):
        raise AvstimError(f"surface_covariance: sources must be 1 or more vertex indices in [0, {len(V)})")
    if not (np.isfinite(length_mm) and length_mm > 0):
        raise AvstimError(f"marker field: length {length_mm} mm; it must be > 0")
    lone = np.setdiff1d(src, F.ravel())
    if len(lone):
        raise AvstimError(f"marker field: marker vertices {lone.tolist()} lie in no triangle; put the markers on "
                          "the face's surface (or build the face model without a marker field)")
    # cotangents clipped to [0, 5]: non-negative edge weights, so S is positive semidefinite and
    # A positive definite even on meshes with slivers or folds (a negative clipped cotangent can
    # make A singular at some lengths)
    L, area = cotangent_laplacian(V, F, cot_range=(0.0, 5.0))
    A = sp.diags(area / float(length_mm) ** 2) - L  # kappa^2 M + S, S = -L
    try:
        lu = splu(A.tocsc())
    except RuntimeError as exc:  # singular: cannot happen with positive areas, but say what it is
        raise AvstimError(f"marker field: the surface covariance system is singular ({exc}); check the face "
                          "mesh for degenerate triangles or build the face model without a marker field") from None
    E = np.zeros((len(V), len(src)))
    E[src, np.arange(len(src))] = 1.0
    C = lu.solve(area[:, None] * lu.solve(E))
    # median, not mean: one marker on a tiny mesh piece (huge prior variance) must not scale the
    # others' field down to nothing
    return C / np.median(C[src, np.arange(len(src))])


def gain_matrix(cov: np.ndarray, sources: np.ndarray, *, sd_mm: float, noise_mm: float) -> np.ndarray:
    """(N, M) posterior-mean gain: ``correction (N, 3) = gain @ residual (M, 3)``.

    cov : (N, M) prior covariance columns at the M marker vertices ``sources`` (M,)
    (:func:`surface_covariance`).
    """
    C = np.asarray(cov, np.float64)
    src = np.asarray(sources, np.int64)
    if C.ndim != 2 or C.shape[1] != len(src):
        raise AvstimError(f"gain_matrix: covariance {C.shape}; expected (N, {len(src)})")
    if not (sd_mm > 0 and noise_mm >= 0):
        raise AvstimError(f"marker field: sd {sd_mm}, noise {noise_mm} mm; sd must be > 0 and noise >= 0")
    Cmm = C[src]
    Cmm = 0.5 * (Cmm + Cmm.T)
    A = sd_mm ** 2 * Cmm + (noise_mm ** 2 + 1e-9 * sd_mm ** 2) * np.eye(len(src))
    return sd_mm ** 2 * np.linalg.solve(A, C.T).T


def marker_gain(vertices, faces, sources, *, length_mm: float, sd_mm: float, noise_mm: float) -> np.ndarray:
    """:func:`gain_matrix` of the :func:`surface_covariance` of a mesh."""
    C = surface_covariance(vertices, faces, sources, length_mm=length_mm)
    return gain_matrix(C, sources, sd_mm=sd_mm, noise_mm=noise_mm)
