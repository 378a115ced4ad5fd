"""vcan0 itself: frames between two sockets, seen by candump, and SYNC from the kernel's broadcast manager.

python-can's `send_periodic` on socketcan hands the period to CAN_BCM, so the kernel sends the SYNC with no
Python in the loop. Its jitter is measured here against a Python thread that sends SYNC on its own clock
(sleep to 100 us before the deadline, then spin, as the controller's loop does); the figures are printed,
and only the behaviour is asserted (the rate is kept; under emulation, that SYNC keeps coming), not how good
the jitter is. And the receive buffer that `drivers.can.network.enlarge_receive_buffer` gives the controller's and
the simulator's sockets keeps every frame through a pause of the reader.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable

import can
import numpy as np
import pytest

from drivers.can.network import RECEIVE_BUFFER_BYTES, enlarge_receive_buffer
from drivers.canopen import protocol as cp
from tests.guest_timing import inside_guest, timing_factor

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


def drain(bus: can.BusABC, can_id: int) -> list[int]:
    """The counters (2 bytes) of the frames with `can_id` waiting in the socket, in order."""
    out = []
    while (msg := bus.recv(timeout=0.2 * timing_factor())) is not None:
        if msg.arbitration_id == can_id:
            out.append(int.from_bytes(msg.data[:2], "little"))
    return out


def test_a_paused_reader_with_the_enlarged_buffer_loses_no_frame(capsys: pytest.CaptureFixture[str]) -> None:
    """A reader that reads nothing while 4000 frames pass (a host pause of ~0.3 s of this protocol at 500 Hz)
    finds every one of them, in order, with `enlarge_receive_buffer`; the figure of a default socket beside."""
    count, can_id = 4000, 0x7E1
    with can.Bus(interface="socketcan", channel=CHANNEL) as plain, \
            can.Bus(interface="socketcan", channel=CHANNEL) as enlarged, \
            can.Bus(interface="socketcan", channel=CHANNEL) as sender:
        granted = enlarge_receive_buffer(enlarged)
        assert granted is not None
        if granted < RECEIVE_BUFFER_BYTES:
            assert os.geteuid() != 0, f"root, and still only {granted} bytes"
            pytest.skip(f"not root and net.core.rmem_max is {granted // 2} bytes: "
                        f"sysctl -w net.core.rmem_max={RECEIVE_BUFFER_BYTES}")
        default = plain.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # type: ignore[attr-defined]
        for k in range(count):
            sender.send(can.Message(arbitration_id=can_id, data=k.to_bytes(2, "little"), is_extended_id=False),
                        timeout=1.0)
        kept = drain(enlarged, can_id)
        kept_by_default = drain(plain, can_id)
    assert kept == list(range(count)), f"{count - len(kept)} frames lost with a {granted // 1024} kB buffer"
    with capsys.disabled():
        print(f"\n  [socketcan] {count} frames to a reader that read none meanwhile: all {len(kept)} kept with the "
              f"enlarged buffer ({granted // 1024} kB); {len(kept_by_default)} with the default one "
              f"({default // 1024} kB)")
