"""A study described in a small TOML file, its resume journal and its table file.

```toml
[study]
trials = 200
seed = 0
geometry = "default.toml"          # relative to this file, else a shipped config
models = ["48"]                    # the first fills the tables
validation_poses = 50
noise_variances = [0.0001, 0.001, 0.01, 0.1]   # mm² on each ball coordinate
[parameter_sets]                   # name = deviation variance, mm²
I = 0.01
[pose_sets]                        # number = method and pose count
1 = { method = "factorial" }
2 = { method = "coordinate-exchange", count = 100 }
```

The journal (JSON lines) holds a header with the study's content hash, then one line per finished trial,
flushed as it ends. The hash covers everything that changes a trial's numbers (not the trial count, since a
trial's seeds do not depend on it), so more trials reuse the old ones and any other change starts afresh.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from calibration import METHODS
from calibration.errors import CalibrationError
from calibration.study.paper import NOISE_VARIANCES, PARAMETER_SETS
from calibration.study.runner import StudyResult
from calibration.study.trials import POSE_SETS, TrialOutcome, outcome_from_json, outcome_to_json
from configs import shipped_path
from kinematics import atomic_write_text

JOURNAL_FORMAT = "stewart-study-trials/1"
TABLE_FORMATS = ("csv", "parquet")


@dataclass(frozen=True)
class StudySpec:
    """The axes of a study: parameter sets, noise levels, pose sets (method, count), models and trials."""

    trials: int = 20
    seed: int = 0
    geometry: str | None = None  # resolved path, None: the caller's
    models: tuple[str, ...] = ("48",)
    validation_poses: int = 50
    noise_variances: tuple[float, ...] = NOISE_VARIANCES
    parameter_sets: dict[str, float] = field(default_factory=lambda: dict(PARAMETER_SETS))
    pose_sets: dict[int, tuple[str, int]] = field(default_factory=lambda: dict(POSE_SETS))

    def rows(self) -> int:
        """Rows of the tables: sets × pose sets × noise levels."""
        return len(self.parameter_sets) * len(self.pose_sets) * len(self.noise_variances)


def _fail(path: Path, what: str) -> CalibrationError:
    return CalibrationError(f"{path}: {what}. Fix: see the study file format in docs/study.md")


def load_study_file(path: str | os.PathLike[str]) -> StudySpec:
    """Read and check a study TOML file."""
    source = Path(path)
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise _fail(source, f"not valid TOML ({error})") from None
    unknown = set(data) - {"study", "parameter_sets", "pose_sets"}
    study = data.get("study", {})
    unknown |= {f"study.{k}" for k in set(study) - {"trials", "seed", "geometry", "models", "validation_poses",
                                                    "noise_variances"}}
    if unknown:
        raise _fail(source, f"unknown keys {', '.join(sorted(unknown))}")
    geometry = study.get("geometry")
    if geometry is not None:
        near = source.parent / str(geometry)
        geometry = str(near if near.exists() else shipped_path(str(geometry)))
        if not Path(geometry).exists():
            raise _fail(source, f"geometry {study['geometry']!r} is neither beside the study file nor shipped")
    sets = {str(k): float(v) for k, v in data.get("parameter_sets", PARAMETER_SETS).items()}
    poses: dict[int, tuple[str, int]] = {}
    for number, item in data.get("pose_sets", {str(k): {"method": m, "count": c} for k, (m, c) in POSE_SETS.items()}
                                 ).items():
        if not str(number).isdigit() or not isinstance(item, dict) or item.get("method") not in METHODS:
            raise _fail(source, f"pose set {number!r} needs a number and method = one of {', '.join(METHODS)}")
        count = 64 if item["method"] == "factorial" else int(item.get("count", 100))
        poses[int(number)] = (str(item["method"]), count)
    spec = StudySpec(trials=int(study.get("trials", 20)), seed=int(study.get("seed", 0)), geometry=geometry,
                     models=tuple(str(m) for m in study.get("models", ["48"])),
                     validation_poses=int(study.get("validation_poses", 50)),
                     noise_variances=tuple(float(v) for v in study.get("noise_variances", NOISE_VARIANCES)),
                     parameter_sets=sets, pose_sets=poses)
    if spec.trials < 1 or not sets or not poses or not spec.noise_variances or not spec.models:
        raise _fail(source, "needs trials ≥ 1 and at least one parameter set, pose set, noise level and model")
    if any(not (v > 0 and math.isfinite(v)) for v in sets.values()) or any(
            not (v >= 0 and math.isfinite(v)) for v in spec.noise_variances):
        raise _fail(source, "variances must be finite, deviation variances > 0 and noise variances ≥ 0 (mm²)")
    return spec


def study_hash(spec: StudySpec, geometry_text: str) -> str:
    """The content hash that keys a journal: every axis but the trial count, and the geometry file's text."""
    fields = asdict(spec)
    fields.pop("trials")
    fields.pop("geometry")
    fields["pose_sets"] = sorted((k, list(v)) for k, v in spec.pose_sets.items())
    text = json.dumps(fields, sort_keys=True) + "\n" + geometry_text
    return hashlib.sha256(text.encode()).hexdigest()


