"""The stimulus sidecar (``avstim-stimulus/1``): the one writer and reader.

``avstim render`` and the farm write the same keys (:data:`KEYS`), so a stimulus can be
reproduced and verified the same way whichever made it; what only a farm job knows (job name,
stimulus id, conditions, word times, mixing gain) is under ``job`` (``null`` for ``avstim
render``).  Written atomically as sorted, indented JSON; :func:`read_sidecar` checks the format.

Keys
----
format, inputs {audio, audio_sha256, track, face, scene, materials, display, bits, eyes (how the
eye state was made: mode, model or track, seed, blinks)},
inputs_sha256 (the hash in every EXR header), versions, variant, llvm, threads, spp,
resolution, fps, fps_rational (the exact rate: "25", "30000/1001"), frame_count, audio_sample_rate,
audio_samples, video_preset, video, display
(the profile as described), display_spec (what :func:`render.output.display_profile` parses),
bits, video_bits, reference_white, frame_sha256 (every display frame), seeds, clipped_fraction_max,
clipped_fraction_mean (pixels above the reference white), shadow_clipped_fraction_max,
shadow_clipped_fraction_mean (pixels below the display's black level, shown at code 0), seconds,
outputs {name: sha256}, tables {name: {rows, columns}}, job.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from estimation.cliargs import fps_text
from render.atomic import sha256_file, write_bytes
from render.errors import AvstimError

FORMAT = "avstim-stimulus/1"
KEYS = ("format", "inputs", "inputs_sha256", "versions", "variant", "llvm", "threads", "spp", "resolution", "fps",
        "fps_rational", "frame_count", "audio_sample_rate", "audio_samples", "video_preset", "video", "display",
        "display_spec", "bits", "video_bits", "reference_white", "frame_sha256", "seeds", "clipped_fraction_max",
        "clipped_fraction_mean", "shadow_clipped_fraction_max", "shadow_clipped_fraction_mean", "seconds", "outputs",
        "tables", "job")
INPUT_KEYS = ("audio", "audio_sha256", "track", "face", "scene", "materials", "display", "bits", "eyes", "denoise")


def inputs_sha256(inputs: dict) -> str:
    """sha256 of the inputs dict (sorted JSON): what the frames depend on, written into each EXR."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()


def build(*, inputs: dict, spec: dict, fps: float, audio_samples: int, audio_sample_rate: int, video_preset: str,
          video: str, profile, bits: int, video_bits: int, reference_white: float, frame_sha256: list,
          clipped: list, seeds: dict, seconds: dict, outputs: dict, backend_info=None, variant=None,
          threads=None, tables: dict | None = None, job: dict | None = None,
          inputs_hash: str | None = None, shadow_clipped: list | None = None) -> dict:
    """The sidecar dict.  inputs : the :data:`INPUT_KEYS`; spec : the scene spec as rendered;
    profile : a :class:`render.output.DisplayProfile`; clipped / shadow_clipped : per-frame
    fractions of pixels clipped at white / at the display's black
    (:class:`render.output.Clipping`);
    backend_info : a :class:`render.backend.BackendInfo` (versions, llvm, and the variant/threads
    unless given); tables : {file name: {"rows": n, "columns": [...]}} of per-frame tables."""
    missing = [k for k in INPUT_KEYS if k not in inputs]
    if missing:
        raise AvstimError(f"sidecar inputs lack {missing}; this is a bug in the caller")
    info = backend_info
    versions = dict(getattr(info, "versions", {}) or {})
    llvm = info.llvm_path if info is not None and info.backend == "llvm" else None
    sidecar = {
        "format": FORMAT,
        "inputs": dict(inputs),
        "inputs_sha256": inputs_hash or inputs_sha256(inputs),
        "versions": versions,
        "variant": variant if variant is not None else getattr(info, "variant", None),
        "llvm": llvm,
        "threads": threads if threads is not None else getattr(info, "threads", None),
        "spp": int(spec["spp"]), "resolution": [int(spec["width"]), int(spec["height"])], "fps": float(fps),
        "fps_rational": fps_text(fps), "frame_count": len(frame_sha256),
        "audio_sample_rate": int(audio_sample_rate), "audio_samples": int(audio_samples),
        "video_preset": video_preset, "video": video, "display": profile.describe(), "display_spec": profile.spec(),
        "bits": int(bits), "video_bits": int(video_bits),
        "reference_white": float(reference_white),
        "frame_sha256": list(frame_sha256),
        "seeds": dict(seeds),
        "clipped_fraction_max": float(max(clipped)) if clipped else 0.0,
        "clipped_fraction_mean": float(sum(clipped) / len(clipped)) if clipped else 0.0,
        "shadow_clipped_fraction_max": float(max(shadow_clipped)) if shadow_clipped else 0.0,
        "shadow_clipped_fraction_mean": float(sum(shadow_clipped) / len(shadow_clipped)) if shadow_clipped else 0.0,
        "seconds": dict(seconds),
        "outputs": dict(outputs),
        "tables": dict(tables or {}),
        "job": job,
    }
    assert tuple(sidecar) == KEYS
    return sidecar


def write_sidecar(path: str | os.PathLike, sidecar: dict) -> str:
    """Write atomically as sorted, indented JSON; returns the file's sha256."""
    if sidecar.get("format") != FORMAT or set(sidecar) != set(KEYS):
        raise AvstimError(f"{path}: refusing to write a sidecar without the {FORMAT} keys "
                          f"(missing {sorted(set(KEYS) - set(sidecar))}, extra {sorted(set(sidecar) - set(KEYS))})")
    write_bytes(path, (json.dumps(sidecar, indent=1, sort_keys=True, default=str) + "\n").encode("utf-8"))
    return sha256_file(path)


def read_sidecar(path: str | os.PathLike, *, fix: str = "pass the stimulus's own .json sidecar") -> dict:
    """The sidecar dict of ``path``; :class:`AvstimError` (naming the file and ``fix``) when it is not
    readable JSON or not an ``avstim-stimulus/1`` sidecar with the keys verify needs."""
    path = Path(path)
    try:
        sc = json.loads(path.read_text())
        if not isinstance(sc, dict):
            raise TypeError("not a JSON object")
        _ = [sc[k] for k in ("audio_samples", "audio_sample_rate", "fps")]  # the keys verify reads
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise AvstimError(f"{path}: not a stimulus sidecar ({exc.__class__.__name__}: {exc}); {fix}") from None
    if sc.get("format", FORMAT) != FORMAT:
        raise AvstimError(f"{path}: sidecar format {sc.get('format')!r} is not {FORMAT!r} (another avstim version); "
                          f"{fix}")
    return sc
