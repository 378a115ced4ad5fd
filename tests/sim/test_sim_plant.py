"""The plant: hidden true geometry within tolerance, servo leg dynamics, rigid CMM frame, truth file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import kinematics
from sim_backend.plant import Plant, PlantConfig
from sim_backend.simulator import SimError, Simulator


@pytest.fixture(scope="module")
def nominal() -> kinematics.Geometry:
    return kinematics.load_geometry(kinematics.default_geometry_path())


def test_true_geometry_is_seeded_and_within_tolerance(nominal: kinematics.Geometry) -> None:
    a, b, c = Plant(nominal, seed=5), Plant(nominal, seed=5), Plant(nominal, seed=6)
    tol = nominal.tolerance
    g = a.true_geometry
    np.testing.assert_array_equal(g.base, b.true_geometry.base)
    assert not np.allclose(g.base, c.true_geometry.base)
    assert np.all(np.abs(g.base - nominal.base) <= tol.joint)
    assert np.all(np.abs(g.platform - nominal.platform) <= tol.joint)
    assert np.all(np.abs(g.offset - nominal.offset) <= tol.offset)
    assert np.all(np.abs(g.scale - nominal.scale) <= tol.scale) and np.all(g.scale != nominal.scale)
    # the true pose is FK of the true geometry: IK gives the plant's readings back
    np.testing.assert_allclose(kinematics.readings_from_poses(g, a.true_pose())[0], a.true_readings(), atol=1e-7)


def test_leg_is_a_rate_limited_second_order_servo_with_end_stops(nominal: kinematics.Geometry) -> None:
    p = Plant(nominal, seed=1, config=PlantConfig(bandwidth_hz=15.0, max_speed_mm_s=250.0))
    x0 = p.position[0]
    p.servo_on[0] = True
    p.target[0] = x0 + 10.0
    p.advance(10_000_000)  # 10 ms
    assert 0.0 < p.position[0] - x0 < 5.0
    p.advance(300_000_000)
    assert p.position[0] == pytest.approx(x0 + 10.0, abs=1e-6)
    p.target[0] = x0 + 210.0  # far: speed limited
    p.advance(500_000_000)  # 0.2 s later
    assert 40.0 < p.position[0] - (x0 + 10.0) <= 250.0 * 0.2 + 1e-6
    assert max(abs(v) for v in p.velocity) == pytest.approx(250.0)
    p.target[0] = p.stroke[0][1] + 50.0  # beyond the end stop (a drive would clamp; the plant stops anyway)
    p.advance(10_000_000_000)
    assert p.position[0] == p.stroke[0][1]
    p.servo_on[0] = False  # valve closed: hydraulically locked
    p.target[0] = x0
    p.advance(11_000_000_000)
    assert p.position[0] == p.stroke[0][1] and p.velocity[0] == 0.0


def test_cmm_frame_is_rigid_and_balls_follow_the_pose(nominal: kinematics.Geometry) -> None:
    p = Plant(nominal, seed=2)
    balls = p.ball_coordinates(noise=False)
    assert sorted(balls) == ["B1", "B2", "B3", "B4", "P1", "P2", "P3", "P4"]
    base_cmm = np.array([balls[f"B{k}"] for k in range(1, 5)])
    d_cmm = np.linalg.norm(base_cmm[:, None] - base_cmm[None], axis=2)
    d_base = np.linalg.norm(nominal.balls_base[:, None] - nominal.balls_base[None], axis=2)
    np.testing.assert_allclose(d_cmm, d_base, atol=1e-9)
    assert np.linalg.norm(p.cmm_translation) > 10.0  # not the base frame
    noisy = p.ball_coordinates()
    err = np.array([noisy[k] - balls[k] for k in balls])
    assert 0.0 < np.abs(err).max() < 6 * p.config.cmm_noise_mm


def test_truth_file_round_trips_and_bad_transport_is_refused(tmp_path: Path) -> None:
    truth = tmp_path / "truth.toml"
    with Simulator(transport="virtual", channel="plant-truth", seed=9, truth_path=str(truth)) as sim:
        loaded = kinematics.load_geometry(truth)
        np.testing.assert_allclose(loaded.base, sim.true_geometry.base, atol=1e-6)
        np.testing.assert_allclose(loaded.scale, sim.true_geometry.scale, atol=1e-9)
        ep = sim.endpoints()
        assert ep["can_interface"] == "virtual" and ep["can_channel"] == "plant-truth"
        assert ep["cmm_port"].startswith("/dev/")
    with pytest.raises(SimError, match="choose one of virtual, slcan, socketcan"):
        Simulator(transport="usb")
