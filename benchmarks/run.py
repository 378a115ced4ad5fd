"""Run the benchmarks and print one JSON object of figures: `python benchmarks/run.py [NAME ...] --json`.

Each `benchmarks/bench_*.py` module exposes `BENCHMARKS: dict[str, Callable[[], dict[str, float]]]`.
A NAME selects a benchmark group by its key. Figures are medians over several runs; ratios are against a
baseline measured in the same run. Never part of the tests.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

BenchFn = Callable[[], dict[str, float]]


def discover() -> dict[str, BenchFn]:
    """Every benchmark group of every `bench_*.py` beside this file, by name."""
    here = Path(__file__).resolve().parent
    sys.path.insert(0, str(here.parent))
    groups: dict[str, BenchFn] = {}
    for path in sorted(here.glob("bench_*.py")):
        spec = importlib.util.spec_from_file_location(path.stem, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        groups.update(module.BENCHMARKS)
    return groups


def main(argv: list[str] | None = None) -> int:
    """Run the chosen groups (default: all but the long ones) and print their figures."""
    groups = discover()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="benchmark groups: " + ", ".join(sorted(groups)))
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)
    long_running = {"soak", "campaign_completion"}  # 10 and ~16 minutes
    names = args.names or [n for n in sorted(groups) if n not in long_running]
    unknown = [n for n in names if n not in groups]
    if unknown:
        parser.error(f"unknown benchmark {', '.join(unknown)}; choose from {', '.join(sorted(groups))}")
    figures: dict[str, float] = {}
    for name in names:
        start = time.perf_counter()
        figures.update(groups[name]())
        print(f"[{name}: {time.perf_counter() - start:.1f} s]", file=sys.stderr)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        width = max((len(k) for k in figures), default=0)
        for key, value in figures.items():
            print(f"{key:<{width}}  {value:.6g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
