"""pytest plugin: the socketcan tests run for real, on this host's vcan0 or in a guest (tests/vcan_guest.py).

A socketcan test is one parametrised with `rig=socketcan` or marked `socketcan`. Where this host has vcan0
they run here. Where it has not but the guest tools are installed, the session boots ONE guest before the
first test, runs exactly the selected socketcan tests there while the host's tests run (qemu at the lowest
CPU priority), and each of them reports the guest's outcome here (a guest that did not boot is an error that
says why). Without either they skip with the fix.
Inside the guest (`STEWART_VCAN_GUEST=1`) they run directly on vcan0 and their reports go to a JSON file.
`STEWART_SOCKETCAN_GUEST=0` turns the guest off; `=first` runs it alone, before the host's tests. Python in the
emulated guest runs 11-29x slower than on the host: the tests take their loop rate, motion speed and bounds in
seconds from its measured timing factor (tests.guest_timing.scaled_config, scaled_s).
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from _pytest.reports import TestReport

from tests import guest_timing, vcan_guest

MODE_KEY = pytest.StashKey[str]()
STATE_KEY = pytest.StashKey[dict[str, Any]]()


def is_socketcan(item: pytest.Item) -> bool:
    """A test that needs socketcan/vcan0."""
    callspec = getattr(item, "callspec", None)
    return (callspec is not None and callspec.params.get("rig") == "socketcan") or \
        item.get_closest_marker("socketcan") is not None


def _mode() -> tuple[str, str]:
    """("here" | "guest" | "skip", why)."""
    if guest_timing.inside_guest():
        return "here", "inside the guest, on its vcan0 and vcan1"
    missing = vcan_guest.missing_vcan()
    if not missing:
        return "here", f"this host's {' and '.join(vcan_guest.CHANNELS)}"
    lacks = f"this host has no {' or '.join(missing)}"
    if os.environ.get(vcan_guest.ENV_DISABLE) == "0":
        return "skip", (f"{lacks} and the guest is off ({vcan_guest.ENV_DISABLE}=0); "
                        f"fix: {vcan_guest.INSTALL_HINT}")
    tools = vcan_guest.find_tools()
    if tools.ok:
        return "guest", f"a qemu guest with kernel {tools.version} ({lacks})"
    return "skip", (f"{lacks}, and no guest: missing {'; '.join(tools.missing)}. "
                    f"Fix: {vcan_guest.INSTALL_HINT}")


def pytest_configure(config: pytest.Config) -> None:
    """Decide where the socketcan tests run; inside the guest, measure the slowdown against the host."""
    mode, why = _mode()
    config.stash[MODE_KEY] = mode
    config.stash[STATE_KEY] = {"why": why, "items": [], "run": None, "error": None}
    if guest_timing.inside_guest() and os.environ.get(vcan_guest.ENV_REPORT):
        host = float(os.environ.get(guest_timing.ENV_HOST_WORKLOAD, "0") or 0)
        factor = guest_timing.workload_seconds() / host if host > 0 else 1.0
        os.environ[guest_timing.ENV_FACTOR] = f"{max(1.0, factor):.2f}"
        config.pluginmanager.register(GuestReporter(Path(os.environ[vcan_guest.ENV_REPORT])), "stewart-guest-report")


def pytest_report_header(config: pytest.Config) -> str:
    """Where the socketcan tests run."""
    state = config.stash[STATE_KEY]
    factor = f", timing factor {guest_timing.timing_factor():.1f}" if guest_timing.inside_guest() else ""
    return f"socketcan: {config.stash[MODE_KEY]} ({state['why']}){factor}"


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the socketcan tests; skip them when there is neither vcan0 nor a guest."""
    mode, state = config.stash[MODE_KEY], config.stash[STATE_KEY]
    for item in items:
        if not is_socketcan(item):
            continue
        item.add_marker(pytest.mark.socketcan)
        if mode == "skip":
            item.add_marker(pytest.mark.skip(reason=f"socketcan: {state['why']}"))
        elif mode == "guest":
            state["items"].append(item)


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtestloop(session: pytest.Session) -> Any:
    """Boot the guest once, before the first test, for all the selected socketcan tests. It runs beside the
    host's tests, at the lowest CPU priority (GUEST_NICE): they take little CPU (the campaigns wait on moving
    legs in real time), and the guest's tests take their bounds from the timing factor they measure."""
    state = session.config.stash[STATE_KEY]
    if state["items"] and not session.config.option.collectonly:
        first = _guest_first()
        _start_guest(session.config, state, first)
        if first:
            _await_guest(session.config, state)
    try:
        return (yield)
    finally:
        _end_guest(state)


