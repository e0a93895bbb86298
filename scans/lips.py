"""Inner lips of a face model: where they are on the mesh, which side a vertex belongs to,
and the lip field that makes them follow a track's inner-lip points and keeps them apart.

The recorded speaker's tracks may carry eight inner-lip points (MediaPipe 13, 312, 82, 14,
317, 87, 308, 78; ``../shared/data/grid_s1`` README) by the names of
:data:`INNER_LIP_NAMES`.  A face model carries the matching vertices as ``lip_vertex``
(optional, (8,) in that order), found on the template by :func:`find_inner_lips`:

* the lower side of the mouth is what the face's own jaw-opening mode moves (the mode that
  separates the outer lip-midline markers most) by at least half of what it moves the lower
  lip marker relative to the upper one;
* between the lip markers, the inner lips are where the two sides come closest: each of the
  six midline / left / right points is the vertex of its side, within 0.08 x the mouth's
  half-width of its place across the mouth (the speaker's mean layout: the midline and a
  quarter of the half-width out) and within 0.25 x the half-width of the other lip, that lies
  lowest (upper lip) or highest (lower lip): the edge the camera sees; the inner corners are the
  lateral ends of the vertices that come within 0.1 x the half-width of the other lip.

How the lips move (:class:`scans.facemodel.FaceModel`): after the modes, what they leave at
the eight vertices against the track's (scaled) inner-lip offsets is spread over the lips by
a kriging gain with a surface Matérn covariance (:mod:`scans.markerfield`, Lindgren et al.
2011; the upper and lower lips are separate sheets of the mesh, so a correction of one does
not drag the other; on a face with a marker field it is held at 0 at the marker vertices,
which the field has already put on the track's markers), the neutral's lip gap closed first
(a face whose neutral lips are a little apart would never close); then the lip-contact constraint lifts each upper/lower
pair (midline, left, right) apart where the modes pressed one through the other.
"""

from __future__ import annotations

import logging

import numpy as np

from render.errors import AvstimError

log = logging.getLogger(__name__)

INNER_LIP_NAMES = ("ul_inner_mid", "ul_inner_left", "ul_inner_right", "ll_inner_mid", "ll_inner_left",
                   "ll_inner_right", "lc_inner_left", "lc_inner_right")
#: (upper, lower) index pairs into INNER_LIP_NAMES that must not cross
LIP_PAIRS = ((0, 3), (1, 4), (2, 5))
#: the speaker's mean inner-lip layout relative to the outer lip markers (GRID s1, 50 utterances,
#: model frame: x toward the subject's left), as fractions: x of the mouth half-width (outer
#: corners), y between the outer upper (1) and lower (0) lip midline markers
LAYOUT_X = {"ul_inner_mid": 0.0, "ul_inner_left": 0.25, "ul_inner_right": -0.25, "ll_inner_mid": 0.0,
            "ll_inner_left": 0.25, "ll_inner_right": -0.25}
#: outer markers by layout: speaker (GRID/OPTOTRAK) names, then scan-sim / ICT landmark names
_OUTER = {"ul": ("ul_mid", "upper_lip_mid"), "ll": ("ll_mid", "lower_lip_mid"),
          "lcl": ("lc_left", "lip_corner_L"), "lcr": ("lc_right", "lip_corner_R")}
MIN_GAP_MM = 0.05  # the contact constraint keeps each pair at least this far apart (vertically)
REST_GAP_MM = 0.2  # the midline lip gap of the closed rest (lip_rest_fix), inside the 0-0.5 mm of contact


def _outer(marker_names, marker_vertex) -> dict | None:
    names = list(marker_names)
    out = {}
    for key, alts in _OUTER.items():
        hit = [a for a in alts if a in names]
        if not hit:
            return None
        out[key] = int(marker_vertex[names.index(hit[0])])
    return out


