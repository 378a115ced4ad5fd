"""Transports for the hardware tests: the same tests run on every rig (python-can back2back_test style).

- `VirtualRig`: the Simulator in this process, python-can `virtual` bus.
- `SlcanProcessRig`: `python -m hil.cli sim --transport slcan` in its own process; the host connects over a
  pty with python-can's slcan protocol (FastSlcanBus, the `stewart_slcan` interface); faults through the
  sim's `--control-stdin` JSON channel.
SocketCAN is not a rig here: what only the kernel's AF_CAN shows (the socket, the broadcast manager, the
Linux CAN tools as witnesses, one campaign) is in tests/socketcan/, on vcan0 or in the guest; everything else
of a transport is proven on these two (docs/testing.md).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from typing import IO, Any

import can

from drivers.can.slcan import FastSlcanBus
from sim_backend.plant import PlantConfig
from sim_backend.simulator import SimConfig, Simulator, control_call
from tests.guest_timing import scaled_s
from tests.helpers import REPO_ROOT, checkout_pythonpath

CMM_TIME_S = 0.1


class Rig:
    """A running simulator and how to reach it."""

    name = "rig"
    endpoints: dict[str, Any]

    def open_bus(self) -> can.BusABC:
        """A fresh host-side bus to the sim (the caller shuts it)."""
        raise NotImplementedError

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Run a fault hook / truth query on the sim."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the sim."""


class InProcessRig(Rig):
    """The Simulator in this process."""

    def __init__(self, config: SimConfig) -> None:
        self.sim = Simulator(config).start()
        self.endpoints = self.sim.endpoints()

    def open_bus(self) -> can.BusABC:
        """A bus on the sim's channel."""
        return can.Bus(interface=self.endpoints["can_interface"], channel=self.endpoints["can_channel"])

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Through the same control function as the separate process uses."""
        reply = control_call(self.sim, {"call": name, "args": list(args), "kwargs": kwargs})
        assert reply["ok"], reply
        return reply["result"]

    def close(self) -> None:
        """Stop the sim."""
        self.sim.stop()


class VirtualRig(InProcessRig):
    """python-can virtual bus, sim in this process."""

    name = "virtual"

    def __init__(self, channel: str = "stewart-test") -> None:
        super().__init__(SimConfig(transport="virtual", channel=channel, seed=7,
                                   plant=PlantConfig(cmm_time_s=CMM_TIME_S)))


_SIM_STDERR: dict[int, IO[str]] = {}  # pid -> the sim's stderr, a file (the sim never blocks on its log)


def start_sim_process(*extra: str) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    """`stewart sim` in its own process with the control channel; returns it and its endpoints."""
    env = dict(os.environ, PYTHONPATH=checkout_pythonpath())
    errors = tempfile.TemporaryFile("w+")  # noqa: SIM115 - open while the sim runs; _sim_stderr closes it
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "sim", "--control-stdin", *extra],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=errors, text=True,
                            cwd=REPO_ROOT, env=env)
    _SIM_STDERR[proc.pid] = errors
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"stewart sim did not start: {_sim_stderr(proc)}")
    return proc, json.loads(line)


def call_sim_process(proc: subprocess.Popen[str], name: str, *args: Any, **kwargs: Any) -> Any:
    """One JSON request over the stdin of a sim started by `start_sim_process` (its --control-stdin channel)."""
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(json.dumps({"call": name, "args": list(args), "kwargs": kwargs}) + "\n")
    proc.stdin.flush()
    reply = json.loads(proc.stdout.readline())
    assert reply["ok"], reply
    return reply["result"]


def sim_stderr_so_far(proc: subprocess.Popen[str]) -> str:
    """What the sim process has written to stderr up to now (it may go on running)."""
    errors = _SIM_STDERR.get(proc.pid)
    if errors is None:
        return ""
    errors.flush()
    errors.seek(0)
    text = errors.read()
    errors.seek(0, os.SEEK_END)
    return text


def _sim_stderr(proc: subprocess.Popen[str]) -> str:
    """What the sim process wrote to stderr, and the file closed."""
    text = sim_stderr_so_far(proc)
    errors = _SIM_STDERR.pop(proc.pid, None)
    if errors is not None:
        errors.close()
    return text


def stop_sim_process(proc: subprocess.Popen[str]) -> int:
    """Close its stdin (the sim stops) and reap it; returns the exit code. A sim that does not stop within
    10 s (times the guest's timing factor) is killed, and the error carries what it wrote to stderr."""
    assert proc.stdin is not None
    proc.stdin.close()
    try:
        return proc.wait(timeout=scaled_s(10.0))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"stewart sim did not stop within {scaled_s(10.0):g} s of its stdin closing; "
                           f"its stderr: {_sim_stderr(proc)!r}") from None
    finally:
        if proc.stdout is not None:
            proc.stdout.close()
        _sim_stderr(proc)


class ProcessRig(Rig):
    """`stewart sim` in its own process; faults and truth through its --control-stdin JSON channel."""

    def __init__(self, *args: str) -> None:
        self.proc, self.endpoints = start_sim_process(*args, "--seed", "7", "--cmm-time", str(CMM_TIME_S))

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """One JSON request over the sim's stdin."""
        return call_sim_process(self.proc, name, *args, **kwargs)

    def close(self) -> None:
        """Stop the sim process."""
        assert stop_sim_process(self.proc) == 0


class SlcanProcessRig(ProcessRig):
    """`stewart sim --transport slcan` in its own process, host over a pty with the slcan protocol."""

    name = "slcan-process"

    def __init__(self) -> None:
        super().__init__("--transport", "slcan", "--slcan-ports", "2")

    def open_bus(self) -> can.BusABC:
        """FastSlcanBus on the first pty (python-can's slcan protocol, no 2 s settle time)."""
        return FastSlcanBus(channel=self.endpoints["can_channel"], bitrate=self.endpoints["can_bitrate"],
                            sleep_after_open=0)


RIGS = {"virtual": VirtualRig, "slcan-process": SlcanProcessRig}
