"""Shared fixtures, the test tiers, and the leak checks (every test is checked for leaked threads and buses).

Tiers (markers, set here so every module gets them the same way):
- `unit`: pure functions and in-process objects; the default;
- `rig`: a simulator behind a real transport (the `rig` fixture, a sim process, a pty);
- `slow`: whole campaigns, the demo, lint and type checks, subprocess CLI runs, the reliability suites: the
  tests over ~1 s on two cores; and the socketcan tests, which run in a guest under emulation where the
  host has no vcan0.
`python3 -m pytest -m "not slow"` is the fast tier; plain `python3 -m pytest` runs everything (CI).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty
import weakref
from collections.abc import Iterator
from typing import Any

import can
import pytest

pytest_plugins = ["tests.socketcan_plugin"]  # socketcan tests on vcan0 here or in a qemu guest

# node ids (or their prefixes) of the slow tier; keep it to the tests that take seconds, and add new ones here
SLOW_TESTS = (
    "tests/hil/test_hil_cli.py::test_demo_writes_every_promised_file",
    "tests/hil/test_hil_rig_cli.py::",
    "tests/hil/test_hil_bus_load.py::test_a_run_logs_the_computed_and_the_measured_load_of_its_bus",
    "tests/hil/test_hil_cli.py::test_run_export_and_calibrate_from_the_log",
    "tests/hil/test_hil_cli.py::test_sigint_stops_the_platform_and_closes_the_log",
    "tests/hil/test_hil_campaign.py::",
    "tests/reliability/test_reliability_resume.py::",
    "tests/reliability/test_reliability_files.py::test_outputs_are_whole_even_when_the_writer_is_killed_mid_write",
    "tests/project/test_lint.py::",
    "tests/calibration/test_calibration_cli.py::test_calibrate_writes_a_geometry_closer_to_the_truth",
    "tests/calibration/test_calibration_study.py::test_jobs_do_not_change_the_numbers",
    "tests/sim/test_sim_cli.py::",
    "tests/project/test_install.py::",
    "tests/project/test_user_files.py::test_sigterm",
    "tests/hil/test_hil_live.py::",
    "tests/drivers/test_devices_campaign.py::",
    "tests/reliability/test_reliability_faults.py::",
    "tests/reliability/test_reliability_loop_frames.py::test_the_cycle_sends_the_heartbeat_at_its_period_and_a_stalled",
    "tests/reliability/test_reliability_loop_frames.py::test_the_heartbeat_goes_back_to_the_thread_when_the_loop_ends",
    "tests/reliability/test_reliability_limits.py::test_random_targets_through_the_controller",
    "tests/kinematics/test_kinematics_cli.py::",
    "tests/drivers/test_devices_layouts.py::test_stewart_sim_impersonates",
    "tests/drivers/test_drivers_watchdog.py::test_the_watchdog_stops_the_drives_when_the_controller_falls_silent",
    "tests/reliability/test_reliability_logs.py::",
    "tests/reliability/test_reliability_cmm.py::test_faults_of_the_simulated_cmm_are_rejected_counted_and_retried",
    "tests/hil/test_hil_controller.py::test_a_simulator_process_stopped_mid_move",
    "tests/outside_rig/test_outside_rig.py::",  # a campaign over udp_multicast against the outside rig's process
    "tests/outside_rig/test_outside_rig_devices.py::test_canopen_as_master_steps_the_outside_drive",
    # over a second each in the fast tier (docs/testing.md), where the same property has no cheaper proof
    "tests/calibration/test_calibration_identify.py::test_validation_position_error_reaches_the_cramer_rao_floor",
    "tests/calibration/test_calibration_identify.py::test_noise_without_covariances_is_estimated_and_sigma_follows_it",
    "tests/calibration/test_calibration_identify.py::test_prior_keeps_poorly_observable_parameters_near_nominal",
    "tests/calibration/test_calibration_noise.py::test_recovery_reaches_the_floor_whatever_noise_is_stated",
    "tests/calibration/test_calibration_noise.py::test_calibrate_prints_the_estimated_ball_noise_within_20_percent",
    "tests/calibration/test_calibration_cli.py::test_malformed_samples_fail_cleanly_and_write_nothing",
    "tests/calibration/test_calibration_cli.py::test_too_few_samples_and_custom_models_in_process",
    "tests/calibration/test_calibration_study.py::test_small_study_beats_the_paper_and_tracks_the_floor",
    "tests/hil/test_hil_logwriter.py::test_the_log_survives_a_sigkill_of_the_control_process_with_its_footer",
    "tests/hil/test_hil_logwriter.py::test_the_recorder_ends_each_cycle_on_the_writer_and_a_paced_drain_falls_back",
    "tests/hil/test_hil_logwriter.py::test_the_loop_paces_the_hand_over_at_its_cycle_ends_once_per_drain_interval",
    "tests/project/test_user_files.py::test_a_bad_input_in_a_subprocess_prints_no_traceback",
    "tests/project/test_user_files.py::test_every_bad_input_gets_one_error_line_and_no_traceback",
    "tests/reliability/test_reliability_files.py::test_a_poses_plan_in_the_wrong_units_is_refused_before_anything",
    "tests/reliability/test_reliability_limits.py::test_a_new_target_while_moving_is_refused_and_nothing_jumps",
    "tests/cmm/test_cmm_cli.py::test_sigterm_mid_measurement_still_ends_the_session",
    "tests/cmm/test_cmm_cli.py::test_stewart_sim_cmm_ipp_serves_the_hidden_truth_to_stewart_cmm_measure",
    "tests/cmm/test_ipp_campaign.py::",
    "tests/calibration/test_design_accuracy.py::test_poses_criterion_on_the_command_line",
    "tests/drivers/test_devices_layouts.py::test_each_layout_reads_the_true_legs_after_the_hosts_start_up",
    "tests/calibration/test_calibration_validate.py::test_cross_validation_reports_nominal_42_and_48_with_improvements",
    "tests/hil/test_hil_logwriter.py::test_writer_process_round_trip_and_bad_payloads_cost_only_themselves",
    "tests/calibration/test_calibration_study.py::test_a_precision_rig_gets_levels_scaled_to_its_stroke",
    "tests/cmm/test_ipp_client_wire.py::test_tags_are_five_digits_unique_and_one_transaction_at_a_time",
    "tests/hil/test_hil_cycle.py::test_cycle_by_cycle_six_silent_encoders_while_on_time_are_held_through_then_a_device_fault",
    "tests/calibration/test_calibration_identify.py::test_robust_loss_names_and_down_weights_the_outliers",
    "tests/drivers/test_drivers_cia408_startup.py::test_bad_drive_input_gets_one_line_that_names_the_object",
    "tests/drivers/test_drivers_cia408_startup.py::test_a_drive_that_does_not_reach_active_names_the_leg_its_state",
    "tests/follow/test_follow_cycle.py::test_cycle_by_cycle_a_host_stall_while_following_holds_then_follows_again",
    "tests/follow/test_follow_cycle.py::test_cycle_by_cycle_a_jump_in_the_stream_is_followed_within_the_leg_rate",
    "tests/calibration/test_accuracy_cli.py::test_accuracy_writes_the_map_summary_and_figure",
    "tests/drivers/test_drivers_cia408_startup.py::test_the_host_configures_a_vendor_drive_and_drives_it_through_its",
    "tests/drivers/test_drivers_cia408_startup.py::test_a_sensor_whose_tpdo_starts_with_a_dummy_byte_is_read_right",
    "tests/hil/test_hil_cycle.py::test_cycle_by_cycle_six_silent_encoders_mid_move_brake_it_to_rest_then_it_resumes",
    "tests/reliability/test_reliability_cmm.py::test_a_silent_instrument_times_out_on_time_and_shows_as_unavailable",
    "tests/follow/test_follow_cli.py::",
    "tests/sim/test_sim_two_buses.py::test_a_two_bus_campaign_at_1_khz_over_slcan_logs_the_load_of_both_buses",
    "tests/sim/test_sim_wire_runs.py::",
)
# The controller and the simulated hardware against a simulator that runs in real time (legs that move at their
# speed, waits for settling): seconds of wall clock per module, so the slow tier's. The fast tier keeps the
# cycle-by-cycle tests (tests/hil/test_hil_cycle.py), which step the same controller and simulator cycle by cycle.
REAL_TIME_RIG_MODULES = ("tests/hil/test_hil_controller.py", "tests/sim/test_sim_hardware.py",
                         "tests/sim/test_sim_two_buses.py")
RIG_MODULES = ("tests/sim/test_sim_hardware.py", "tests/hil/test_hil_cycle.py", "tests/hil/test_hil_controller.py",
               "tests/hil/test_hil_campaign.py", "tests/drivers/test_devices_campaign.py", "tests/sim/test_sim_cli.py",
               "tests/reliability/test_reliability_faults.py", "tests/reliability/test_reliability_resume.py",
               "tests/follow/test_follow_cycle.py", "tests/sim/test_sim_two_buses.py",
               "tests/sim/test_sim_wire_runs.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Give every test its tier: slow by SLOW_TESTS, rig by fixture or module, unit otherwise."""
    for item in items:
        node = item.nodeid
        callspec = getattr(item, "callspec", None)
        socketcan = item.get_closest_marker("socketcan") is not None or (
            callspec is not None and callspec.params.get("rig") == "socketcan")
        # the fast tier proves a rig test on the in-process simulator; the run against a separate sim process
        # over slcan on a pty (a second interpreter to start, real-time waits) is the slow tier's
        separate_process = callspec is not None and callspec.params.get("rig") == "slcan-process"
        if node.startswith(SLOW_TESTS) or node.startswith(REAL_TIME_RIG_MODULES) or socketcan or separate_process:
            item.add_marker(pytest.mark.slow)
        if "rig" in getattr(item, "fixturenames", ()) or node.startswith(RIG_MODULES):
            item.add_marker(pytest.mark.rig)
        elif not node.startswith(SLOW_TESTS):
            item.add_marker(pytest.mark.unit)


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Fail a test that leaves a thread of its own running (a notifier, a sim, a log writer)."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive() and not t.daemon]
        leaked += [t for t in threading.enumerate()
                   if t not in before and t.is_alive() and t.name.startswith(("stewart-", "can-", "sim-"))]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked, f"test left threads running: {[t.name for t in leaked]}"


