"""Shared fixtures. Every test is checked for leaked threads and open CAN buses."""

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


@pytest.fixture(scope="module", params=["virtual", "slcan-process", "socketcan"])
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
