"""`stewart cmm measure`: probe tooling balls on an I++ DME CMM, fit their spheres, write the centres.

    stewart cmm measure --cmm ipp://HOST:PORT --balls BALLS.toml -o centres.csv [--cmm-tool NAME] [--cmm-home]

BALLS.toml holds one [[ball]] table per ball: id, centre_mm = [x, y, z] (nominal, CMM frame, good to a few mm)
and radius_mm. The CSV has the columns id,x_mm,y_mm,z_mm,radius_mm,rms_um,points: the fitted centre (CMM frame),
the ball's fitted radius (tip-centre sphere minus the tip radius), the rms of the radial residuals in µm and the
number of points. A ball that cannot be measured writes nothing and says which and why.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Iterator
from types import FrameType
from typing import Any

from tqdm import tqdm

from drivers.cmm import CMMMeasurement, IppCMM, is_ipp, read_balls_file
from drivers.errors import CMMError
from hil.cli.options import add_force, add_ipp, add_progress, ipp_settings
from hil.cli.outputs import OutputPlan
from kinematics import atomic_write_text

CSV_HEADER = "id,x_mm,y_mm,z_mm,radius_mm,rms_um,points"


def add_subparser(subparsers: Any) -> None:
    """Register `cmm` and its `measure`."""
    cmm = subparsers.add_parser("cmm", help="work with a CMM on its own (I++ DME): measure tooling balls",
                                description="Work with a coordinate measuring machine on its own.")
    commands = cmm.add_subparsers(dest="cmm_command", metavar="COMMAND", required=True)
    measure = commands.add_parser("measure", help="probe tooling balls, fit their spheres, write the centres (CSV)",
                                  description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    measure.add_argument("--cmm", required=True, help="the CMM's I++ server: ipp://HOST:PORT (port 1294 by default; "
                                                      "?log=WIRE.txt writes the wire transcript)")
    measure.add_argument("--balls", required=True, help="BALLS.toml: [[ball]] id, centre_mm, radius_mm")
    measure.add_argument("-o", "--output", required=True, help="the centres CSV to write")
    measure.add_argument("--wide", action="store_true",
                         help="approach and search twice as far: for centres known only roughly (a few mm)")
    add_ipp(measure)
    add_force(measure)
    add_progress(measure)
    measure.set_defaults(run=run_measure, error=measure.error)


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt (as Ctrl-C does), so the session still ends with EndSession."""
    def handler(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def centres_csv(measurement: CMMMeasurement) -> str:
    """The centres CSV text (mm, µm) of a measurement's fitted balls, in measurement order."""
    rows = [CSV_HEADER]
    for ball_id, fit in measurement.fits.items():
        tip = next((p.tip_radius_mm for p in measurement.probes if p.ball == ball_id and p.point is not None), 0.0)
        x, y, z = (float(v) for v in fit.centre)
        rows.append(f"{ball_id},{x:.6f},{y:.6f},{z:.6f},{fit.radius - tip:.6f},{fit.rms * 1e3:.3f},{fit.points}")
    return "\n".join(rows) + "\n"


def run_measure(args: argparse.Namespace) -> int:
    """Measure the balls of --balls and write their centres to -o."""
    if not is_ipp(args.cmm):
        args.error("--cmm must be an I++ server, ipp://HOST:PORT (the serial CMM reports centres itself)")
    settings = ipp_settings(args, args.error)
    OutputPlan().read(args.balls).write(args.output, "ball centres").check(args.force)
    targets = read_balls_file(args.balls)
    with sigterm_interrupts(), tqdm(total=len(targets), desc="balls", unit="ball", disable=args.no_progress,
                                    file=sys.stderr) as bar, IppCMM(args.cmm, settings) as cmm:
        measurement = cmm.measure_balls(targets, wide=args.wide, on_ball=lambda _: bar.update(1))
    if measurement.missing:
        why = "; ".join(f"{k}: {measurement.extra.get('missing.' + k, 'not found')}" for k in measurement.missing)
        raise CMMError(f"{len(measurement.missing)} of {len(targets)} balls not measured ({why}); {args.output} "
                       "not written. Fix: check their centre_mm in the balls file (within a few mm of the truth), "
                       "or give --wide")
    atomic_write_text(args.output, centres_csv(measurement))
    for ball_id, fit in measurement.fits.items():
        sigma = float(max(fit.sigma)) * 1e3
        print(f"{ball_id}: {', '.join(f'{v:.4f}' for v in fit.centre)} mm  ±{sigma:.1f} µm  "
              f"rms {fit.rms * 1e3:.2f} µm  {fit.points} points")
    print(f"{args.output}: {len(measurement.fits)} balls, tool {cmm.tool}, tip radius {cmm.tip_radius_mm:g} mm")
    return 0
