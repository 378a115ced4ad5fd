"""The balls file of `stewart cmm measure`: `[[ball]]` tables with `id`, `centre_mm = [x, y, z]` (nominal, CMM
frame) and `radius_mm`. See docs/ipp-dme.md."""

from __future__ import annotations

import math
import os
import tomllib
from typing import Any

from drivers.cmm.ipp_cmm import BallTarget


def read_balls_file(path: str | os.PathLike[str]) -> dict[str, BallTarget]:
    """Ball targets by id, in file order; ValueError (one line naming the ball and the key, with the fix)."""
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}. Fix: see docs/ipp-dme.md for the balls file") from None
    entries = doc.get("ball")
    unknown = sorted(set(doc) - {"ball"})
    if unknown:
        raise ValueError(f"{path}: unknown table or key {unknown[0]!r}. Fix: the file holds [[ball]] tables only")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: no [[ball]] tables. Fix: add one [[ball]] with id, centre_mm and radius_mm "
                         "per tooling ball")
    out: dict[str, BallTarget] = {}
    for k, entry in enumerate(entries, start=1):
        name = f"ball {k}"
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: {name} is not a table. Fix: write it as [[ball]]")
        ball_id = entry.get("id")
        if not isinstance(ball_id, str) or not ball_id.strip() or not ball_id.isprintable():
            raise ValueError(f"{path}: {name}: key 'id' is missing or not a name. Fix: give id = \"B1\" or the like")
        name = f"ball {ball_id!r}"
        if ball_id in out:
            raise ValueError(f"{path}: {name}: key 'id' repeats an earlier ball. Fix: give every ball its own id")
        extra = sorted(set(entry) - {"id", "centre_mm", "radius_mm"})
        if extra:
            raise ValueError(f"{path}: {name}: unknown key {extra[0]!r}. Fix: use id, centre_mm and radius_mm")
        centre = entry.get("centre_mm")
        if not (isinstance(centre, list) and len(centre) == 3 and all(_finite(v) for v in centre)):
            raise ValueError(f"{path}: {name}: key 'centre_mm' is missing or not three finite numbers. "
                             "Fix: write centre_mm = [x, y, z] in mm, CMM frame")
        radius: Any = entry.get("radius_mm")
        if not (_finite(radius) and float(radius) > 0):
            raise ValueError(f"{path}: {name}: key 'radius_mm' is missing or not a positive finite number. "
                             "Fix: write radius_mm = the ball's radius in mm")
        out[ball_id] = BallTarget((float(centre[0]), float(centre[1]), float(centre[2])), float(radius))
    return out


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
