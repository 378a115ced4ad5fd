"""CAN figures: SYNC -> six fresh encoder readings over slcan-pty to a separate sim process, and PDO decoding.

`can_sync_roundtrip`: 500 Hz for 30 s with FastSlcanBus (`stewart_slcan`) and SCHED_FIFO when allowed (as a
HIL rig runs), then 10 s each at normal priority and with python-can's stock `slcan` as baselines, and 10 s as the first run
on the simulator's timed wire (`stewart sim --bus-timing`: frames take their bit time; its figures as `wire_*`).
`pdo_decode`: µs per encoder TPDO through LegNetwork's codecs generated from device files (ours, CiA 406 linear
and rotary), against the hand-written codec they replaced (same run) and canopen's PDO map (RemoteNode.tpdo).
"""

from __future__ import annotations

import functools
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
WIRE_FIGURES = ("load_pct", "peak_load_pct", "longest_delay_us", "max_queued", "dropped", "overwritten",
                "longest_lag_us")  # of the simulator's timed wire (its bus_timing control call)


def _try_realtime(prio: int) -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return True
    except (OSError, AttributeError):
        return False


def _sync_run(interface: str, seconds: float, realtime: bool, hz: float = 500.0,
              bus_timing: bool = False) -> dict[str, float]:
    """One run against a fresh `stewart sim --transport slcan` process; figures of that run (and of the sim's
    wire, with `bus_timing`)."""
    from drivers.canopen import LegNetwork
    from drivers.canopen import protocol as cp
    from drivers.errors import StaleReadingError
    from tests.transports import call_sim_process, start_sim_process, stop_sim_process

    policy = os.sched_getscheduler(0)
    param = os.sched_getparam(0)
    rt = realtime and _try_realtime(20)
    extra = (["--realtime", "20"] if rt else []) + (["--bus-timing"] if bus_timing else [])
    proc, ep = start_sim_process("--transport", "slcan", "--seed", "1", *extra)
    ids = [cp.TPDO1_BASE + n for n in cp.all_node_ids()] + [cp.HEARTBEAT_BASE + n for n in cp.all_node_ids()]
    received_bits = [0]  # frames seen, at their length without stuffing

    def count(can_id: int, data: bytearray, timestamp: float) -> None:
        received_bits[0] += cp.frame_bits(len(data), worst_case_stuffing=False)

    try:
        with can.Bus(interface=interface, channel=ep["can_channel"], bitrate=ep["can_bitrate"],
                     sleep_after_open=0) as bus, LegNetwork(bus) as legs:
            for can_id in ids:
                legs.subscribe(can_id, count)
            legs.wait_nmt_state(cp.NMTState.PRE_OPERATIONAL, 2.0)
            legs.check_devices()  # the drives' status TPDOs are silent until configured (CiA 408)
            legs.start_nodes()
            legs.wait_nmt_state(cp.NMTState.OPERATIONAL, 2.0)
            legs.enable()  # steps to ACTIVE, each step's status word read back
            home = legs.sync_and_wait(0.05).readings_mm
            if bus_timing:
                call_sim_process(proc, "bus_timing", reset=True)  # the peaks of the steady state only
            latencies: list[int] = []
            stale = 0
            period = 1.0 / hz
            start = time.monotonic()
            bits0 = received_bits[0]
            next_t = start
            cycles = 0
            while next_t < start + seconds:
                t = legs.send_sync()
                try:
                    legs.wait_fresh(t, timeout_s=0.8 * period)
                    latencies.append(time.monotonic_ns() - t)
                except StaleReadingError:
                    stale += 1
                    latencies.append(int(0.8 * period * 1e9))  # censored at the timeout: "at least this slow"
                phase = 2 * np.pi * 0.5 * cycles * period
                legs.send_setpoints(home + 5.0 * np.sin(phase))
                cycles += 1
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            elapsed = time.monotonic() - start
            sent_bits = cycles * (cp.frame_bits(0, False) + cp.LEGS * cp.frame_bits(4, False))
            load = (received_bits[0] - bits0 + sent_bits) / elapsed / ep["can_bitrate"]
            wire = call_sim_process(proc, "bus_timing")["buses"][0] if bus_timing else {}
            legs.disable()
    finally:
        stop_sim_process(proc)
        if rt:
            os.sched_setscheduler(0, policy, param)
    lat = np.array(latencies, dtype=np.float64) / 1e3
    # stale cycles sit at the timeout (0.8 period): a p99 equal to it means "p99 >= timeout"
    return {"p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)),
            "timeout_us": 0.8 * period * 1e6, "rate_hz": cycles / elapsed,
            "cycles": float(cycles), "stale_cycles": float(stale),
            "bus_load_measured_nominal_percent": 100 * load, "realtime": float(rt),
            **{f"wire_{k}": float(wire[k]) for k in WIRE_FIGURES if k in wire}}



