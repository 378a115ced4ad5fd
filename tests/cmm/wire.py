"""The NIST I++ fixtures (tests/cmm/fixtures/) as lines, and a scripted I++ peer that answers a client with
lines written by hand, so that the client is tested on the wire against the specification, not against our
own server."""

from __future__ import annotations

import re
import select
import socket
import threading
from collections.abc import Callable
from pathlib import Path

FIXTURES = Path(__file__).resolve().parent / "fixtures"
Responder = Callable[[str, str], list[str]]  # (tag, command text after the tag) -> response lines (no CR LF)


def fixture_lines(name: str) -> list[bytes]:
    """The entries of a NIST .prg/.res file as wire lines with CR LF (separators `\\\\` and the `:` end dropped)."""
    out = []
    for text in (FIXTURES / name).read_text(encoding="ascii").splitlines():
        if text in ("\\\\", ":") or not text:
            continue
        out.append(text.encode("ascii") + b"\r\n")
    return out


def session_answers(extra: Responder | None = None, homed: bool = True) -> Responder:
    """Answers to the client's session exchange, literal from the spec's examples (EnumTools.res, simple.res);
    `extra` answers the other commands (None: & and %)."""
    def answer(tag: str, text: str) -> list[str]:
        if text == "IsHomed()":
            return [f"{tag} &", f"{tag} # IsHomed({int(homed)})", f"{tag} %"]
        if text == "EnumTools()":
            return [f"{tag} &", f'{tag} # "RefTool"', f'{tag} # "NoTool"', f'{tag} # "Probe1"', f"{tag} %"]
        if extra is not None and not re.match(r"(StartSession|ClearAllErrors|Home|ChangeTool|SetCoordSystem|"
                                              r"OnPtMeasReport|SetProp|EndSession)\(", text):
            return extra(tag, text)
        return [f"{tag} &", f"{tag} %"]
    return answer


class ScriptedPeer:
    """A one-connection TCP peer on loopback: records each line the client sends and writes the responder's
    lines back. `received` holds the client's lines (without CR LF); `raw` every byte it sent. An answer "<pause>" waits
    0.2 s and records in `early` whether the client sent anything meanwhile; ["<close>"] hangs up."""

    def __init__(self, responder: Responder) -> None:
        self.responder = responder
        self.received: list[str] = []
        self.raw = bytearray()
        self.early: list[str] = []  # lines that came while an answer was still being written
        self.closed = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.05)
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scripted-ipp-peer", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """ipp://127.0.0.1:PORT."""
        return f"ipp://127.0.0.1:{self._listener.getsockname()[1]}"

    def _run(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
                break
            except TimeoutError:
                if self._stopping.is_set():
                    self.closed.set()
                    return
            except OSError:
                self.closed.set()
                return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(5.0)
        buf = bytearray()
        try:
            while True:
                try:
                    chunk = conn.recv(4096)
                except OSError:
                    break
                if not chunk:
                    break
                self.raw.extend(chunk)
                buf.extend(chunk)
                while (nl := buf.find(b"\n")) >= 0:
                    line = bytes(buf[:nl + 1]).decode("ascii", "replace").rstrip("\r\n")
                    del buf[:nl + 1]
                    self.received.append(line)
                    if buf:
                        self.early.append(bytes(buf).decode("ascii", "replace"))
                    answers = self.responder(line[:5], line[6:])
                    if answers == ["<close>"]:
                        return
                    for answer in answers:
                        if answer == "<pause>":  # the client must not send while its transaction is open
                            if select.select([conn], [], [], 0.2)[0]:
                                self.early.append(f"data before the end of {line!r}")
                            continue
                        conn.sendall(answer.encode("ascii") + b"\r\n")
        finally:
            conn.close()
            self.closed.set()

    def stop(self) -> None:
        """Wait for the peer's thread (it ends when the client hangs up), then close the listener."""
        self._stopping.set()
        self._thread.join(timeout=10.0)
        self._listener.close()

    def __enter__(self) -> ScriptedPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
