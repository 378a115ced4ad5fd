"""Typed errors of the drivers; each message says what to check or do."""

from __future__ import annotations


class FrameError(ValueError):
    """A frame whose length or content does not fit the protocol."""


class DriverError(Exception):
    """Base of all driver errors."""


class ProtocolError(DriverError):
    """A device answered something the protocol does not allow (bad length, unknown state, bad SDO)."""


class StaleReadingError(DriverError):
    """Some legs have no fresh encoder reading.

    `legs` are the stale legs (1-based) and `ages_s` their reading ages (s); `all_ages_s` holds the ages of
    legs 1..6 in order (inf if never read), so a supervisor can tell "all six late together" (a host or bus
    pause) from "one leg stale while the others are fresh" (that encoder). On a rig of several buses,
    `silent_buses` names the buses whose every encoder is stale when those are all the stale legs ("one bus's
    encoders late together": that bus's link, as six are the one bus's); else it is empty.
    """

    def __init__(self, legs: tuple[int, ...], ages_s: tuple[float, ...], detail: str = "",
                 all_ages_s: tuple[float, ...] = (), silent_buses: tuple[str, ...] = ()) -> None:
        self.legs = legs
        self.ages_s = ages_s
        self.all_ages_s = all_ages_s
        self.silent_buses = silent_buses
        ages = ", ".join(f"leg {leg}: {age * 1e3:.1f} ms" for leg, age in zip(legs, ages_s, strict=True))
        super().__init__(f"no fresh encoder reading from {ages}{'; ' + detail if detail else ''}; "
                         "check the encoder's heartbeat and NMT state (is it OPERATIONAL?) and the CAN wiring")


class NodeFault(DriverError):
    """A node reported a fault (EMCY, drive in FAULT) or stopped answering; `node_id` names it."""

    def __init__(self, node_id: int, message: str) -> None:
        self.node_id = node_id
        super().__init__(message)


class HeartbeatLost(NodeFault):
    """A node's heartbeat is older than the allowed age."""


class BusError(DriverError):
    """The CAN link itself is in trouble: error frames, failing receives or handlers, no receive thread."""


class ConfigMismatch(DriverError):
    """A node kept another value than the one written over SDO; names node, object, expected and found."""

    def __init__(self, node_id: int, index: int, subindex: int, expected: int, found: int, what: str) -> None:
        self.node_id = node_id
        self.index = index
        self.subindex = subindex
        self.expected = expected
        self.found = found
        super().__init__(f"node 0x{node_id:02X} object 0x{index:04X}:{subindex}: {what} was written as "
                         f"0x{expected:08X} but reads back 0x{found:08X}; check that the node supports it "
                         "(its EDS) and is not write-protected, then configure it again")


class NodeStateError(DriverError):
    """Nodes did not reach the requested NMT or drive state in time."""


class CMMError(DriverError):
    """The CMM reported an error or its answer could not be used."""


class CMMTimeout(CMMError):
    """The CMM did not finish a measurement in time."""


class CMMServerError(CMMError):
    """An I++ server answered `!`: its severity (0 info .. 9 fatal), error number, method and text."""

    def __init__(self, severity: int, number: str, method: str, text: str, command: str = "") -> None:
        self.severity = severity
        self.number = number
        self.method = method
        self.text = text
        self.command = command
        fix = {0: "none needed", 1: "none needed", 2: "the client clears it (ClearAllErrors) and retries"}.get(
            severity, "clear the cause at the machine (see its error), then run again")
        super().__init__(f"I++ server error {number} (severity {severity}) in {method}: {text}"
                         f"{' (command ' + command + ')' if command else ''}. Fix: {fix}")


class CMMProtocolError(CMMError):
    """An I++ server sent a line that is malformed or out of order; the message quotes it."""