_BUSES: weakref.WeakSet[can.BusABC] = weakref.WeakSet()
_bus_init = can.BusABC.__init__


def _registering_init(self: can.BusABC, *args: Any, **kwargs: Any) -> None:
    _bus_init(self, *args, **kwargs)
    _BUSES.add(self)


can.BusABC.__init__ = _registering_init  # type: ignore[method-assign]  # records every real bus opened


@pytest.fixture(autouse=True)
def no_leaked_buses() -> Iterator[None]:
    """Fail a test that leaves a CAN bus open (every python-can bus registers itself above)."""
    before = {id(b) for b in _BUSES if not b._is_shutdown}
    yield
    leaked = [b for b in list(_BUSES) if not b._is_shutdown and id(b) not in before]
    for bus in leaked:
        bus.shutdown()
    assert not leaked, f"test left CAN buses open: {[f'{type(b).__name__}({b.channel_info})' for b in leaked]}"


@pytest.fixture(scope="module", params=["virtual", "slcan-process"])
def rig(request: pytest.FixtureRequest) -> Iterator[Any]:
    """One running simulator per transport (tests.transports.RIGS), shared by a module's tests."""
    from tests.transports import RIGS

    running = RIGS[request.param]()
    try:
        yield running
    finally:
        running.close()


@pytest.fixture
def pty() -> Iterator[tuple[int, str]]:
    """A raw pty: (master fd the test writes as the instrument, slave path the driver opens)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    try:
        yield master, os.ttyname(slave)
    finally:
        for fd in (master, slave):
            with contextlib.suppress(OSError):
                os.close(fd)
