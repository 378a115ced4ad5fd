"""`stewart follow --sim` fed by examples/sine_sender.py (issue 29's 20 s sweep): tracking, latency, feedback.

Tracking: the streamed pose against the measured one on /follow/cycle, after the shift (whole cycles) that makes
them agree best, i.e. with the latency taken out, over the sweep after its first second.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.log import format as fmt
from hil.loop import ControllerConfig

ROOT = Path(__file__).resolve().parents[1]
SWEEP_S = 20.0
SUMMARY = re.compile(r"samples: received (\d+), followed (\d+), outside (\d+), bad (\d+), late (\d+); "
                     r"latency p50 ([\d.]+) ms, p99 ([\d.]+) ms")


def follow_sweep() -> dict[str, float]:
    """The 20 s sweep of issue 29 through the command line, as a user would run it."""
    with tempfile.TemporaryDirectory() as folder:
        log = Path(folder) / "sweep.mcap"
        follow = subprocess.Popen([sys.executable, "-m", "hil.cli", "follow", "--sim", "--udp", "127.0.0.1:25000",
                                   "--feedback", "127.0.0.1:25001", "-o", str(log)], cwd=ROOT, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert follow.stdout is not None
        line = follow.stdout.readline()  # the bus-load lines come first, then where it listens
        while line and not line.startswith("follow: listening"):
            line = follow.stdout.readline()
        if not line:
            raise RuntimeError("stewart follow did not start: " + (follow.stderr.read() if follow.stderr else ""))
        sender = subprocess.run([sys.executable, str(ROOT / "examples" / "sine_sender.py"), "--to", "127.0.0.1:25000",
                                 "--listen", "127.0.0.1:25001", "--duration", str(SWEEP_S)],
                                capture_output=True, text=True, check=True)
        time.sleep(0.2)
        follow.send_signal(signal.SIGTERM)
        out, _ = follow.communicate(timeout=60)
        summary = SUMMARY.search(out)
        assert summary, out
        share = re.search(r"\(([\d.]+) %\)", sender.stdout)
        rows = [m.payload for m in fmt.read_log(log, [fmt.TOPIC_FOLLOW]).topic(fmt.TOPIC_FOLLOW)
                if m.payload["mode"] == "FOLLOWING" and m.payload["measured_mm_deg"]]
    rms, best, stalls = tracking(rows, ControllerConfig().period_ns)
    return {"follow_rms_position_mm": float(rms[:3].max()), "follow_rms_orientation_deg": float(rms[3:].max()),
            "follow_latency_removed_cycles": float(best), "follow_host_stalls": float(stalls),
            "follow_latency_p50_ms": float(summary.group(6)), "follow_latency_p99_ms": float(summary.group(7)),
            "follow_feedback_percent": float(share.group(1)) if share else float("nan"),
            "follow_received": float(summary.group(1)), "follow_followed": float(summary.group(2))}


def tracking(rows: list[dict[str, Any]], period_ns: int, settle_s: float = 0.5
             ) -> tuple[np.ndarray, int, int]:
    """RMS (mm, deg per axis) of measured - streamed with the best shift of whole cycles, that shift, and the host
    stalls; pairs of cycles that a stall separates, and the `settle_s` after a stall or the start, left out."""
    t = np.array([r["t_ns"] for r in rows], dtype=np.int64)
    streamed = np.array([r["streamed_mm_deg"] for r in rows])
    measured = np.array([r["measured_mm_deg"] for r in rows])
    gaps = np.flatnonzero(np.diff(t) > 3 * period_ns)
    since = np.maximum.accumulate(np.where(np.isin(np.arange(len(t)), gaps + 1), t, t[0]))  # last restart
    steady = t - since >= settle_s * 1e9
    results = []
    for d in range(40):
        pair = steady[d:] & (np.abs(t[d:] - t[:len(t) - d] - d * period_ns) < period_ns // 4)
        error = measured[d:][pair] - streamed[:len(t) - d][pair]
        results.append(np.sqrt(np.mean(error**2, axis=0)))
    best = int(np.argmin([r[0] + r[2] for r in results]))
    return results[best], best, len(gaps)


BENCHMARKS = {"follow_sweep": follow_sweep}