def jaw_direction(vertices, modes, weight_limit, ul: int, ll: int) -> np.ndarray:
    """(N, 3) displacement of the mode that opens the lips most (lower lip down relative to
    the upper lip at its weight limit), signed so that it opens them."""
    d = (modes[:, ll, 1] - modes[:, ul, 1]) * weight_limit  # (K,)
    k = int(np.argmax(np.abs(d)))
    return modes[k] * weight_limit[k] * (-np.sign(d[k]) if d[k] else 1.0)


def lower_side(vertices, modes, weight_limit, ul: int, ll: int) -> np.ndarray:
    """(N,) bool: the vertices the jaw-opening mode moves with the lower lip."""
    D = jaw_direction(vertices, modes, weight_limit, ul, ll)
    rel = D[:, 1] - D[ul, 1]
    return rel < 0.5 * (D[ll, 1] - D[ul, 1])


def find_inner_lips(vertices, faces, face_part, part_names, modes, weight_limit, marker_names,
                    marker_vertex) -> np.ndarray | None:
    """(8,) vertex indices of the inner lips (order of :data:`INNER_LIP_NAMES`) of a face
    whose markers include the outer lip midlines and corners (speaker or landmark names);
    None (with a warning) when it has no such markers or no mode opens the lips."""
    V = np.asarray(vertices, np.float64)
    o = _outer(marker_names, marker_vertex)
    if o is None:
        log.warning("face model: no outer lip markers (%s): no inner-lip vertices, the lips follow the modes alone",
                    ", ".join(a[0] for a in _OUTER.values()))
        return None
    ul, ll, lcl, lcr = o["ul"], o["ll"], o["lcl"], o["lcr"]
    D = jaw_direction(V, modes, weight_limit, ul, ll)
    if D[ll, 1] - D[ul, 1] > -0.5:
        log.warning("face model: no mode opens the lips by 0.5 mm: no inner-lip vertices")
        return None
    lower = lower_side(V, modes, weight_limit, ul, ll)
    parts = list(part_names)
    skin_f = np.asarray(faces)[np.asarray(face_part) == parts.index("skin")] if "skin" in parts else np.asarray(faces)
    skin = np.unique(skin_f)
    half = 0.5 * abs(V[lcl, 0] - V[lcr, 0])
    cx = 0.5 * (V[lcl, 0] + V[lcr, 0])
    ytop, ybot = V[ul, 1], V[ll, 1]
    zmin = min(V[lcl, 2], V[lcr, 2]) - 0.15 * half
    zone = skin[(np.abs(V[skin, 0] - cx) <= 1.05 * half) & (V[skin, 1] <= ytop) & (V[skin, 1] >= ybot)
                & (V[skin, 2] >= zmin)]
    from scipy.spatial import cKDTree

    side = {"u": zone[~lower[zone]], "l": zone[lower[zone]]}
    for k, cand in side.items():
        if len(cand) < 3:
            log.warning("face model: too few %s-lip vertices between the lip markers: no inner-lip vertices",
                        "upper" if k == "u" else "lower")
            return None
    # how close each vertex comes to the other lip: the inner lips are where the two sheets meet
    near = {k: cKDTree(V[side["l" if k == "u" else "u"]]).query(V[c])[0] for k, c in side.items()}
    tol = 0.08 * half
    out = []
    for name in INNER_LIP_NAMES[:6]:
        k = "u" if name.startswith("ul") else "l"
        x = cx + LAYOUT_X[name] * half
        dx = np.abs(V[side[k], 0] - x)
        pool = np.flatnonzero((dx <= max(tol, dx.min())) & (near[k] <= 0.25 * half))
        if len(pool) == 0:
            pool = np.flatnonzero(dx <= max(tol, dx.min()))
        y = V[side[k][pool], 1]
        out.append(int(side[k][pool[np.argmin(y) if k == "u" else np.argmax(y)]]))
    # inner corners: the lateral ends (+x is the subject's left) of the vertices that come
    # within 0.1 x the half-width of the other lip
    both = np.concatenate([side["u"], side["l"]])
    dist = np.concatenate([near["u"], near["l"]])
    seam = both[dist <= max(0.1 * half, np.quantile(dist, 0.05))]
    out.append(int(seam[np.argmax(V[seam, 0])]))
    out.append(int(seam[np.argmin(V[seam, 0])]))
    if len(set(out)) != 8:
        log.warning("face model: the inner-lip vertices found are not distinct (%s); no inner-lip vertices", out)
        return None
    return np.array(out, dtype=np.int64)


