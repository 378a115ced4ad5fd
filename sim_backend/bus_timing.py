"""The simulator's wire time: a frame holds its bus for its bits at the bus's bit rate (docs/can-protocol.md,
"The simulator's wire time"). Off by default; `stewart sim --bus-timing` turns it on.

`WireSchedule` is the model, on the clock it is given (the tests' is a fake one). Frames that stations offer wait
in their transmitter's queue. When the bus is free, the lowest CAN id among the transmitters' next frames wins
the arbitration. It holds the bus for its real bits (drivers.can.bit_time: CRC-15 and stuff bits included) and
the 3-bit intermission, and reaches the other stations when its last bit (EOF) is on the wire. Nothing pre-empts
a frame on the wire; a frame that loses waits for the next arbitration.

Transmitters: a link (a host's adapter) is one, with a transmit FIFO of `fifo_frames` (a frame offered to a full
FIFO is dropped and counted). A station that stands for many nodes (the emulated ones) is one transmitter per
CAN id: its frames arbitrate among themselves by id, and a frame still waiting when its id is sent again is
replaced by the newer one (counted), as a node's transmit object holds one frame.

`BusTiming` runs a schedule on the monotonic clock for one hub (one bus): its thread sleeps until the next end of
frame and then hands every frame whose time has come to the hub's `fan_out`, in the wire's order.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

from drivers.can import bit_time

Frame = tuple[int, bytes]
FanOut = Callable[[Any, list[Frame]], None]
FIFO_FRAMES = 64  # a host adapter's transmit FIFO (docs: a sim stall makes held-back frames arrive together)
WINDOW_NS = 1_000_000_000  # the load is the busy share of each second
BATCH_S = 0.0  # the delivering thread wakes at most once in this time (0: at every end of frame)
INTERMISSION_BITS = bit_time.INTERMISSION_BITS


class _Waiting:
    """A frame in a transmitter's queue."""

    __slots__ = ("arrival_ns", "bits", "can_id", "data", "key", "source")

    def __init__(self, source: Any, key: Any, can_id: int, data: bytes, arrival_ns: int) -> None:
        self.source = source
        self.key = key
        self.can_id = can_id
        self.data = data
        self.arrival_ns = arrival_ns
        self.bits = 0