GUEST_NICE = 19
# Other processes keeping more CPUs than this busy would starve a guest at nice 19 (seen: one busy loop beside the
# suite, vcan0 up after 59-89 s instead of 15 s, and the guest's campaign timed out): then it runs first, alone.
BUSY_CORES_FIRST = 0.5


def _guest_first() -> str:
    """Why the guest runs alone before the host's tests, or "" when it runs beside them."""
    if os.environ.get(vcan_guest.ENV_DISABLE) == "first":
        return f"{vcan_guest.ENV_DISABLE}=first"
    busy = guest_timing.busy_cores()
    if busy is not None and busy > BUSY_CORES_FIRST:
        return f"{busy:.1f} CPUs busy with other work"
    return ""


def _start_guest(config: pytest.Config, state: dict[str, Any], first: str) -> None:
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    nodeids = [item.nodeid for item in state["items"]]
    if reporter is not None:
        when = f"before the host's tests ({first})" if first else "beside the host's tests"
        reporter.write_line(f"socketcan: {len(nodeids)} tests in {state['why']}, {when} ...")
    # a generous bound on the whole guest: boot, numba compiles for its CPU, ~1 min per test under TCG
    timeout_s = min(4 * 3600.0, 600.0 + 180.0 * len(nodeids))
    host_workload = guest_timing.workload_seconds()  # here, before the host's tests load this machine
    background = vcan_guest.Background(nice=0 if first else GUEST_NICE)
    start = time.monotonic()

    def run() -> None:
        try:
            state["run"] = vcan_guest.run_pytest_in_guest(["--rootdir", str(config.rootpath), *nodeids],
                                                          timeout_s=timeout_s, host_workload=host_workload,
                                                          background=background)
        except Exception as exc:  # reported on every socketcan test, never lost in the thread
            state["error"] = f"{type(exc).__name__}: {exc}" if not isinstance(exc, vcan_guest.GuestError) else str(exc)
        state["wall_s"] = time.monotonic() - start

    state["background"] = background
    state["thread"] = threading.Thread(target=run, name="socketcan-guest", daemon=True)
    state["thread"].start()


def _await_guest(config: pytest.Config, state: dict[str, Any]) -> None:
    """Wait for the guest's tests (once), then say how it went."""
    thread = state.get("thread")
    if thread is None:
        return
    thread.join()
    state["thread"] = None
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line("")
        reporter.write_line(_summary(state))


def _end_guest(state: dict[str, Any]) -> None:
    """At the session's end: a guest still running (the session stopped early) is powered off."""
    thread = state.get("thread")
    if thread is not None and thread.is_alive():
        state["background"].cancelled.set()
        thread.join(timeout=30.0)


def _summary(state: dict[str, Any]) -> str:
    run = state["run"]
    if run is None:
        return f"socketcan guest failed after {state.get('wall_s', 0):.0f} s: {state['error'][:300]}"
    return (f"socketcan guest: {run.guest.accel}, vcan0 up after {run.guest.boot_s:.1f} s, tests {run.tests_s:.1f} s, "
            f"{state['wall_s']:.1f} s in all, timing factor {run.factor:.1f}, pytest exit {run.guest.returncode}; "
            f"log {run.guest.folder / 'command.log'}")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> bool | None:
    """A socketcan test run in the guest: report the guest's outcome here instead of running it."""
    state = item.config.stash[STATE_KEY]
    if item.config.stash[MODE_KEY] != "guest" or not is_socketcan(item) or item not in state["items"]:
        return None  # not sent to the guest (a real-time-only test): pytest's own protocol skips it
    _await_guest(item.config, state)
    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    for report in _reports_for(item, state):
        item.ihook.pytest_runtest_logreport(report=report)
    item.session._setupstate.teardown_exact(nextitem)  # what the skipped teardown phase would have done
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True


