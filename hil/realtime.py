"""Real-time scheduling for the controller process: SCHED_FIFO, inherited by every thread created afterwards."""

from __future__ import annotations

import gc
import logging
import os
import sys
import threading

logger = logging.getLogger(__name__)
DEFAULT_PRIORITY = 20  # below the kernel's own RT threads (50+); 0 turns it off
SWITCH_INTERVAL_S = 0.00005  # the default 5 ms GIL hand-over is far too coarse for a 2 ms cycle


def enable_realtime(priority: int = DEFAULT_PRIORITY) -> str:
    """Put the calling thread (and threads it starts later) on SCHED_FIFO `priority`; returns what happened.

    Also moves everything allocated so far out of the garbage collector's reach and makes full collections
    rarer: a gen-2 collection of a large heap stalls every thread for 10–20 ms.
    """
    quiet_garbage_collector()
    if priority <= 0:
        return "normal scheduling (real-time priority off)"
    if not hasattr(os, "sched_setscheduler"):
        return "normal scheduling (this OS has no SCHED_FIFO)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as error:
        text = (f"normal scheduling: SCHED_FIFO {priority} refused ({error.strerror}); expect cycle jitter. "
                "Fix: run as root, or grant CAP_SYS_NICE / an rtprio limit to this user")
        logger.warning(text)
        return text
    return f"SCHED_FIFO priority {priority}"


def quiet_garbage_collector() -> None:
    """Freeze the objects allocated so far; young collections stay small, full ones rare."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(700, 10, 100)


def drop_realtime_for_this_thread() -> None:
    """Put the calling thread back on normal scheduling (Linux schedules threads one by one).

    For bulk work such as the log writer: a SCHED_FIFO thread that never blocks keeps its core from every
    normal thread and from equal-priority RT threads of other processes (the simulator, the CAN receiver).
    """
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            logger.warning("could not return the thread to normal scheduling")


class RealtimeSettings:
    """The interpreter settings a control loop needs while it runs; `restore()` undoes `apply()`.

    GIL hand-over every 50 µs instead of 5 ms (a busy log writer would otherwise delay a cycle by up to 5 ms),
    and a frozen garbage-collector heap. Nested users share them: the last `restore()` puts them back.
    """

    _lock = threading.Lock()
    _users = 0
    _saved: tuple[float, tuple[int, int, int]] | None = None

    def apply(self) -> None:
        """Switch interval down, GC heap frozen."""
        cls = type(self)
        with cls._lock:
            if cls._users == 0:
                cls._saved = (sys.getswitchinterval(), gc.get_threshold())
                sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
            cls._users += 1
        quiet_garbage_collector()  # the drivers' object dictionaries etc. out of reach of full collections

    def restore(self) -> None:
        """Back to the interpreter's settings from before the first `apply()`."""
        cls = type(self)
        with cls._lock:
            cls._users = max(0, cls._users - 1)
            if cls._users or cls._saved is None:
                return
            interval, thresholds = cls._saved
            cls._saved = None
            sys.setswitchinterval(interval)
            gc.set_threshold(*thresholds)
            gc.unfreeze()
