"""vcan0 itself: frames between two sockets, seen by candump, and SYNC from the kernel's broadcast manager.

python-can's `send_periodic` on socketcan hands the period to CAN_BCM, so the kernel sends the SYNC with no
Python in the loop. Its jitter is measured here against a Python thread that sends SYNC on its own clock
(sleep to 100 us before the deadline, then spin, as the controller's loop does); the figures are printed,
and only the behaviour is asserted (the rate is kept; under emulation, that SYNC keeps coming), not how good
the jitter is.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Callable

import can
import numpy as np
import pytest

from drivers import can_protocol as cp
from tests.vcan_guest import inside_guest, timing_factor

pytestmark = pytest.mark.socketcan
CHANNEL = "vcan0"
PERIOD_S = 0.002  # 500 Hz, the loop's SYNC
SECONDS = 2.0


def receive_for(bus: can.BusABC, seconds: float, can_id: int, stop: Callable[[], None]) -> np.ndarray:
    """Kernel receive timestamps (s) of the frames with `can_id`: `seconds` of them, then `stop()` and the
    queue drained (a slow reader loses nothing: the socket queues what it has not read yet)."""
    stamps = []
    end = time.monotonic() + seconds
    stopped = False
    while True:
        if not stopped and time.monotonic() >= end:
            stop()
            stopped = True
        msg = bus.recv(timeout=0.2 if stopped else 0.05)
        if msg is None and stopped:
            break
        if msg is not None and msg.arbitration_id == can_id:
            stamps.append(msg.timestamp)
    return np.array(stamps)


def rate_hz(stamps: np.ndarray) -> float:
    """Frames per second over the span of the timestamps."""
    return (len(stamps) - 1) / float(stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0


def jitter_us(stamps: np.ndarray) -> tuple[float, float]:
    """(p99 |interval - period|, std of the intervals), microseconds."""
    intervals = np.diff(stamps)
    return float(np.percentile(np.abs(intervals - PERIOD_S), 99) * 1e6), float(np.std(intervals) * 1e6)


def test_frames_pass_between_sockets_and_candump_sees_them() -> None:
    if shutil.which("candump") is None:
        if inside_guest():
            pytest.fail("can-utils missing in the guest; apt-get install can-utils")
        pytest.skip("needs can-utils: apt-get install can-utils")
    dump = subprocess.Popen(["candump", "-L", "-n", "3", CHANNEL], stdout=subprocess.PIPE, text=True)
    with can.Bus(interface="socketcan", channel=CHANNEL) as a, can.Bus(interface="socketcan", channel=CHANNEL) as b:
        time.sleep(0.3 * timing_factor())  # candump has bound its socket
        sent = [can.Message(arbitration_id=0x123 + k, data=bytes([k, 0xAA]), is_extended_id=False) for k in range(3)]
        for msg in sent:
            a.send(msg)
        got = [b.recv(timeout=2.0) for _ in sent]
    out, _ = dump.communicate(timeout=10 * timing_factor())
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m is not None] == \
        [(m.arbitration_id, bytes(m.data)) for m in sent]
    assert [line.split()[2] for line in out.splitlines()] == ["123#00AA", "124#01AA", "125#02AA"]


def _python_sync(bus: can.BusABC, stop: threading.Event) -> None:
    """SYNC every PERIOD_S from Python: sleep to 100 us before the deadline, then spin."""
    sync = can.Message(arbitration_id=cp.SYNC_ID, data=b"", is_extended_id=False)
    deadline = time.monotonic() + PERIOD_S
    while not stop.is_set():
        left = deadline - time.monotonic()
        if left > 1e-4:
            time.sleep(left - 1e-4)
        while time.monotonic() < deadline:
            pass
        bus.send(sync)
        deadline += PERIOD_S


def test_bcm_sync_keeps_its_rate_and_its_jitter_against_the_loops_own(capsys: pytest.CaptureFixture[str]) -> None:
    sync = can.Message(arbitration_id=cp.SYNC_ID, data=b"", is_extended_id=False)
    with can.Bus(interface="socketcan", channel=CHANNEL) as tx, can.Bus(interface="socketcan", channel=CHANNEL) as rx:
        task = tx.send_periodic(sync, PERIOD_S)
        assert type(task).__name__ == "CyclicSendTask" and "socketcan" in type(task).__module__  # CAN_BCM
        bcm = receive_for(rx, SECONDS, cp.SYNC_ID, task.stop)  # stops the task (a second stop is EINVAL)
        stop = threading.Event()
        thread = threading.Thread(target=_python_sync, args=(tx, stop), name="stewart-test-sync")
        thread.start()
        try:
            own = receive_for(rx, SECONDS, cp.SYNC_ID, stop.set)
        finally:
            stop.set()
            thread.join()
    # off emulation the kernel's timer holds the rate; under TCG the guest's timer interrupts come late when
    # the host is busy and the BCM skips the periods it missed (measured: 362 Hz at timing factor 29)
    floor = 0.95 if timing_factor() <= 1.0 else 0.25
    assert rate_hz(bcm) * PERIOD_S > floor, f"CAN_BCM sent SYNC at {rate_hz(bcm):.1f} Hz, not 500"
    assert len(own) > 1
    (bcm_p99, bcm_std), (own_p99, own_std) = jitter_us(bcm), jitter_us(own)
    with capsys.disabled():
        print(f"\n  [socketcan] SYNC at 500 Hz for {SECONDS:.0f} s (timing factor {timing_factor():.1f}): "
              f"CAN_BCM {len(bcm)} frames at {rate_hz(bcm):.1f} Hz, jitter p99 {bcm_p99:.0f} us, std {bcm_std:.0f} us; "
              f"the loop's own (Python) {len(own)} frames at {rate_hz(own):.1f} Hz, p99 {own_p99:.0f} us, std {own_std:.0f} us")
