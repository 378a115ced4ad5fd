"""CiA 408 drives: the profile's tables against values written by hand from the profile, the simulated drive on
an explicit clock, and the python canopen library as an outside master bringing a simulated vendor-style
drive to ACTIVE and moving it. The host's start-up with such drives: test_drivers_cia408_startup.py."""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import can
import canopen
import pytest

import kinematics
from drivers.canopen import LegNetwork
from drivers.canopen import cia408 as c408
from drivers.canopen import protocol as cp
from sim_backend.nodes import Frame, LegNodes
from sim_backend.plant import Plant
from sim_backend.simulator import SimConfig, Simulator
from tests.helpers import REPO_ROOT

S = c408.DeviceState
CONFIGS = REPO_ROOT / "configs"
VENDOR_RIG = CONFIGS / "rig-cia408.toml"
SHIPPED_EDS = REPO_ROOT / "drivers" / "canopen" / "eds" / "leg_drive.eds"
LIVE_S = 5.0  # a liveness bound for waits that must succeed, not a timing figure


# --- the tables, against the profile's own values (status bits 3..0 = R M H D) ----------------------------


def test_status_patterns_and_control_words_are_the_profiles() -> None:
    by_hand = {0b0000: S.NOT_READY, 0b1000: S.INIT, 0b1001: S.DISABLED, 0b1011: S.HOLD, 0b1111: S.ACTIVE,
               0b0001: S.FAULT_DISABLED, 0b0011: S.FAULT_HOLD, 0b0111: S.FAULT_REACTION}
    for word, state in by_hand.items():
        assert c408.state_of(word) == state
        assert c408.state_of(word | 0x0C10) == state  # limit, deviation, local: other bits do not matter
    assert c408.state_of(0b1010) is None and c408.state_of(0b0101) is None  # patterns the profile leaves out
    assert [c408.CONTROL_WORDS[s] for s in (S.INIT, S.DISABLED, S.HOLD, S.ACTIVE)] == [0x08, 0x09, 0x0B, 0x0F]
    # INIT->DISABLED xxx1, DISABLED->HOLD xx11, HOLD->ACTIVE x111; ACTIVE->HOLD x0xx, HOLD->DISABLED x00x,
    # DISABLED->INIT x000
    t = c408.TRANSITIONS
    assert (t[S.INIT, S.DISABLED] & 0x1, t[S.DISABLED, S.HOLD] & 0x3, t[S.HOLD, S.ACTIVE] & 0x7) == (1, 3, 7)
    assert (t[S.ACTIVE, S.HOLD] & 0x4, t[S.HOLD, S.DISABLED] & 0x6, t[S.DISABLED, S.INIT] & 0x7) == (0, 0, 0)
    assert [c408.requested_state(w) for w in (0x00, 0x08, 0x01, 0x03, 0x07, 0x0F, 0x0E, 0x05)] == \
        [S.INIT, S.INIT, S.DISABLED, S.HOLD, S.ACTIVE, S.ACTIVE, S.INIT, S.DISABLED]
    assert c408.steps(S.INIT, S.ACTIVE) == [S.DISABLED, S.HOLD, S.ACTIVE]
    assert c408.steps(S.ACTIVE, S.DISABLED) == [S.HOLD, S.DISABLED]
    assert c408.steps(S.HOLD, S.HOLD) == []
    with pytest.raises(ValueError, match="reset a fault first"):
        c408.steps(S.FAULT_HOLD, S.ACTIVE)
    # a fault reset: the fault's pattern with R clear, then with R set (the rising edge)
    assert c408.fault_reset_words(S.FAULT_HOLD) == (0x03, 0x0B)
    assert c408.fault_reset_words(S.FAULT_DISABLED) == (0x01, 0x09)
    with pytest.raises(ValueError):
        c408.fault_reset_words(S.FAULT_REACTION)
    assert c408.counts_per_mm(0x01, -6) == pytest.approx(1000.0) and c408.counts_per_mm(0x01, -3) == 1.0
    assert "fixed by the vendor" in c408.abort_meaning(0x06040047)


# --- the simulated drive, on an explicit clock --------------------------------------------------------------


class Clock:
    """A hand-driven time.monotonic_ns()."""

    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns


