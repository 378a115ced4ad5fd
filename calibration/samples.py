"""Calibration samples: six leg readings and one measured platform pose each, independent of the file format.

A `SampleSet` holds mm and rad. CSV files hold mm and degrees with the header
`s1,s2,s3,s4,s5,s6,x,y,z,roll,pitch,yaw`; optional columns are the pose covariance
(`cov_x_x`, `cov_x_y`, ... 21 upper-triangle entries in mm², mm·deg, deg²), the raw tooling balls
(`ball1_x, ball1_y, ball1_z, ...`, base frame, mm) and any extra column (`pose_id`, ...), kept as text.
Writes are atomic (temp file, then rename); a malformed file raises `SampleFormatError` naming file, line, column.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError, SampleFormatError
from kinematics import atomic_write_text

Readings = NDArray[np.float64]  # (N, 6) mm
Poses = NDArray[np.float64]  # (N, 6) mm, rad
Covariances = NDArray[np.float64]  # (N, 6, 6) mm², mm·rad, rad²
BallPoints = NDArray[np.float64]  # (N, M, 3) base frame, mm
Whitening = NDArray[np.float64]  # (N, 6, 6) U with UᵀU = C⁻¹

READING_COLUMNS = ("s1", "s2", "s3", "s4", "s5", "s6")
POSE_COLUMNS = ("x", "y", "z", "roll", "pitch", "yaw")
SAMPLE_COLUMNS = READING_COLUMNS + POSE_COLUMNS
COVARIANCE_COLUMNS = tuple(f"cov_{POSE_COLUMNS[i]}_{POSE_COLUMNS[j]}" for i in range(6) for j in range(i, 6))
_BALL_COLUMN = re.compile(r"^ball(\d+)_([xyz])$")
_TO_RAD = np.array([1.0, 1.0, 1.0, math.pi / 180, math.pi / 180, math.pi / 180])

@dataclass(frozen=True, eq=False)
class SampleSet:
    """N calibration samples: readings (N, 6) mm, poses (N, 6) mm/rad, optional covariances, balls, extra columns."""

    readings: Readings
    poses: Poses
    covariances: Covariances | None = None
    balls: BallPoints | None = None
    extra: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        readings = _frozen(self.readings, "readings")
        poses = _frozen(self.poses, "poses")
        n = readings.shape[0]
        if readings.ndim != 2 or readings.shape[1] != 6 or poses.shape != readings.shape:
            raise CalibrationError(f"samples need readings and poses of shape (N, 6); got {readings.shape} and "
                                   f"{poses.shape}. Fix: give one row of six readings and one pose per sample")
        object.__setattr__(self, "readings", readings)
        object.__setattr__(self, "poses", poses)
        if self.covariances is not None:
            cov = _frozen(self.covariances, "covariances")
            if cov.shape != (n, 6, 6):
                raise CalibrationError(f"covariances must have shape ({n}, 6, 6), got {cov.shape}")
            object.__setattr__(self, "covariances", cov)
        if self.balls is not None:
            balls = _frozen(self.balls, "balls")
            if balls.ndim != 3 or balls.shape[0] != n or balls.shape[2] != 3:
                raise CalibrationError(f"balls must have shape ({n}, M, 3), got {balls.shape}")
            object.__setattr__(self, "balls", balls)
        extra = {str(k): tuple(str(x) for x in v) for k, v in self.extra.items()}
        for key, values in extra.items():
            if len(values) != n:
                raise CalibrationError(f"extra column '{key}' has {len(values)} values for {n} samples")
        object.__setattr__(self, "extra", extra)

    def __len__(self) -> int:
        return int(self.readings.shape[0])

    def subset(self, indices: ArrayLike) -> SampleSet:
        """The samples at `indices` (an index array or a boolean mask), in that order."""
        idx = np.arange(len(self))[np.asarray(indices)]
        return SampleSet(
            self.readings[idx], self.poses[idx],
            None if self.covariances is None else self.covariances[idx],
            None if self.balls is None else self.balls[idx],
            {k: tuple(v[i] for i in idx) for k, v in self.extra.items()},
        )

    def with_covariances(self, covariances: ArrayLike) -> SampleSet:
        """A copy with the pose covariances (N, 6, 6) in mm², mm·rad, rad² replaced."""
        return replace(self, covariances=np.asarray(covariances, dtype=np.float64))

    def label(self, index: int) -> str:
        """How reports name sample `index` (0-based): 'sample 5 (pose_id=12)'."""
        tags = ", ".join(f"{k}={v[index]}" for k, v in self.extra.items() if k.endswith("id"))
        return f"sample {index}" + (f" ({tags})" if tags else "")

    @cached_property
    def whitening(self) -> Whitening:
        """U (N, 6, 6) with UᵀU = C⁻¹ per sample, so U·e is the pose error in units of its own sigma."""
        if self.covariances is None:
            raise CalibrationError("these samples carry no pose covariances. Fix: measure the balls, or call "
                                   "with_covariances(...) (identify() does this from the ball noise)")
        try:
            information = np.linalg.inv(self.covariances)
            information = 0.5 * (information + np.swapaxes(information, 1, 2))
            upper = np.swapaxes(np.linalg.cholesky(information), 1, 2)
        except np.linalg.LinAlgError:
            bad = [i for i in range(len(self)) if np.any(np.linalg.eigvalsh(self.covariances[i]) <= 0)]
            raise CalibrationError(f"pose covariance of {self.label(bad[0] if bad else 0)} is not positive "
                                   "definite. Fix: check the covariance columns (mm², mm·deg, deg²)") from None
        return np.ascontiguousarray(upper)


def _frozen(value: ArrayLike, name: str) -> NDArray[np.float64]:
    array = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise CalibrationError(f"sample {name} contain NaN or infinity. Fix: drop or re-measure those samples")
    array.setflags(write=False)
    return array


def _covariance_to_display(cov: Covariances) -> NDArray[np.float64]:
    return cov / np.outer(_TO_RAD, _TO_RAD)


def _covariance_from_display(cov: NDArray[np.float64]) -> Covariances:
    return cov * np.outer(_TO_RAD, _TO_RAD)


def _number(value: float) -> str:
    text = repr(float(value))
    return "0.0" if text == "-0.0" else text


class _Table:
    """A parsed CSV: header, rows and their line numbers, with errors that name file, line and column."""

    def __init__(self, path: str, text: str, required: Sequence[str]) -> None:
        self.path = path
        reader = csv.reader(io.StringIO(text))
        self.rows: list[list[str]] = []
        self.lines: list[int] = []
        header: list[str] | None = None
        header_line = 1
        for row in reader:
            if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue
            if header is None:
                header, header_line = [c.strip() for c in row], reader.line_num
                continue
            self.rows.append(row)
            self.lines.append(reader.line_num)
        if header is None:
            raise SampleFormatError(path, 1, "", "the file is empty", "write the header " + ",".join(required))
        self.header = header
        seen: set[str] = set()
        for name in header:
            if name in seen:
                raise SampleFormatError(path, header_line, name, "the column appears twice", "keep one of them")
            seen.add(name)
        for name in required:
            if name not in seen:
                raise SampleFormatError(path, header_line, name, "missing column",
                                        "the header must contain " + ",".join(required))
        if not self.rows:
            raise SampleFormatError(path, header_line + 1, "", "no data rows", "add one row per sample")
        for row, line in zip(self.rows, self.lines, strict=True):
            if len(row) != len(header):
                raise SampleFormatError(path, line, "", f"the row has {len(row)} fields, the header {len(header)}",
                                        "give every row one value per header column")
        self.index = {name: i for i, name in enumerate(header)}

    def numbers(self, columns: Sequence[str]) -> NDArray[np.float64]:
        out = np.empty((len(self.rows), len(columns)))
        for r, (row, line) in enumerate(zip(self.rows, self.lines, strict=True)):
            for c, name in enumerate(columns):
                text = row[self.index[name]].strip()
                try:
                    value = float(text)
                except ValueError:
                    raise SampleFormatError(self.path, line, name, f"{text!r} is not a number",
                                            "write a plain decimal number (mm or degrees)") from None
                if not math.isfinite(value):
                    raise SampleFormatError(self.path, line, name, f"{text!r} is not a finite number",
                                            "re-measure this sample or delete its row")
                out[r, c] = value
        return out

    def text(self, column: str) -> tuple[str, ...]:
        return tuple(row[self.index[column]] for row in self.rows)


def _read_text(path: str | os.PathLike[str]) -> tuple[str, str]:
    source = os.fspath(path)
    try:
        return source, Path(source).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{source}: no such file. Fix: give an existing CSV file") from None
    except UnicodeDecodeError as error:
        raise CalibrationError(f"{source}: not a UTF-8 text file ({error}). Fix: export the samples as CSV") from None


def read_samples_csv(path: str | os.PathLike[str]) -> SampleSet:
    """Read samples from CSV (mm, degrees; header s1..s6,x,y,z,roll,pitch,yaw [+ cov_*, ball*_*, extras])."""
    source, text = _read_text(path)
    table = _Table(source, text, SAMPLE_COLUMNS)
    readings = table.numbers(READING_COLUMNS)
    poses = table.numbers(POSE_COLUMNS) * _TO_RAD
    used = set(SAMPLE_COLUMNS)
    covariances = None
    present = [c for c in COVARIANCE_COLUMNS if c in table.index]
    if present:
        missing = [c for c in COVARIANCE_COLUMNS if c not in table.index]
        if missing:
            raise SampleFormatError(source, 1, missing[0], "covariance columns are incomplete",
                                    "give all 21 upper-triangle columns cov_x_x ... cov_yaw_yaw or none")
        upper = table.numbers(COVARIANCE_COLUMNS)
        cov = np.zeros((len(table.rows), 6, 6))
        iu = np.triu_indices(6)
        cov[:, iu[0], iu[1]] = upper
        cov = cov + np.swapaxes(np.triu(cov, 1), 1, 2)
        for r in range(cov.shape[0]):
            if np.any(np.linalg.eigvalsh(cov[r]) <= 0):
                raise SampleFormatError(source, table.lines[r], "cov_x_x", "the pose covariance is not positive "
                                        "definite", "write the covariance in mm², mm·deg and deg²")
        covariances = _covariance_from_display(cov)
        used.update(COVARIANCE_COLUMNS)
    balls = None
    ball_ids = sorted({int(m.group(1)) for c in table.header if (m := _BALL_COLUMN.match(c))})
    if ball_ids:
        columns = [f"ball{j}_{a}" for j in range(1, len(ball_ids) + 1) for a in "xyz"]
        missing = [c for c in columns if c not in table.index]
        if missing or ball_ids != list(range(1, len(ball_ids) + 1)):
            raise SampleFormatError(source, 1, missing[0] if missing else f"ball{ball_ids[-1]}_x",
                                    "ball columns are incomplete", "give ball1_x, ball1_y, ball1_z, ... for "
                                    "every ball numbered from 1 without gaps")
        balls = table.numbers(columns).reshape(len(table.rows), len(ball_ids), 3)
        used.update(columns)
    extra = {c: table.text(c) for c in table.header if c not in used}
    return SampleSet(readings, poses, covariances, balls, extra)


def samples_to_csv(samples: SampleSet) -> str:
    """The samples as CSV text (mm, degrees), covariance, ball and extra columns included when present."""
    header = list(SAMPLE_COLUMNS)
    blocks = [samples.readings, samples.poses / _TO_RAD]
    if samples.covariances is not None:
        header += COVARIANCE_COLUMNS
        iu = np.triu_indices(6)
        blocks.append(_covariance_to_display(samples.covariances)[:, iu[0], iu[1]])
    if samples.balls is not None:
        header += [f"ball{j}_{a}" for j in range(1, samples.balls.shape[1] + 1) for a in "xyz"]
        blocks.append(samples.balls.reshape(len(samples), -1))
    numbers = np.concatenate(blocks, axis=1)
    header += list(samples.extra)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    for r in range(len(samples)):
        writer.writerow([_number(v) for v in numbers[r]] + [samples.extra[k][r] for k in samples.extra])
    return out.getvalue()


def write_samples_csv(path: str | os.PathLike[str], samples: SampleSet) -> None:
    """Write samples to CSV atomically (temp file, then rename); mm and degrees."""
    atomic_write_text(path, samples_to_csv(samples))


def read_poses_csv(path: str | os.PathLike[str]) -> tuple[Poses, dict[str, tuple[str, ...]]]:
    """Poses (N, 6) mm/rad from a CSV with columns x,y,z,roll,pitch,yaw (mm, degrees), plus extra columns."""
    source, text = _read_text(path)
    table = _Table(source, text, POSE_COLUMNS)
    poses = table.numbers(POSE_COLUMNS) * _TO_RAD
    return poses, {c: table.text(c) for c in table.header if c not in POSE_COLUMNS}


def write_poses_csv(path: str | os.PathLike[str], poses: ArrayLike,
                    extra: Mapping[str, Sequence[str]] | None = None) -> None:
    """Write (N, 6) poses in mm/rad as CSV x,y,z,roll,pitch,yaw in mm and degrees, atomically."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    if not np.all(np.isfinite(p)):
        raise CalibrationError("poses contain NaN or infinity; nothing written")
    extra = dict(extra or {})
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([*POSE_COLUMNS, *extra])
    for r, row in enumerate(p / _TO_RAD):
        writer.writerow([_number(v) for v in row] + [str(extra[k][r]) for k in extra])
    atomic_write_text(path, out.getvalue())
