"""Fixtures for the farm tests: a tiny 2x2x2 job (32x24 px, 1 spp, 0.4 s of real speech)
and one real Dask LocalCluster (2 worker processes x 1 thread) shared by the module."""

import hashlib
import shutil
from pathlib import Path

import pytest

JOB = """\
[job]
out = "out"
width = 32
height = 24
spp = 1
chunk_frames = {chunk}
face_method = "linear"
head_method = "linear"

[[stimulus]]
id = "arctic"
audio = "speech.wav"

[conditions]
head = ["from_f0", "none"]
snr_db = [inf, 0]
av_offset_ms = [0, 120]
"""


def make_job(root: Path, arctic, *, chunk: int = 4, text: str | None = None) -> Path:
    import soundfile as sf

    root.mkdir(parents=True, exist_ok=True)
    x, sr = sf.read(arctic)
    sf.write(root / "speech.wav", x[int(0.5 * sr): int(0.9 * sr)], sr)
    job = root / "job.toml"
    job.write_text(text if text is not None else JOB.format(chunk=chunk))
    return job


class Pixels:
    """A frame's or video's sha256 plus what is needed to say how it differs."""

    def __init__(self, sha: str, pixels, audio_sha: str = ""):
        self.sha, self.pixels, self.audio_sha = sha, pixels, audio_sha

    def __eq__(self, other):
        return isinstance(other, Pixels) and self.sha == other.sha

    def __repr__(self):
        return f"Pixels({self.sha[:12]}, {self.pixels.shape})"


def assert_same_outputs(got: dict, ref: dict) -> None:
    """Every output must match the clean run's byte for byte (frames, videos, audio, stimulus
    lists, sidecars less their hashes).  On a pixel difference the message says which
    outputs differ and by how much."""
    import numpy as np

    assert set(got) == set(ref), sorted(set(got) ^ set(ref))
    other = [k for k in ref if not isinstance(ref[k], Pixels) and got[k] != ref[k]]
    assert other == [], other
    for k in ref:
        if isinstance(ref[k], Pixels):
            assert isinstance(got[k], Pixels) and got[k].audio_sha == ref[k].audio_sha, k
            assert got[k].pixels.shape == ref[k].pixels.shape, k
    pix = [k for k in ref if got[k] != ref[k]]
    worst = max((float(np.abs(got[k].pixels.astype(float) - ref[k].pixels.astype(float)).max()) for k in pix),
                default=0.0)
    assert pix == [], f"{len(pix)} of {len(ref)} outputs differ in pixels (max |d| {worst:.4g}): {pix[:4]}"


def _digest(p: Path):
    """sha256 of a file's bytes; EXR frames and videos as :class:`Pixels`."""
    sha = hashlib.sha256(p.read_bytes()).hexdigest()
    if p.suffix == ".exr":
        from render.exr import read_exr

        img = read_exr(p)
        return Pixels(sha, img[0] if isinstance(img, tuple) else img)
    if p.suffix in (".mp4", ".mkv", ".mov"):
        import av
        import numpy as np

        with av.open(str(p)) as c:
            frames = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
        with av.open(str(p)) as c:
            pcm = np.concatenate([f.to_ndarray().ravel() for f in c.decode(audio=0)])
        return Pixels(sha, frames, hashlib.sha256(pcm.tobytes()).hexdigest())
    if p.name == "stimuli.csv":
        import csv
        import io
        import json

        rows = list(csv.DictReader(io.StringIO(p.read_text())))
        table = [{k: v for k, v in r.items() if k != "sha256"} for r in rows]
        return hashlib.sha256(json.dumps(table).encode()).hexdigest()
    if p.suffix == ".json":
        import json

        d = json.loads(p.read_text())
        d.pop("outputs", None)
        d.pop("frame_sha256", None)
        d.pop("clipped_fraction_max", None)
        d.pop("clipped_fraction_mean", None)
        d.pop("shadow_clipped_fraction_max", None)
        d.pop("shadow_clipped_fraction_mean", None)
        for s in d.get("stimuli", []):
            s.pop("sha256", None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    return sha


def output_hashes(out: Path) -> dict:
    """A digest of every output file (the manifest's line order and the lock excluded)."""
    return {str(p.relative_to(out)): _digest(p)
            for p in sorted(out.rglob("*")) if p.is_file() and p.name not in ("manifest.jsonl", ".lock")}


@pytest.fixture(scope="session")
def cluster_client():
    from distributed import Client, LocalCluster

    env = {"AVSTIM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, env=env, dashboard_address=":0")
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()


@pytest.fixture(scope="session")
def reference(tmp_path_factory, arctic, cluster_client):
    """A clean run of the 2x2x2 job: (job path, summary, output hashes)."""
    from render.farm.runner import run_job

    root = tmp_path_factory.mktemp("reference")
    job = make_job(root, arctic)
    summary = run_job(job, client=cluster_client)
    return job, summary, output_hashes(root / "out")


def copy_job(src_job: Path, dst: Path) -> Path:
    shutil.copytree(src_job.parent, dst)
    return dst / "job.toml"


@pytest.fixture
def farm():
    """Helpers: ``farm.make_job(root, arctic, chunk=, text=)``, ``farm.output_hashes(out)``,
    ``farm.copy_job(job, dst)``, ``farm.own_lines(stderr)``."""
    import types

    return types.SimpleNamespace(make_job=make_job, output_hashes=output_hashes, copy_job=copy_job,
                                 assert_same=assert_same_outputs, JOB=JOB, own_lines=own_lines)


VOICE_WARNING = "voice outside the models' training range"


def own_lines(stderr: str) -> list[str]:
    """The stderr lines of a run but the estimator's voice warning (estimation.voice: the ARCTIC test
    audio reads as outside the training talker's range), which every job on it logs once per utterance."""
    return [ln for ln in stderr.strip().splitlines() if VOICE_WARNING not in ln]
