"""The accelerometer workflow's refusals say what to record."""

import numpy as np
import pytest

from spherecal.errors import InsufficientDataError
from spherecal.sensors import fit_accelerometer


def test_six_faces_once_each_says_what_to_add():
    """ArduPilot's accelcal (six faces, still once each): six pose means are exactly the six unknowns of the axis
    model; the refusal names the pose to add, not "only 6 usable readings"."""
    faces = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]) * 1.02 + 0.03
    rng = np.random.default_rng(0)
    x = np.repeat(faces, 200, axis=0) + rng.normal(0, 0.002, (1200, 3))
    with pytest.raises(InsufficientDataError, match="six faces of ArduPilot's accelerometer calibration.*least 7 poses"):
        fit_accelerometer(x, units="g", fs=100)
    # each face twice (picked up in between): twelve poses, fitted
    x2 = np.concatenate([x, np.repeat(faces, 200, axis=0) + rng.normal(0, 0.002, (1200, 3))])
    cal = fit_accelerometer(x2, units="g", fs=100)
    assert np.allclose(cal.offset, 0.03, atol=0.01)
