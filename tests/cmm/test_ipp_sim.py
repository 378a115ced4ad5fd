"""The simulator's I++ server holds the plant's tooling balls at their hidden true centres (CMM frame, offset
and turned from the base), and its rough frame guess is good enough to find the base balls."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.cmm import BallTarget, IppCMM
from hil.campaign import CampaignConfig, CampaignError, register_cmm
from hil.cli.run import cmm_guess
from kinematics import euler_from_matrices, transform_points
from sim_backend import SimConfig, SimError, Simulator, control_call


def test_the_base_balls_found_from_the_sims_rough_guess_are_the_hidden_truth() -> None:
    with Simulator(SimConfig(transport="virtual", channel="ipp-sim", seed=3, cmm="ipp")) as sim:
        info = sim.endpoints()
        guess = np.array(info["cmm_frame_guess"])
        pose = np.r_[guess[:3], np.radians(guess[3:])]
        rough = transform_points(pose, sim.nominal.balls_base)
        truth = sim.true_balls()
        assert 0.1 < max(np.linalg.norm(rough[k] - truth[f"B{k + 1}"]) for k in range(len(rough))) < 6.0
        assert np.linalg.norm(sim.plant.cmm_translation) > 100.0  # the CMM frame is not the base frame
        targets = {f"B{k + 1}": BallTarget(tuple(p), 10.0) for k, p in enumerate(rough)}
        assert control_call(sim, {"call": "ipp_fault", "kwargs": {"surface_not_found": 1}})["ok"]
        with IppCMM(info["cmm_port"]) as cmm:
            m = cmm.measure_balls(targets, wide=True)
        stats = control_call(sim, {"call": "ipp_stats"})["result"]
    assert m.missing == ()
    assert max(np.linalg.norm(m.balls[k] - truth[k]) for k in targets) < 0.005
    assert stats["violations"] == {} and stats["errors"] == {"1006": 1} and stats["sessions_ended"] == 1


def test_the_serial_sim_has_no_ipp_hooks() -> None:
    with Simulator(SimConfig(transport="virtual", channel="ipp-sim-serial", seed=3)) as sim:
        assert not sim.endpoints()["cmm_port"].startswith("ipp://")
        reply = control_call(sim, {"call": "ipp_fault", "kwargs": {"drop": 1}})
    assert not reply["ok"] and "--cmm ipp" in reply["error"]
    with pytest.raises(SimError, match="unknown CMM kind"):
        Simulator(SimConfig(cmm="laser"))


def test_registration_through_ipp_from_a_rough_frame_or_rough_base_balls(tmp_path: Path) -> None:
    with Simulator(SimConfig(transport="virtual", channel="ipp-register", seed=8, cmm="ipp")) as sim:
        info = sim.endpoints()
        guess = np.array(info["cmm_frame_guess"])
        pose = (*guess[:3], *np.radians(guess[3:]))
        true_pose = np.r_[sim.plant.cmm_translation, euler_from_matrices(sim.plant.cmm_rotation[None])[0]]
        rough = transform_points(np.array(pose), sim.nominal.balls_base)
        balls = tmp_path / "base.toml"
        balls.write_text("".join(f'[[ball]]\nid = "B{k + 1}"\ncentre_mm = [{p[0]}, {p[1]}, {p[2]}]\nradius_mm = 10\n'
                                 for k, p in enumerate(rough.tolist())))
        configs = [CampaignConfig(cmm_frame_guess=pose), CampaignConfig(**cmm_guess(str(balls), None)),
                   CampaignConfig(**cmm_guess(",".join(str(v) for v in guess), None))]
        with IppCMM(info["cmm_port"]) as cmm:
            fits = [register_cmm(cmm, sim.nominal, config) for config in configs]
            with pytest.raises(CampaignError, match="--cmm-frame"):
                register_cmm(cmm, sim.nominal, CampaignConfig())
        stats = sim.ipp_stats()
    for fit in fits:
        np.testing.assert_allclose(fit.pose[:3], true_pose[:3], atol=0.005)
        np.testing.assert_allclose(fit.pose[3:], true_pose[3:], atol=5e-6)
    assert stats["violations"] == {} and stats["sessions_ended"] == 1
