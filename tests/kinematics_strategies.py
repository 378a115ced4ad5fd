"""Hypothesis strategies shared by the kinematics tests: poses across the default workspace."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from kinematics import Geometry


def workspace_poses(geometry: Geometry) -> st.SearchStrategy[np.ndarray]:
    """Poses (6,) in mm and rad drawn uniformly-ish from the workspace box, corners included."""
    axes = [st.floats(float(lo), float(hi), allow_nan=False) for lo, hi in
            zip(geometry.workspace_min, geometry.workspace_max, strict=True)]
    return st.tuples(*axes).map(lambda values: np.array(values, dtype=np.float64))
