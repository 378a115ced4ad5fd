"""A raw pseudo-terminal served by one thread: the device side of the simulated serial instruments."""

from __future__ import annotations

import contextlib
import os
import threading
import tty


class PtyServer:
    """Opens a raw pty (`port` is the path a host opens) and serves it on a thread running `_run`.

    `_wake_r` becomes readable when `stop()` is called, so a `select` in `_run` returns at once.
    """

    def __init__(self, thread_name: str) -> None:
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)
        os.set_blocking(self.master_fd, False)
        self.port = os.ttyname(self.slave_fd)
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    def start(self) -> None:
        """Start serving the pty."""
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the pty (idempotent)."""
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        for fd in (self.master_fd, self.slave_fd, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
