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

import numpy as np

from hil.log import format as fmt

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
        first = follow.stdout.readline()
        assert first.startswith("follow: listening"), first + (follow.stderr.read() if follow.stderr else "")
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
    streamed = np.array([r["streamed_mm_deg"] for r in rows])[500:]
    measured = np.array([r["measured_mm_deg"] for r in rows])[500:]
    shifts = [np.sqrt(np.mean((measured[d:] - streamed[:len(streamed) - d]) ** 2, axis=0)) for d in range(40)]
    best = int(np.argmin([rms[0] + rms[2] for rms in shifts]))
    rms = shifts[best]
    return {"follow_rms_position_mm": float(rms[:3].max()), "follow_rms_orientation_deg": float(rms[3:].max()),
            "follow_latency_removed_cycles": float(best),
            "follow_latency_p50_ms": float(summary.group(6)), "follow_latency_p99_ms": float(summary.group(7)),
            "follow_feedback_percent": float(share.group(1)) if share else float("nan"),
            "follow_received": float(summary.group(1)), "follow_followed": float(summary.group(2))}


BENCHMARKS = {"follow_sweep": follow_sweep}
