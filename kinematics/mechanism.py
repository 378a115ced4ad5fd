"""Checks that a geometry is a working hexapod: six distinct legs, and a home pose that is reachable and not singular."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from kinematics.errors import GeometryError
from kinematics.geometry import Geometry
from kinematics.ik import inverse_kinematics
from kinematics.jacobian import scaled_condition

SAME_POINT_MM = 1e-3  # two joints closer than this are one joint
SINGULAR_CONDITION = 1e6  # scaled leg-Jacobian condition at home above which the platform is singular there

Fail = Callable[[str, str, str], GeometryError]


def check_mechanism(geometry: Geometry, fail: Fail) -> None:
    """GeometryError (via `fail(key, problem, fix)`) for duplicate legs, a home out of stroke or singular."""
    base, platform = geometry.base, geometry.platform
    for i in range(len(base)):
        for j in range(i + 1, len(base)):
            if (np.linalg.norm(base[i] - base[j]) < SAME_POINT_MM
                    and np.linalg.norm(platform[i] - platform[j]) < SAME_POINT_MM):
                raise fail(f"leg[{j + 1}]", f"legs {i + 1} and {j + 1} have the same base and platform joints, so "
                           "they are one leg twice", f"give leg {j + 1} its own joint centres (docs/geometry.md)")
    home = inverse_kinematics(geometry, geometry.home)
    lengths, readings, stroke = home.lengths[0], home.readings[0], geometry.stroke
    if np.any(lengths < SAME_POINT_MM):
        leg = int(np.argmin(lengths)) + 1
        raise fail(f"leg[{leg}]", f"leg {leg} has zero length at home", "check its base and platform joints")
    outside = np.flatnonzero(~home.within_stroke[0])
    if outside.size:
        shown = ", ".join(f"leg {i + 1} reads {readings[i]:.1f} mm, stroke [{stroke[i, 0]:g}, {stroke[i, 1]:g}]"
                          for i in outside)
        raise fail("workspace.home", f"the home pose is outside the stroke: {shown}",
                   "move home, or correct the offsets and strokes of those legs")
    condition = scaled_condition(geometry, geometry.home)
    if not np.isfinite(condition) or condition > SINGULAR_CONDITION:
        raise fail("leg", f"the platform is singular at home (leg Jacobian condition {condition:.3g}): the six "
                   "legs do not hold it in all six directions", "spread the joints as docs/geometry.md shows")