@pytest.fixture
def nodes() -> tuple[LegNodes, Clock]:
    """The twelve emulated nodes of the shipped rig on an explicit clock, OPERATIONAL."""
    clock = Clock()
    plant = Plant(kinematics.load_geometry(kinematics.default_geometry_path()), seed=3, now_ns=clock.ns)
    legs = LegNodes(plant, lambda frames: None, clock=clock)
    legs.boot()
    legs.deliver([(cp.NMT_ID, cp.encode_nmt(cp.NMTCommand.START))])
    return legs, clock


def rpdo(leg: int, word: int, counts: int) -> Frame:
    """The shipped drive's RPDO1 by hand: 0x200 + id, control word U16, then 0x6600:1 INT32."""
    return 0x211 + leg, struct.pack("<Hi", word, counts)


def test_the_sim_drive_passes_every_state_on_the_way_and_resets_only_on_the_rising_edge(
        nodes: tuple[LegNodes, Clock]) -> None:
    legs, clock = nodes
    drive, plant = legs.drives[0], legs.plant
    assert drive.state == S.INIT and drive.tpdo is not None and drive.tpdo.transmission_type == 255
    here = round(plant.encoder_reading(0) * 1000)
    drive.node.sdo.download(c408.OD_AXIS_HOLD, 1, struct.pack("<i", here))
    seen: list[S] = []
    real = legs.drive_logic._enter

    def record(drv: object, state: S) -> None:
        seen.append(state)
        real(drv, state)  # type: ignore[arg-type]

    legs.drive_logic._enter = record  # type: ignore[method-assign]
    legs.deliver([rpdo(0, 0x07, here + 2000)])  # M|H|D without R: the device climbs to ACTIVE
    legs.drive_logic._enter = real  # type: ignore[method-assign]
    assert seen == [S.DISABLED, S.HOLD, S.ACTIVE] and drive.state == S.ACTIVE
    assert plant.target[0] == pytest.approx((here + 2000) / 1000)  # the bus set-point, µm
    legs.send_emcy(0x11, 0x5000)
    clock.ns += 5_000_000
    legs.tick()  # the fault reaction ends: fail-safe
    assert drive.state == S.FAULT_DISABLED and drive.error_code == 0x5000 and not plant.servo_on[0]
    legs.deliver([rpdo(0, 0x01, here)])  # the fault's pattern, R clear: no reset yet
    assert drive.state == S.FAULT_DISABLED
    legs.deliver([rpdo(0, 0x09, here)])  # ... then with R: the rising edge resets
    assert drive.state == S.DISABLED and drive.error_code == 0
    legs.send_emcy(0x11, 0x5000)
    clock.ns += 5_000_000
    legs.tick()
    legs.deliver([rpdo(0, 0x09, here)])  # R held set since before the fault: no edge, still the fault
    assert drive.state == S.FAULT_DISABLED


def test_the_sim_drive_follows_the_bus_only_with_device_mode_1_and_holds_its_hold_setpoint(
        nodes: tuple[LegNodes, Clock]) -> None:
    legs, _ = nodes
    drive, plant = legs.drives[1], legs.plant
    here = round(plant.encoder_reading(1) * 1000)
    drive.node.sdo.download(c408.OD_AXIS_HOLD, 1, struct.pack("<i", here - 3000))
    drive.node.sdo.download(c408.OD_DEVICE_MODE, 0, struct.pack("<b", 2))  # local
    legs.deliver([rpdo(1, 0x0F, here + 5000)])
    assert drive.state == S.ACTIVE and plant.target[1] == pytest.approx((here - 3000) / 1000)  # not the bus
    drive.node.sdo.download(c408.OD_DEVICE_MODE, 0, struct.pack("<b", 1))
    legs.deliver([rpdo(1, 0x0F, here + 5000)])
    assert plant.target[1] == pytest.approx((here + 5000) / 1000)
    legs.deliver([rpdo(1, 0x0B, here + 9000)])  # HOLD: the hold set-point, the bus ignored
    assert drive.state == S.HOLD and plant.target[1] == pytest.approx((here - 3000) / 1000)


# --- the python canopen library as an outside master ---------------------------------------------------------


@pytest.fixture(scope="module")
def vendor_sim() -> Iterator[Simulator]:
    with Simulator(SimConfig(transport="virtual", channel="cia408-vendor", seed=5,
                             rig_path=str(VENDOR_RIG))) as sim:
        yield sim


@pytest.fixture
def master(vendor_sim: Simulator) -> Iterator[canopen.Network]:
    network = canopen.Network()
    network.connect(interface="virtual", channel="cia408-vendor")
    try:
        network.nmt.state = "RESET"
        time.sleep(0.05)
        yield network
    finally:
        network.disconnect()