def _report(item: pytest.Item, when: Any, outcome: Any, longrepr: Any, duration: float = 0.0,
            sections: list[tuple[str, str]] | None = None) -> TestReport:
    """A report of `item` built from the guest's (when: setup/call/teardown; outcome: passed/failed/skipped)."""
    return TestReport(item.nodeid, item.location, dict.fromkeys(item.keywords, 1), outcome, longrepr,
                      when, sections or [], duration, 0.0, 0.0, [])


def _reports_for(item: pytest.Item, state: dict[str, Any]) -> list[TestReport]:
    run = state["run"]
    if run is None:
        return [_report(item, "setup", "failed", f"the socketcan guest did not run: {state['error']}"),
                _report(item, "teardown", "passed", None)]
    entries = run.reports.get(item.nodeid)
    if not entries:
        why = (f"not run in the guest (its pytest exit {run.guest.returncode}); its output ends:\n"
               + run.guest.log[-3000:])
        return [_report(item, "setup", "failed", why), _report(item, "teardown", "passed", None)]
    out = []
    for e in entries:
        longrepr: Any = None
        if e["outcome"] == "failed":
            longrepr = f"[in the guest, timing factor {run.factor:.1f}]\n{e['longrepr']}"
        elif e["outcome"] == "skipped":
            longrepr = (str(item.path), (item.location[1] or 0) + 1, f"in the guest: {e['longrepr']}")
        sections = [(f"{name} (guest)", text) for name, text in e.get("sections", [])]
        out.append(_report(item, e["when"], e["outcome"], longrepr, e["duration"], sections))
    return out


@pytest.fixture
def timing_factor() -> float:
    """How many times slower than the host this runs (the guest's measured factor; 1.0 off the guest)."""
    return guest_timing.timing_factor()


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    """One line: where the socketcan tests ran and how they ended (the CI log shows them passed)."""
    counts: dict[str, int] = {}
    for outcome in ("passed", "failed", "error", "skipped"):
        for report in terminalreporter.stats.get(outcome, []):
            if getattr(report, "when", "call") in ("call", "setup") and "socketcan" in getattr(report, "keywords", {}):
                if outcome == "passed" and report.when != "call":
                    continue
                counts[outcome] = counts.get(outcome, 0) + 1
    if not counts:
        return
    state = config.stash[STATE_KEY]
    where = _summary(state) if state.get("run") or state.get("error") else state["why"]
    terminalreporter.write_line("socketcan tests: " + ", ".join(f"{n} {k}" for k, n in counts.items())
                                + f" ({config.stash[MODE_KEY]}: {where})")


class GuestReporter:
    """Inside the guest: every test report, as JSON, for the host session to read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.reports: list[dict[str, Any]] = []
        self.start = time.monotonic()

    def pytest_runtest_logreport(self, report: TestReport) -> None:
        """Keep what the host needs to report the same outcome."""
        if report.skipped and isinstance(report.longrepr, tuple):
            text = str(report.longrepr[2])
        else:
            text = report.longreprtext
        self.reports.append({"nodeid": report.nodeid, "when": report.when, "outcome": report.outcome,
                             "longrepr": text, "duration": report.duration,
                             "sections": [list(s) for s in report.sections]})

    def pytest_sessionfinish(self, session: pytest.Session, exitstatus: int) -> None:
        """Write the report file."""
        data = {"reports": self.reports, "exitstatus": int(exitstatus), "tests_s": time.monotonic() - self.start,
                "factor": guest_timing.timing_factor()}
        partial = self.path.with_suffix(".partial")
        partial.write_text(json.dumps(data))
        partial.replace(self.path)
