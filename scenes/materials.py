"""Material presets (plain dicts for ``mi.load_dict``) for the parts of a face model.

First versions: a principled skin BSDF with a mid-tone albedo when the face model has no
texture, and simple materials for eyes, teeth and the mouth interior.  Spectral skin
reflectance, textures and the subsurface mode come with the render issue.
"""

from __future__ import annotations

import copy

from render.errors import AvstimError

MATERIALS = {
    "skin": {"type": "principled", "base_color": {"type": "rgb", "value": [0.56, 0.39, 0.32]},
             "roughness": 0.45, "specular": 0.35},
    "eyes": {"type": "principled", "base_color": {"type": "rgb", "value": [0.22, 0.16, 0.13]},
             "roughness": 0.08, "specular": 0.5},
    "teeth": {"type": "principled", "base_color": {"type": "rgb", "value": [0.80, 0.76, 0.66]},
              "roughness": 0.25, "specular": 0.4},
    "mouth": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.30, 0.08, 0.08]}},
}


def for_part(part: str) -> dict:
    """Material dict for a face-model part name."""
    if part not in MATERIALS:
        raise AvstimError(f"no material for face-model part {part!r}; known parts: {', '.join(MATERIALS)}")
    return copy.deepcopy(MATERIALS[part])
