"""Shared fixtures for the render tests: a synthetic (but real, saved) face track, so that
the renderer's tests do not depend on the estimation models."""

import pytest

from render_helpers import save_track, synthetic_track


@pytest.fixture
def track_file(tmp_path, face):
    """A synthetic track covering 1.2 s at 25 fps (the speech_wav excerpt), saved as .npz."""
    return save_track(synthetic_track(face, 30), tmp_path / "track.npz")
