"""Our I++ client against the simulated I++ server over loopback TCP: centres recovered from hidden truths,
no protocol violation, faults cleared or reported, EndSession on every path."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from drivers.cmm import BallTarget, IppCMM, IppSettings
from drivers.errors import CMMError, CMMServerError
from sim_backend.ipp_machine import ProbeConfig
from sim_backend.ipp_server import IppServer

RNG = np.random.default_rng(26)
TRUTH = {f"B{k + 1}": RNG.uniform(-1500, 1500, 3) for k in range(4)}
TRUTH |= {f"P{k + 1}": RNG.uniform(-800, 800, 3) + np.array([0, 0, 1800.0]) for k in range(4)}


@pytest.fixture
def server() -> Iterator[IppServer]:
    with IppServer(lambda: {k: v.copy() for k, v in TRUTH.items()}, ProbeConfig(), seed=5) as srv:
        yield srv


def rough(error_mm: float = 3.0, seed: int = 1) -> dict[str, BallTarget]:
    rng = np.random.default_rng(seed)
    return {k: BallTarget(tuple(v + rng.uniform(-error_mm, error_mm, 3)), 10.0) for k, v in TRUTH.items()}


def test_centres_within_5_um_of_the_hidden_truth_without_a_violation(server: IppServer) -> None:
    with IppCMM(server.url) as cmm:
        m = cmm.measure_balls(rough(), wide=True)
    assert m.missing == () and set(m.balls) == set(TRUTH)
    errors = [np.linalg.norm(m.balls[k] - TRUTH[k]) for k in TRUTH]
    assert max(errors) < 0.005
    for fit in m.fits.values():
        assert fit.points == 5 and abs(fit.radius - 11.5) < 0.005 and fit.rms < 0.002
        assert 0.0005 < float(fit.sigma.max()) < 0.01
    assert server.violations == {} and server.stats.sessions_ended == 1
    assert len(m.probes) == 5 * len(TRUTH) == server.stats.points


def test_one_surface_not_found_is_cleared_and_the_point_retried(server: IppServer) -> None:
    server.inject(surface_not_found=1)
    with IppCMM(server.url) as cmm:
        m = cmm.measure_balls(rough(), wide=True)
    assert m.missing == () and [p.outcome for p in m.probes].count("1006") == 1
    assert server.stats.methods["ClearAllErrors"] == 2  # the session's and the one after the error
    assert server.stats.methods["PtMeas"] == 5 * len(TRUTH) + 1
    assert server.violations == {} and server.stats.sessions_ended == 1


def test_a_collision_stops_and_the_session_still_ends(server: IppServer) -> None:
    server.inject(collision=1)
    with IppCMM(server.url) as cmm, pytest.raises(CMMServerError, match=r"2504.*Collision"):
        cmm.measure_balls(rough(), wide=True)
    assert server.violations == {} and server.stats.sessions_ended == 1
    assert server.stats.methods["PtMeas"] == 1


def test_a_dropped_connection_reconnects_at_the_next_measurement(server: IppServer) -> None:
    server.inject(drop=1)
    with IppCMM(server.url, IppSettings(timeout_s=5.0)) as cmm:
        with pytest.raises(CMMError, match="closed the connection"):
            cmm.measure_balls(rough())
        assert not cmm.available
        m = cmm.measure_balls(rough())
        assert cmm.available and cmm.reconnects == 1 and m.missing == ()
    assert server.connections == 2 and server.stats.sessions_ended == 1 and server.violations == {}


def test_a_guess_too_far_off_reports_the_ball_missing(server: IppServer) -> None:
    targets = rough(0.0)
    targets["B1"] = BallTarget(tuple(TRUTH["B1"] + np.array([30.0, 0.0, 0.0])), 10.0)
    with IppCMM(server.url) as cmm:
        m = cmm.measure_balls(targets)
    assert m.missing == ("B1",) and len(m.balls) == len(TRUTH) - 1
    assert server.violations == {}