def can_sync_roundtrip() -> dict[str, float]:
    """SYNC to six fresh readings over slcan-pty to `stewart sim`, 500 Hz: p50/p99 latency, bus load."""
    from drivers.canopen import protocol as cp

    sys.path.insert(0, str(REPO_ROOT))
    main = _sync_run("stewart_slcan", 30.0, realtime=True)
    normal = _sync_run("stewart_slcan", 10.0, realtime=False)
    stock = _sync_run("slcan", 10.0, realtime=False)
    wire = _sync_run("stewart_slcan", 10.0, realtime=True, bus_timing=True)  # as the first run, on the timed wire
    out = {f"can_sync_roundtrip.{k}": v for k, v in main.items()}
    out.update({f"can_sync_roundtrip.normal_priority.{k}": v for k, v in normal.items() if k != "realtime"})
    out.update({f"can_sync_roundtrip.stock_slcan.{k}": v for k, v in stock.items() if k != "realtime"})
    out.update({f"can_sync_roundtrip.bus_timing.{k}": v for k, v in wire.items() if k != "realtime"})
    out["can_sync_roundtrip.stock_over_fast_p50_ratio"] = stock["p50_us"] / normal["p50_us"]
    out["can_sync_roundtrip.bus_load_worst_case_percent"] = 100 * cp.bus_load()
    out["can_sync_roundtrip.bus_load_nominal_percent"] = 100 * cp.bus_load(worst_case_stuffing=False)
    return out


def _cpu_per_call_us(fn: Callable[[], None], n: int = 10000) -> float:
    """µs of this thread's CPU time per call (time.thread_time: time spent descheduled by other jobs is not counted)."""
    start = time.thread_time()
    for _ in range(n):
        fn()
    return (time.thread_time() - start) / n * 1e6


class _HandWrittenEncoders:
    """The encoder handler as it was before issue 17 (a hand-written `<iB` codec + counter freshness), kept as the
    yardstick of the codecs generated from device files: same lock, same bookkeeping, no device file."""

    def __init__(self, network: Any) -> None:
        import struct
        import threading

        self._enc = struct.Struct("<iB")
        self._cond = threading.Condition()
        self._values, self._status = [math.nan] * 6, [0] * 6
        self._rx_ns, self._fresh_ns, self._counter = [0] * 6, [0] * 6, [-1] * 6
        self._wait_since: int | None = None
        self._leg = {0x181 + i: i for i in range(6)}
        for can_id in self._leg:
            network.subscribe(can_id, self._on_encoder)

    def _on_encoder(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        leg = self._leg[can_id]
        if len(data) != 5:
            raise ValueError("5 bytes")
        counts, status = self._enc.unpack(data)
        with self._cond:
            self._values[leg] = counts / 10_000
            self._status[leg] = status
            self._rx_ns[leg] = now
            counter = status & 0x0F
            if not status & 0x10 and counter != self._counter[leg]:
                self._fresh_ns[leg] = now
            self._counter[leg] = counter
            since = self._wait_since
            if since is not None and min(self._fresh_ns) >= since:
                self._cond.notify_all()


def pdo_decode() -> dict[str, float]:
    """µs per received encoder TPDO: the codecs generated from device files (ours, CiA 406 linear and rotary),
    the hand-written codec they replaced (same run, ratio) and canopen's PDO map (RemoteNode.tpdo)."""
    import canopen

    from drivers.can.network import Network
    from drivers.canopen import LegNetwork
    from drivers.canopen import protocol as cp
    from drivers.canopen.rig import load_rig

    class _Sink(Network):
        def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
            """Nothing is sent."""

    data = bytearray(cp.encode_encoder_tpdo(565.4321, 3))
    out: dict[str, float] = {}
    with can.Bus(interface="virtual", channel="bench-pdo") as bus:
        reference = _Sink()
        _HandWrittenEncoders(reference)
        legs = LegNetwork(bus, use_canopen_nodes=False)
        # interleaved, best of 9 rounds each: other load on the machine only ever adds time
        hands, gens = [], []
        for _ in range(9):
            hands.append(_cpu_per_call_us(functools.partial(reference.notify, 0x181, data, 0.0)))
            gens.append(_cpu_per_call_us(functools.partial(legs.notify, 0x181, data, 0.0)))
        hand, generated = min(hands), min(gens)
        for layout in ("cia406-linear", "cia406-rotary"):
            net = LegNetwork(bus, use_canopen_nodes=False, rig=load_rig(REPO_ROOT / "configs" / f"rig-{layout}.toml"))
            frame = bytearray(net.rig.codecs[0].encode(565.4321, 0, 12.5))
            out[f"pdo_decode.generated_{layout.replace('-', '_')}_us"] = min(
                _cpu_per_call_us(functools.partial(net.notify, 0x181, frame, 0.0)) for _ in range(5))
        network = canopen.Network(bus)  # never connect(): the bus is ours
        node = canopen.RemoteNode(1, str(cp.eds_path("encoder")))
        network.add_node(node)
        node.tpdo.read(from_od=True)
        sink: list[int] = []
        # a consumer needs the values: read both mapped variables, as LegNetwork does
        node.tpdo[1].add_callback(lambda pdo: sink.extend((pdo[0].raw, pdo[1].raw)))
        node.tpdo.subscribe()
        via_canopen = min(_cpu_per_call_us(functools.partial(network.notify, 0x181, data, 0.0), n=2000)
                          for _ in range(5))
        value = node.tpdo[1]["Position value (counts of 0.1 um)"].raw
        assert value == cp.mm_to_counts(565.4321), value
    thin = hand
    out.update({"pdo_decode.hand_written_us": thin, "pdo_decode.thin_us": generated,
                "pdo_decode.generated_over_hand_written_ratio": generated / thin,
                "pdo_decode.canopen_us": via_canopen, "pdo_decode.canopen_over_thin_ratio": via_canopen / generated})
    return out


BENCHMARKS: dict[str, Callable[[], dict[str, float]]] = {
    "can_sync_roundtrip": can_sync_roundtrip,
    "pdo_decode": pdo_decode,
}
