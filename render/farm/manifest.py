"""The job manifest: JSON lines of finished frames and stimuli, with sha256.

Only the driver writes it: one line per finished item, flushed and fsync'ed, so a killed
driver loses at most the line it was writing.  On open, the valid records are read (a
torn last line is dropped), the latest record per item wins, and the file is rewritten
compactly (temp file + ``os.replace``), with the mode of the job's other
outputs (``0o666 & ~umask``).

Records::

    {"kind": "frame", "unit": U, "frame": i, "path": "frames/U/000000.exr",
     "sha256": ..., "inputs": UNIT_INPUTS_SHA, "variant": "llvm_ad_rgb", "threads": 1}
    {"kind": "stimulus", "id": S, "path": "stimuli/S.mp4", "sha256": ..., "sidecar": "stimuli/S.json",
     "sidecar_sha256": ..., "inputs": STIMULUS_INPUTS_SHA}
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path

from render.atomic import publish
from render.farm.plan import sha256_file

log = logging.getLogger(__name__)


def _key(rec: dict) -> tuple:
    return ("frame", rec["unit"], int(rec["frame"])) if rec["kind"] == "frame" else ("stimulus", rec["id"])


class Manifest:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.records: dict[tuple, dict] = {}
        dropped = 0
        if self.path.is_file():
            for line in self.path.read_text(errors="replace").splitlines():
                try:
                    rec = json.loads(line)
                    self.records[_key(rec)] = rec
                except (ValueError, KeyError, TypeError):
                    dropped += 1
        if dropped:
            log.warning("%s: dropped %d unreadable line(s) (a run was interrupted while writing)", self.path, dropped)
        self._compact()
        self._f = open(self.path, "a", encoding="utf-8")

    def _compact(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".jsonl", dir=self.path.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            for rec in self.records.values():
                f.write(json.dumps(rec, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
        publish(tmp, self.path)  # the mode of every other output (0o666 & ~umask), not mkstemp's 0600

    def add(self, rec: dict) -> None:
        self.records[_key(rec)] = rec
        self._f.write(json.dumps(rec, sort_keys=True) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()

    def frame_ok(self, root: Path, unit: str, frame: int, inputs: str) -> str | None:
        """The frame's sha256 if the manifest has it for these inputs and the file matches."""
        rec = self.records.get(("frame", unit, int(frame)))
        if rec is None or rec.get("inputs") != inputs:
            return None
        p = root / rec["path"]
        try:
            return rec["sha256"] if sha256_file(p) == rec["sha256"] else None
        except OSError:
            return None

    def stimulus_ok(self, root: Path, sid: str, inputs: str) -> dict | None:
        rec = self.records.get(("stimulus", sid))
        if rec is None or rec.get("inputs") != inputs:
            return None
        try:
            if sha256_file(root / rec["path"]) != rec["sha256"]:
                return None
            if sha256_file(root / rec["sidecar"]) != rec["sidecar_sha256"]:
                return None
            side = root / rec["sidecar"]
            for name, sha in json.loads(side.read_text()).get("outputs", {}).items():  # e.g. <id>_mouth.csv
                if sha256_file(side.parent / name) != sha:
                    return None
        except (OSError, ValueError, AttributeError):
            return None
        return rec
