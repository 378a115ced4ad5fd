"""A time-stamped trajectory file played through the follow path (`stewart follow --file TRAJ.csv`).

Columns `t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg` (a header line with these names; `#` comments and blank
lines skipped), times strictly increasing. `FileSource` is a SampleSource: each read gives the pose at the time
since `start`, linearly interpolated between rows, one new sample (sequence) per read; `loop` repeats the file.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hil.follow.udp import FollowError
from hil.loop import StreamSample
from kinematics import pose_from_display

COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")
_FIX_HEADER = f"Fix: the first line must be the header {','.join(COLUMNS)}"


def load_trajectory(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Times (N,) s from 0 and poses (N, 6) mm, rad of a trajectory CSV; FollowError (line and fix) if bad."""
    rows: list[tuple[int, list[str]]] = []
    try:
        with open(path, encoding="utf-8", newline="") as stream:
            for number, row in enumerate(csv.reader(stream), start=1):
                if row and any(cell.strip() for cell in row) and not row[0].lstrip().startswith("#"):
                    rows.append((number, [cell.strip() for cell in row]))
    except UnicodeDecodeError:
        raise FollowError(f"{path}: not a text CSV file. Fix: give a CSV with the columns {','.join(COLUMNS)}") \
            from None
    if not rows:
        raise FollowError(f"{path}: empty. {_FIX_HEADER}, then one line per sample")
    line, header = rows[0]
    if tuple(header) != COLUMNS:
        raise FollowError(f"{path}, line {line}: header {','.join(header)!r}. {_FIX_HEADER}")
    if len(rows) < 2:
        raise FollowError(f"{path}: no samples after the header. Fix: add lines t_s,x,y,z,roll,pitch,yaw")
    table = np.empty((len(rows) - 1, 7))
    for k, (line, row) in enumerate(rows[1:]):
        if len(row) != 7 or not row[0]:
            raise FollowError(f"{path}, line {line}: {len(row)} values{' and no time' if row and not row[0] else ''}"
                              ". Fix: give all seven values t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg")
        try:
            values = [float(cell) for cell in row]
        except ValueError:
            raise FollowError(f"{path}, line {line}: {','.join(row)!r} is not seven numbers. "
                              "Fix: numbers only (mm, degrees, seconds)") from None
        if not all(math.isfinite(v) for v in values):
            raise FollowError(f"{path}, line {line}: a value is not finite. Fix: finite numbers only")
        if k and values[0] <= table[k - 1, 0]:
            raise FollowError(f"{path}, line {line}: time {values[0]:g} s does not come after "
                              f"{table[k - 1, 0]:g} s. Fix: times must increase from line to line")
        table[k] = values
    times = table[:, 0] - table[0, 0]
    poses = np.array([pose_from_display(row) for row in table[:, 1:]])
    return times, poses


class FileSource:
    """The trajectory's pose at the time since `start()`, a new sample per read (a SampleSource)."""

    def __init__(self, times: NDArray[np.float64], poses: NDArray[np.float64], loop: bool = False) -> None:
        self.times, self.poses, self.loop = times, poses, loop
        self.duration = float(times[-1])
        self._start_ns = 0
        self._sequence = 0

    def start(self, now_ns: int | None = None) -> None:
        """The trajectory's time 0 is now (monotonic ns)."""
        self._start_ns = time.monotonic_ns() if now_ns is None else now_ns

    def done(self, now_ns: int | None = None) -> bool:
        """Whether the trajectory has played to its end (never with `loop`)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        return bool(self._start_ns) and not self.loop and (now - self._start_ns) / 1e9 >= self.duration

    def newest(self) -> StreamSample | None:
        """The pose at this instant of the trajectory; None before `start()`."""
        if not self._start_ns:
            return None
        now = time.monotonic_ns()
        t = (now - self._start_ns) / 1e9
        if self.loop and self.duration > 0:
            t %= self.duration
        t = min(t, self.duration)
        k = int(np.searchsorted(self.times, t, side="right")) - 1
        k = min(max(k, 0), len(self.times) - 2) if len(self.times) > 1 else 0
        if len(self.times) == 1:
            pose = self.poses[0]
        else:
            f = (t - self.times[k]) / (self.times[k + 1] - self.times[k])
            pose = self.poses[k] + min(max(f, 0.0), 1.0) * (self.poses[k + 1] - self.poses[k])
        self._sequence += 1
        return StreamSample(self._sequence, (now - self._start_ns) / 1e9, pose, now)