class Journal:
    """The resume file: a header line with the study hash, then one JSON line per finished trial."""

    def __init__(self, path: str | os.PathLike[str], digest: str) -> None:
        self.path, self.digest = Path(path), digest
        self._handle: TextIO | None = None

    def read(self) -> dict[tuple[str, int], TrialOutcome]:
        """The finished trials (a torn last line is ignored); CalibrationError when the study has changed."""
        if not self.path.exists():
            return {}
        lines = self.path.read_text(encoding="utf-8").splitlines()
        try:
            header = json.loads(lines[0]) if lines else {}
        except json.JSONDecodeError:
            header = {}
        if header.get("format") != JOURNAL_FORMAT or header.get("study") != self.digest:
            raise CalibrationError(f"{self.path}: holds the trials of another study (or of this one before it "
                                   "changed). Fix: give --force to start afresh, or another --out")
        found: dict[tuple[str, int], TrialOutcome] = {}
        for line in lines[1:]:
            try:
                item = json.loads(line)
            except json.JSONDecodeError:
                break  # the trial being written when the study stopped
            found[(str(item["key"][0]), int(item["key"][1]))] = outcome_from_json(item)
        return found

    def open(self, fresh: bool) -> Journal:
        """Start a new journal (fresh) or append to this study's own."""
        if fresh or not self.path.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._handle = self.path.open("w", encoding="utf-8")
            self._write({"format": JOURNAL_FORMAT, "study": self.digest})
        else:
            kept = self.path.read_text(encoding="utf-8")
            if kept and not kept.endswith("\n"):
                kept = kept[: kept.rfind("\n") + 1]  # drop a torn last line before appending
                atomic_write_text(self.path, kept)
            self._handle = self.path.open("a", encoding="utf-8")
        return self

    def append(self, key: tuple[str, int], outcome: TrialOutcome) -> None:
        """Record one finished trial, flushed to disk."""
        self._write({"key": list(key), **outcome_to_json(outcome)})

    def _write(self, item: Mapping[str, Any]) -> None:
        assert self._handle is not None, "journal not open"
        self._handle.write(json.dumps(item) + "\n")
        self._handle.flush()
        os.fsync(self._handle.fileno())

    def close(self) -> None:
        """Close the file."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None


TABLE_COLUMNS = ("parameter_set", "deviation_variance", "pose_set", "method", "poses", "noise_variance", "trials",
                 "estimation_rms", "position_rms", "orientation_rms", "estimation_reduction", "position_reduction",
                 "orientation_reduction", "floor_position", "floor_orientation", "failures",
                 "paper_position_reduction", "paper_orientation_reduction")


def table_records(result: StudyResult) -> list[dict[str, Any]]:
    """One record per row (mm, degrees, fractions; the paper's reductions in % where it has the row)."""
    sets = result.settings["parameter_sets"]
    definitions = result.settings["pose_set_definitions"]
    records = []
    for r in result.rows:
        paper = r.paper()
        record: dict[str, Any] = {
            "parameter_set": r.parameter_set, "deviation_variance": sets[r.parameter_set], "pose_set": r.pose_set,
            "method": definitions[r.pose_set][0], "poses": definitions[r.pose_set][1],
            "noise_variance": r.noise_variance, "trials": result.settings["trials"],
            "estimation_rms": r.estimation_rms, "position_rms": r.position_rms, "orientation_rms": r.orientation_rms,
            "estimation_reduction": r.estimation_reduction, "position_reduction": r.position_reduction,
            "orientation_reduction": r.orientation_reduction, "floor_position": r.floor_position,
            "floor_orientation": r.floor_orientation, "failures": r.failures,
            "paper_position_reduction": math.nan if paper is None else paper[3],
            "paper_orientation_reduction": math.nan if paper is None else paper[5]}
        record.update({f"position_rms_{m}": v for m, v in r.extra_position_rms.items()})
        records.append(record)
    return records


def table_csv(result: StudyResult) -> str:
    """The rows as CSV, every float in full (repr) so that two runs compare byte for byte."""
    records = table_records(result)
    columns = list(TABLE_COLUMNS) + [k for k in (records[0] if records else {}) if k not in TABLE_COLUMNS]
    lines = [",".join(columns)]
    lines += [",".join(repr(v) if isinstance(v, float) else str(v) for v in (rec[c] for c in columns))
              for rec in records]
    return "\n".join(lines) + "\n"


def write_table(path: str | os.PathLike[str], result: StudyResult) -> None:
    """The rows as CSV or, for a .parquet name, Parquet (needs pyarrow); written atomically."""
    target = Path(path)
    if target.suffix != ".parquet":
        atomic_write_text(target, table_csv(result))
        return
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise CalibrationError("a .parquet table needs pyarrow. Fix: pip install pyarrow, or write .csv") from None
    temporary = target.with_name(f".{target.name}.tmp")
    pq.write_table(pa.Table.from_pylist(table_records(result)), temporary)
    temporary.replace(target)