def lip_gain(vertices, faces, face_part, part_names, lip_vertex, *, length_mm: float, fixed=None) -> np.ndarray:
    """(N, 8) gain spreading a correction (8, 3) at the inner-lip vertices over the skin by a
    surface Matérn covariance of ``length_mm`` (exact at the vertices to 1e-3; 0 off the skin).

    ``fixed``: vertices (the marker vertices of a face with a marker field) where the correction
    is held at 0 (kriged jointly with them as zero-residual points): the inner lips then move
    without dragging off the markers that the marker field has already put on their targets.
    Those off the skin or among the lip vertices are ignored."""
    from scans.markerfield import marker_gain

    V = np.asarray(vertices, np.float64)
    parts = list(part_names)
    F = np.asarray(faces)[np.asarray(face_part) == parts.index("skin")] if "skin" in parts else np.asarray(faces)
    used = np.unique(F)
    local = np.full(len(V), -1)
    local[used] = np.arange(len(used))
    lv = local[np.asarray(lip_vertex)]
    if (lv < 0).any():
        raise AvstimError("face model: field 'lip_vertex' names vertices off the skin; rebuild the face model")
    fx = np.zeros(0, np.int64)
    if fixed is not None:
        fx = local[np.setdiff1d(np.asarray(fixed, np.int64), np.asarray(lip_vertex))]
        fx = fx[fx >= 0]
    g = marker_gain(V[used], local[F], np.r_[lv, fx], length_mm=length_mm, sd_mm=2.0, noise_mm=0.05)[:, :len(lv)]
    G = np.zeros((len(V), len(lv)))
    G[used] = g
    return G


def lip_triangles(face) -> tuple[np.ndarray, np.ndarray]:
    """(upper (U, 3), lower (L, 3)) skin triangles of the lips of a face model with
    ``lip_vertex``: those within 0.75 x the inner mouth width of the inner lips' centre whose
    vertices all lie on one side (:func:`lower_side`) on the neutral."""
    V = face.vertices
    lv = face.lip_vertex
    o = _outer(face.marker_names, face.marker_vertex)
    lower = lower_side(V, face.modes, face.weight_limit, o["ul"], o["ll"])
    parts = list(face.part_names)
    tris = face.faces[face.face_part == parts.index("skin")] if "skin" in parts else face.faces
    centre = V[lv].mean(0)
    width = float(np.linalg.norm(V[lv[6]] - V[lv[7]]))
    near = (np.linalg.norm(V[tris] - centre, axis=2) < 0.75 * width).all(1)
    low = lower[tris]
    return tris[near & ~low.any(1)], tris[near & low.all(1)]


def _section(V, tris, cx):
    """Segments (n, 2 ends, (y, z)) where the plane x = cx cuts the triangles tris (T, 3)."""
    x = V[tris, 0] - cx
    cut = (x.min(1) <= 0) & (x.max(1) >= 0)  # only these can cross the plane (same rows, same order)
    P, x = V[tris[cut]], x[cut]
    segs = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        xa, xb = x[:, a], x[:, b]
        cross = (xa * xb <= 0) & (xa != xb)
        t = np.where(cross, xa / np.where(xa != xb, xa - xb, 1.0), 0.0)
        pt = P[:, a] + t[:, None] * (P[:, b] - P[:, a])
        segs.append(np.where(cross[:, None], pt[:, 1:], np.nan))
    S = np.stack(segs, 1)
    S = S[np.isfinite(S[..., 0]).sum(1) >= 2]
    order = np.argsort(~np.isfinite(S[..., 0]), axis=1, kind="stable")
    return np.take_along_axis(S, order[..., None], axis=1)[:, :2]