def wait_status(node: canopen.RemoteNode, pattern: int) -> int:
    """Read 0x6041 by SDO until its bits 3..0 are `pattern` (or LIVE_S)."""
    deadline = time.monotonic() + LIVE_S
    while True:
        word = int(node.sdo[0x6041].raw)
        if word & 0x0F == pattern or time.monotonic() > deadline:
            return word
        time.sleep(0.005)


def settled_position(node: canopen.RemoteNode, target: int, within: int = 50, hold_s: float = 0.2) -> int:
    """0x6601:1 read by SDO until it has stayed within `within` counts of `target` for `hold_s` (or LIVE_S): the
    servo overshoots by ~1.5 % (damping 0.8), so one read inside the band may be on the way through it (CI29)."""
    deadline, since = time.monotonic() + LIVE_S, None
    while True:
        position, now = int(node.sdo[0x6601][1].raw), time.monotonic()
        since = (since or now) if abs(position - target) <= within else None
        if (since is not None and now - since >= hold_s) or now > deadline:
            return position
        time.sleep(0.01)


def test_the_canopen_library_as_outside_master_brings_a_simulated_drive_to_active_and_moves_it(
        master: canopen.Network) -> None:
    node = canopen.RemoteNode(0x13, str(CONFIGS / "cia408-axis.eds"))
    master.add_node(node)
    # configuration by SDO, as docs/controller.md lists it
    node.sdo[0x6042].raw = 1  # set-point via the bus
    node.sdo[0x6043].raw = 9  # axis position closed loop
    node.sdo[0x1800][2].raw = 1  # the status TPDO on every SYNC
    actual = int(node.sdo[0x6601][1].raw)
    node.sdo[0x6614][1].raw = actual  # HOLD holds here
    with pytest.raises(canopen.SdoAbortedError) as refused:
        node.sdo[0x1600][2].raw = 0x60400010  # the vendor fixed the mapping
    assert refused.value.code == 0x06040047
    with pytest.raises(canopen.SdoAbortedError) as too_high:
        node.sdo[0x6043].raw = 14
    assert too_high.value.code == 0x06090031
    with pytest.raises(canopen.SdoAbortedError) as read_only:
        node.sdo.download(0x6041, 0, b"\x0f\x00")
    assert read_only.value.code == 0x06010002
    node.rpdo.read()  # the mapping from the device, over SDO: dummy INT16, control word, set-point
    node.tpdo.read()
    assert [v.index for v in node.rpdo[1].map] == [0x0003, 0x6040, 0x6600]
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    setpoint = node.rpdo[1]
    for word, pattern in ((0x08, 0b1000), (0x09, 0b1001), (0x0B, 0b1011), (0x0F, 0b1111)):
        setpoint[1].raw = word
        setpoint[2].raw = actual
        setpoint.transmit()
        assert wait_status(node, pattern) & 0x0F == pattern, f"control word 0x{word:02X}"
    setpoint[2].raw = actual + 20_000  # 20 mm out
    setpoint.transmit()
    assert abs(settled_position(node, actual + 20_000) - (actual + 20_000)) <= 50  # it moved there
    master.sync.transmit()
    node.tpdo[1].wait_for_reception(LIVE_S)  # on SYNC, as configured; silent before
    assert int(node.tpdo[1][0].raw) & 0x0F == 0b1111
    setpoint[1].raw = 0x0B  # HOLD
    setpoint.transmit()
    assert wait_status(node, 0b1011) & 0x0F == 0b1011


def test_a_slow_sessions_controlled_stop_waits_its_time_scale_for_the_hold_setpoints(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """In the guest at timing factor 19 the fixed 0.1 s for the six hold set-points ran out, and a late answer
    was then taken for the next SDO read's ("Unexpected response 0x60", CI30): the wait scales like the others."""
    with can.Bus(interface="virtual", channel="hold-wait") as bus, LegNetwork(bus, use_canopen_nodes=False) as legs:
        waits: list[tuple[int, float]] = []

        def download_many(writes: list[tuple[int, int, int, bytes]], timeout_s: float) -> list[str]:
            waits.append((len(writes), timeout_s))
            return []

        monkeypatch.setattr(legs.management, "download_many", download_many)
        legs.send_setpoints([500.0] * cp.LEGS)
        legs.hold()
        legs.set_sdo_timeout(0.3 * 19, 19.0)
        legs.hold()
    assert waits == [(cp.LEGS, 0.1), (cp.LEGS, pytest.approx(1.9))]