class WireSchedule:
    """The wire of one bus on a given clock (ns): `offer` frames, `advance` to a time, `take_ready` what has
    arrived; see the module docstring."""

    def __init__(self, bitrate: int, start_ns: int = 0, fifo_frames: int = FIFO_FRAMES,
                 per_id_sources: Iterable[Any] = (),
                 frame_bits: Callable[[int, bytes], int] = bit_time.frame_bits) -> None:
        if bitrate <= 0:
            raise ValueError(f"a bus needs a positive bit rate, got {bitrate}")
        self.bitrate = bitrate
        self.fifo_frames = fifo_frames
        self.frame_bits = frame_bits
        self._per_id = {id(s) for s in per_id_sources}
        self._heap: list[tuple[int, int, _Waiting]] = []  # (can id, sequence, frame): the transmitters' next
        self._fifos: dict[int, deque[_Waiting]] = {}
        self._slots: dict[tuple[int, int], _Waiting] = {}
        self._seq = 0
        self._on_wire: _Waiting | None = None
        self._delivery_ns = 0  # of the frame on the wire: its EOF's last bit
        self.bus_free_ns = start_ns  # the end of the last frame's intermission
        self.ready: list[tuple[int, Any, Frame]] = []  # (delivery ns, source, frame), in the wire's order
        self.start_ns = start_ns
        self.queued = 0
        self.reset(start_ns)
        self.frames = 0
        self.busy_ns = 0
        self.last_second_pct = 0.0
        self._window = 0
        self._window_busy = 0

    def reset(self, now_ns: int) -> None:
        """Start the peaks again (longest delay, most queued, busiest second, drops) from `now_ns`."""
        self.longest_delay_ns = 0
        self.longest_delay_id = -1
        self.max_queued = self.queued
        self.peak_second_pct = 0.0
        self.dropped = 0
        self.overwritten = 0
        self._peak_from = (now_ns - self.start_ns) // WINDOW_NS

    def duration_ns(self, bits: int) -> int:
        """The time of `bits` bits on this bus, ns."""
        return (bits * 1_000_000_000 + self.bitrate // 2) // self.bitrate

    def offer(self, source: Any, frames: Iterable[Frame], now_ns: int) -> None:
        """Frames a station sends at `now_ns`: into its transmitter's queue."""
        self.advance(now_ns)  # whatever started before now has started without these
        per_id = id(source) in self._per_id
        for can_id, data in frames:
            if per_id:
                slot = self._slots.get((id(source), can_id))
                if slot is not None:
                    slot.data, slot.bits = data, 0
                    self.overwritten += 1
                    continue
                item = _Waiting(source, (id(source), can_id), can_id, data, now_ns)
                self._slots[item.key] = item
                self._push(item)
            else:
                fifo = self._fifos.get(id(source))
                if fifo is None:
                    fifo = self._fifos[id(source)] = deque()
                if len(fifo) >= self.fifo_frames:
                    self.dropped += 1
                    continue
                item = _Waiting(source, id(source), can_id, data, now_ns)
                fifo.append(item)
                if len(fifo) == 1:
                    self._push(item)
            self.queued += 1
        self.max_queued = max(self.max_queued, self.queued)

    def advance(self, now_ns: int) -> None:
        """Play the wire up to `now_ns`: frames whose last bit is on the wire by then go to `ready`; a frame
        starts once the bus is free, strictly before `now_ns` (frames offered at the same instant still join)."""
        while True:
            item = self._on_wire
            if item is not None:
                if self._delivery_ns > now_ns:
                    return
                self.ready.append((self._delivery_ns, item.source, (item.can_id, item.data)))
                self._on_wire = None
            if not self._heap:
                return
            start = max(self.bus_free_ns, self._heap[0][2].arrival_ns)  # idle: all waiting came at one instant
            if start >= now_ns:
                return
            self._start(heapq.heappop(self._heap)[2], start)

    def next_event_ns(self) -> int | None:
        """When `advance` next has something to deliver (None: the bus is idle and nothing waits)."""
        if self._on_wire is not None:
            return self._delivery_ns
        if not self._heap:
            return None
        item = self._heap[0][2]
        start = max(self.bus_free_ns, item.arrival_ns)
        return start + self.duration_ns(self._bits(item) - INTERMISSION_BITS)

    def take_ready(self) -> list[tuple[int, Any, Frame]]:
        """The frames delivered since the last call, in the wire's order."""
        ready, self.ready = self.ready, []
        return ready

    def stats(self, now_ns: int) -> dict[str, Any]:
        """The wire's figures: load of the last whole second, of the busiest and on average (%), the longest
        queueing delay (µs, and its CAN id), frames queued now and at most, frames sent, dropped, replaced."""
        self._roll(now_ns)
        elapsed = max(1, now_ns - self.start_ns)
        return {"bitrate": self.bitrate, "frames": self.frames, "load_pct": round(self.last_second_pct, 2),
                "peak_load_pct": round(self.peak_second_pct, 2),
                "mean_load_pct": round(100.0 * min(self.busy_ns, elapsed) / elapsed, 2),
                "longest_delay_us": round(self.longest_delay_ns / 1e3, 1), "longest_delay_id": self.longest_delay_id,
                "queued": self.queued, "max_queued": self.max_queued, "dropped": self.dropped,
                "overwritten": self.overwritten}

    # --- inside -------------------------------------------------------------------------------------------

    def _push(self, item: _Waiting) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (item.can_id, self._seq, item))

    def _bits(self, item: _Waiting) -> int:
        if not item.bits:
            item.bits = self.frame_bits(item.can_id, item.data)
        return item.bits

    def _start(self, item: _Waiting, start_ns: int) -> None:
        """`item` won the arbitration at `start_ns`: it is on the wire; its transmitter's next frame competes."""
        if isinstance(item.key, tuple):
            del self._slots[item.key]
        else:
            fifo = self._fifos[item.key]
            fifo.popleft()
            if fifo:
                self._push(fifo[0])
        self.queued -= 1
        end_ns = start_ns + self.duration_ns(self._bits(item))
        self._on_wire = item
        self._delivery_ns = start_ns + self.duration_ns(item.bits - INTERMISSION_BITS)
        self.bus_free_ns = end_ns
        self.frames += 1
        delay = start_ns - item.arrival_ns
        if delay > self.longest_delay_ns:
            self.longest_delay_ns, self.longest_delay_id = delay, item.can_id
        self._busy(start_ns, end_ns)

    def _busy(self, start_ns: int, end_ns: int) -> None:
        self.busy_ns += end_ns - start_ns
        while start_ns < end_ns:
            window = (start_ns - self.start_ns) // WINDOW_NS
            self._roll_to(window)
            stop = min(end_ns, self.start_ns + (window + 1) * WINDOW_NS)
            self._window_busy += stop - start_ns
            start_ns = stop

    def _roll(self, now_ns: int) -> None:
        self._roll_to((now_ns - self.start_ns) // WINDOW_NS)

    def _roll_to(self, window: int) -> None:
        """Close the windows before `window`: the last whole second's load, and the busiest since the reset."""
        if window <= self._window:
            return
        closed = 100.0 * self._window_busy / WINDOW_NS
        if self._window >= self._peak_from:
            self.peak_second_pct = max(self.peak_second_pct, closed)
        self.last_second_pct = closed if window == self._window + 1 else 0.0
        self._window, self._window_busy = window, 0


def describe(stats: dict[str, Any]) -> str:
    """One line of a bus's wire figures (BusTiming.stats)."""
    delay = f"longest wait {stats['longest_delay_us'] / 1e3:.2f} ms"
    if stats["longest_delay_id"] >= 0:
        delay += f" (0x{stats['longest_delay_id']:03X})"
    return (f"bus {stats['bus']} ({stats['bitrate'] // 1000} kbit/s): {stats['frames']} frames, "
            f"{stats['mean_load_pct']:.1f} % busy (busiest second {stats['peak_load_pct']:.1f} %), {delay}, "
            f"{stats['queued']} queued now (at most {stats['max_queued']}), {stats['dropped']} dropped, "
            f"{stats['overwritten']} replaced; handed on up to {stats['longest_lag_us'] / 1e3:.2f} ms late")


class BusTiming:
    """A `WireSchedule` on the monotonic clock, with the thread that delivers (one per hub, i.e. per bus)."""

    def __init__(self, fan_out: FanOut, bitrate: int, name: str = "a", per_id_sources: Iterable[Any] = (),
                 fifo_frames: int = FIFO_FRAMES, batch_s: float = BATCH_S,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.name = name
        self.batch_ns = round(batch_s * 1e9)
        self._fan_out = fan_out
        self._clock = clock
        self.schedule = WireSchedule(bitrate, clock(), fifo_frames, per_id_sources)
        self.longest_lag_ns = 0  # how late this thread handed a frame on, after its last bit (real time)
        self._cond = threading.Condition()
        self._target: int | None = None  # when the sleeping thread wakes; None: it is awake
        self._not_before = 0  # the last wake + batch_ns
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"sim-wire-{name}", daemon=True)

    def start(self) -> None:
        """Start delivering."""
        self._thread.start()

    def stop(self) -> None:
        """Stop and join the thread; frames still queued are dropped (idempotent)."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def offer(self, source: Any, frames: list[Frame]) -> None:
        """Frames a station sends now (the hub's transmit)."""
        with self._cond:
            schedule = self.schedule
            schedule.offer(source, frames, self._clock())
            target = self._target
            if target is not None:
                event = schedule.next_event_ns()
                if schedule.ready or (event is not None and max(event, self._not_before) < target):
                    self._cond.notify()

    def stats(self, reset: bool = False) -> dict[str, Any]:
        """The wire's figures (WireSchedule.stats) and the thread's longest delivery lag (µs); `reset`: then
        start the peaks again."""
        with self._cond:
            now = self._clock()
            out = {"bus": self.name, **self.schedule.stats(now), "longest_lag_us": round(self.longest_lag_ns / 1e3, 1)}
            if reset:
                self.schedule.reset(now)
                self.longest_lag_ns = 0
        return out

    def _run(self) -> None:
        forever = 1 << 62
        while True:
            with self._cond:
                while True:
                    if self._stopping:
                        return
                    now = self._clock()
                    self.schedule.advance(now)
                    ready = self.schedule.take_ready()
                    if ready:
                        break
                    event = self.schedule.next_event_ns()
                    self._target = forever if event is None else max(event, self._not_before)
                    self._cond.wait(None if event is None else max(0, self._target - now) / 1e9)
                    self._target = None
                self.longest_lag_ns = max(self.longest_lag_ns, now - ready[0][0])
                self._not_before = now + self.batch_ns
            self._deliver(ready)

    def _deliver(self, ready: list[tuple[int, Any, Frame]]) -> None:
        """Hand frames on in the wire's order, one call per run of frames from the same station."""
        k = 0
        while k < len(ready):
            source = ready[k][1]
            j = k
            while j < len(ready) and ready[j][1] is source:
                j += 1
            self._fan_out(source, [frame for _, _, frame in ready[k:j]])
            k = j