def midline_gap(V, upper_tris, lower_tris, cx: float, lip_vertex, n: int = 64, pair=(0, 3), *,
                visible: bool = True) -> float:
    """Signed vertical gap (mm) between the upper and lower lip in the section x = cx (the
    midline for cx = 0) of vertices V (N, 3) (model / head frame).

    Over the depths z cut by both lips, the lowest point of the upper lip's section minus the
    highest of the lower lip's, the smallest one (``visible=False``: this alone, +inf when the
    lips share no depth): negative where the lips pass through each other.  With ``visible``
    a non-negative value is further capped by the gap seen from the front (lowest upper-lip
    point minus highest lower-lip point at any depths) and floored at 0: lips that overlap at
    different depths (the lower lip behind the upper one, as at /f v/) touch (0), they do not
    interpenetrate.  Falls back to the vertical distance of the ``pair`` of ``lip_vertex``
    when the section misses a lip."""
    fallback = float(V[lip_vertex[pair[0]], 1] - V[lip_vertex[pair[1]], 1])
    U, L = _section(V, upper_tris, cx), _section(V, lower_tris, cx)
    if len(U) == 0 or len(L) == 0:
        return fallback if visible else np.inf
    front = float(U[..., 0].min() - L[..., 0].max())
    lo = max(U[..., 1].min(), L[..., 1].min())
    hi = min(U[..., 1].max(), L[..., 1].max())
    same = np.inf
    if hi > lo:
        zs = np.linspace(lo, hi, n)

        def at(S, pick, fill):
            z0, z1, y0, y1 = S[:, 0, 1], S[:, 1, 1], S[:, 0, 0], S[:, 1, 0]
            inside = (zs[:, None] >= np.minimum(z0, z1)) & (zs[:, None] <= np.maximum(z0, z1))
            t = (zs[:, None] - z0) / np.where(np.abs(z1 - z0) > 1e-12, z1 - z0, 1.0)
            y = y0 + np.clip(t, 0, 1) * (y1 - y0)
            return pick(np.where(inside, y, fill), axis=1)

        gap = at(U, np.min, np.inf) - at(L, np.max, -np.inf)
        gap = gap[np.isfinite(gap)]
        if len(gap):
            same = float(gap.min())
    if not visible:
        return same
    if same < 0:
        return same
    return max(min(same, front), 0.0)


def with_inner_lips(face):
    """``face`` (a :class:`scans.facemodel.FaceModel`) with ``lip_vertex`` found by
    :func:`find_inner_lips` when it has none (a face file built before inner lips existed);
    the same object, modified in place."""
    if getattr(face, "lip_vertex", None) is None:
        lv = find_inner_lips(face.vertices, face.faces, face.face_part, face.part_names, face.modes,
                             face.weight_limit, face.marker_names, face.marker_vertex)
        if lv is not None:
            face.lip_vertex = lv
            face.validate()
    return face


TEETH_MARGIN_MM = 0.2  # a lip pushed out of the upper teeth rests this far in front of them
TEETH_CELL_MM = 0.5


