"""Parameter vectors: stable names, pack/unpack round trips, and subset selection."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics import (
    PARAMETER_NAMES,
    geometry_from_vector,
    load_geometry,
    parameter_sigmas,
    parameter_vector,
    select_parameters,
)
from tests.helpers import DEFAULT_GEOMETRY

GEOMETRY = load_geometry(DEFAULT_GEOMETRY)


def test_names_are_stable_and_ordered_per_leg() -> None:
    assert len(PARAMETER_NAMES) == 48
    assert PARAMETER_NAMES[:8] == ("leg1.base.x", "leg1.base.y", "leg1.base.z", "leg1.platform.x",
                                   "leg1.platform.y", "leg1.platform.z", "leg1.offset", "leg1.scale")
    assert PARAMETER_NAMES[-1] == "leg6.scale"


def test_pack_unpack_round_trips_exactly() -> None:
    vector = parameter_vector(GEOMETRY) + np.random.default_rng(1).normal(size=48)
    geometry = geometry_from_vector(GEOMETRY, vector, name="perturbed")
    np.testing.assert_array_equal(parameter_vector(geometry), vector)
    assert geometry.name == "perturbed"
    assert geometry.platform[2, 1] == vector[2 * 8 + 4]
    assert geometry.scale[5] == vector[47]
    np.testing.assert_array_equal(geometry.stroke, GEOMETRY.stroke)


def test_models_and_named_subsets() -> None:
    assert select_parameters("48").sum() == 48
    mask42 = select_parameters("42")
    assert mask42.sum() == 42 and not any(mask42[[i * 8 + 7 for i in range(6)]])
    offsets = select_parameters("leg*.offset")
    assert [PARAMETER_NAMES[i] for i in np.flatnonzero(offsets)] == [f"leg{i}.offset" for i in range(1, 7)]
    mixed = select_parameters("leg3.base.*, leg1.scale")
    assert [PARAMETER_NAMES[i] for i in np.flatnonzero(mixed)] == ["leg1.scale", "leg3.base.x", "leg3.base.y",
                                                                   "leg3.base.z"]
    assert select_parameters(["leg2.offset"]).sum() == 1


def test_unknown_parameter_name_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"'leg7.offset' names no parameter.*leg3.offset"):
        select_parameters("leg7.offset")
    with pytest.raises(ValueError, match="empty"):
        select_parameters(" , ")


def test_prior_sigmas_follow_the_tolerance_table() -> None:
    sigmas = parameter_sigmas(GEOMETRY)
    assert sigmas[0] == GEOMETRY.tolerance.joint and sigmas[6] == GEOMETRY.tolerance.offset
    assert sigmas[7] == GEOMETRY.tolerance.scale
