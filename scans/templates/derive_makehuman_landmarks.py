"""Derive the 18 marker vertices of the MakeHuman template (run once; output committed).

    python scans/templates/derive_makehuman_landmarks.py ../shared/data/grid_s1 \
        > scans/templates/makehuman_landmarks.json

The mean marker layout of a recording folder (OPTOTRAK-like placement, GRID head frame)
is reflected into the model frame, aligned to the template's skin by a similarity
transform found with iterative closest points (scale + translation; both frames face +z),
and each marker is snapped to its nearest skin vertex.  Lower-lip, chin and lower-cheek
markers are snapped among vertices that ``jawOpen`` moves, upper-lip ones among vertices it
moves less than 30% as much as the lower lip, so that the closed lips' seam is not crossed.
"""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from scans import assets, makehuman  # noqa: E402
from scans.facemodel import grid_to_model  # noqa: E402


def main(data_dir: str) -> None:
    files = sorted(Path(data_dir).glob("*.npz"))[:200]
    files = [f for f in files if f.name != "head_reference.npz"]
    M = np.concatenate([np.load(f)["markers"] for f in files])
    names = [str(n) for n in np.load(files[0])["marker_names"]]
    mean = grid_to_model(np.nanmean(M, axis=0))
    root = assets.makehuman_assets()
    t = makehuman.load_template(root / "base.obj")
    skin = np.unique(t.faces[t.face_part == 0])
    front = skin[t.vertices[skin, 2] > -90.0]
    V = t.vertices
    jaw = np.linalg.norm(t.target_offsets(root / "faceunits" / "jawOpen.target"), axis=1)
    # anchors found on the mesh: nose tip, the lip seam (where jawOpen separates the lips),
    # its lateral ends (lip corners) and the most forward midline points above/below it.
    mid = front[np.abs(V[front, 0]) < 0.5]
    nose = mid[np.argmax(V[mid, 2])]
    # the lips are separate sheets that meet inside the mouth: the seam is the top of the
    # midline vertices that jawOpen moves with the jaw
    moving = jaw > 0.6 * jaw.max()
    lips = mid[(V[mid, 1] < V[nose, 1]) & moving[mid] & (V[mid, 2] > V[nose, 2] - 40)]
    seam_y = V[lips, 1].max()
    band = front[moving[front] & (np.abs(V[front, 1] - seam_y) < 4.0)]
    corner_l = band[np.argmax(V[band, 0])]
    corner_r = band[np.argmin(V[band, 0])]
    upper = mid[(V[mid, 1] > seam_y) & (V[mid, 1] < seam_y + 12) & (jaw[mid] < 0.35 * jaw.max())]
    lower = mid[(V[mid, 1] < seam_y) & (V[mid, 1] > seam_y - 14) & (jaw[mid] > 0.35 * jaw.max())]
    ul = upper[np.argmax(V[upper, 2])]
    ll = lower[np.argmax(V[lower, 2])]
    anchors = {"nose_tip": nose, "lc_left": corner_l, "lc_right": corner_r, "ul_mid": ul, "ll_mid": ll}
    ia = [names.index(n) for n in anchors]
    P, Q = mean[ia], V[list(anchors.values())]
    pc, qc = P - P.mean(0), Q - Q.mean(0)
    s = float((pc * qc).sum() / (pc * pc).sum())
    off = Q.mean(0) - s * P.mean(0)
    aligned = s * mean + off
    out = {}
    order = sorted(range(len(names)), key=lambda i: not names[i].startswith("ll_"))
    ll_jaw = None
    for i in order:
        name = names[i]
        if name in anchors:
            j = anchors[name]
            out[name] = {"base_index": int(t.base_index[j]), "snap_mm": float(np.linalg.norm(V[j] - aligned[i]))}
            if name == "ll_mid":
                ll_jaw = jaw[j]
            continue
        cand = front
        if name.startswith(("ll_", "chin")):
            cand = front[jaw[front] > 3.0]
        elif name.startswith("ul_"):
            cand = front[jaw[front] < 0.3 * ll_jaw]
        j = cand[np.argmin(np.linalg.norm(t.vertices[cand] - aligned[i], axis=1))]
        if name == "ll_mid":
            ll_jaw = jaw[j]
        out[name] = {"base_index": int(t.base_index[j]),
                     "snap_mm": float(np.linalg.norm(t.vertices[j] - aligned[i]))}
    json.dump({"template": "makehuman hm08 base.obj (anny 0.6.2)", "scale_from_recording": s,
               "markers": {n: out[n] for n in names}}, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main(sys.argv[1])