class TeethGuard:
    """Keeps the lips out of the upper teeth (labiodentals: the lower lip may rest against the
    upper incisors but not pass through them).

    The upper teeth are the ``teeth`` triangles that the jaw-opening mode (:func:`jaw_direction`)
    barely moves (< 0.1 x the lip opening; fixed to the skull); their front surface is a height
    field z_front(x, y) (max z on a 0.5 mm grid of points sampled on the triangles, model
    frame, +z toward the camera), their back z_back(x, y) likewise.  A lip vertex (skin
    vertices within 0.75 x the inner mouth width of the inner lips, less those that already lie
    in the teeth's slab on the neutral: the mouth's lining) whose (x, y) falls on the teeth and
    whose z lies between z_back and z_front was pressed into them: it is moved forward to
    z_front + :data:`TEETH_MARGIN_MM`.
    """

    def __init__(self, face):
        V = face.vertices
        parts = list(face.part_names)
        self.ok = "teeth" in parts and face.lip_vertex is not None
        if not self.ok:
            return
        o = _outer(face.marker_names, face.marker_vertex)
        if o is None:
            self.ok = False
            return
        D = jaw_direction(V, face.modes, face.weight_limit, o["ul"], o["ll"])
        opening = abs(D[o["ll"], 1] - D[o["ul"], 1])
        tt = face.faces[face.face_part == parts.index("teeth")]
        up = tt[(np.linalg.norm(D[tt], axis=2) < 0.1 * opening).all(1)]
        if len(up) == 0:
            self.ok = False
            return
        # points sampled on the triangles (barycentric grid), binned on the (x, y) grid
        n = 6
        a, b = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = a + b <= n
        w = np.c_[a[keep], b[keep], n - a[keep] - b[keep]] / n  # (S, 3)
        P = np.einsum("sk,tkc->tsc", w, V[up]).reshape(-1, 3)
        self.lo = P[:, :2].min(0) - TEETH_CELL_MM
        ij = np.floor((P[:, :2] - self.lo) / TEETH_CELL_MM).astype(int)
        shape = ij.max(0) + 2
        self.front = np.full(shape, -np.inf)
        self.back = np.full(shape, np.inf)
        np.maximum.at(self.front, (ij[:, 0], ij[:, 1]), P[:, 2])
        np.minimum.at(self.back, (ij[:, 0], ij[:, 1]), P[:, 2])
        lv = face.lip_vertex
        centre = V[lv].mean(0)
        width = float(np.linalg.norm(V[lv[6]] - V[lv[7]]))
        skin = np.unique(face.faces[face.face_part == parts.index("skin")]) if "skin" in parts else np.arange(len(V))
        self.lips = skin[np.linalg.norm(V[skin] - centre, axis=1) < 0.75 * width]
        self.lips = self.lips[~self._inside(V[self.lips])]

    def _lookup(self, P):
        ij = np.floor((P[:, :2] - self.lo) / TEETH_CELL_MM).astype(int)
        ok = (ij >= 0).all(1) & (ij[:, 0] < self.front.shape[0]) & (ij[:, 1] < self.front.shape[1])
        f = np.full(len(P), -np.inf)
        bk = np.full(len(P), np.inf)
        f[ok] = self.front[ij[ok, 0], ij[ok, 1]]
        bk[ok] = self.back[ij[ok, 0], ij[ok, 1]]
        return f, bk

    def _inside(self, P):
        f, bk = self._lookup(P)
        return np.isfinite(f) & (P[:, 2] < f + TEETH_MARGIN_MM) & (P[:, 2] > bk)

    def apply(self, v: np.ndarray) -> np.ndarray:
        """Vertices (N, 3) (model frame) with the lip vertices pushed out of the upper teeth."""
        if not self.ok:
            return v
        P = v[self.lips]
        inside = self._inside(P)
        if not inside.any():
            return v
        f, _ = self._lookup(P[inside])
        v = v.copy()
        v[self.lips[inside], 2] = f + TEETH_MARGIN_MM
        return v

    def penetration(self, v: np.ndarray) -> float:
        """How far (mm) the deepest lip vertex of v (N, 3) lies behind the upper teeth's front
        surface, inside their slab (0 when none does)."""
        if not self.ok:
            return 0.0
        P = v[self.lips]
        f, bk = self._lookup(P)
        depth = np.where(np.isfinite(f) & (P[:, 2] > bk), f - P[:, 2], 0.0)
        return float(max(depth.max(initial=0.0), 0.0))
