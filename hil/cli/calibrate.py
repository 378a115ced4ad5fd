"""`stewart calibrate`: identify the kinematic parameters from a log or a samples CSV; write the geometry."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from calibration import (
    DEFAULT_BALL_SIGMA_MM,
    NOISE_MODES,
    ROBUST_LOSSES,
    SampleSet,
    cross_validate,
    identify,
    model_mask,
    parameter_table,
    read_samples_csv,
    summary,
    to_dict,
)
from calibration.errors import CalibrationError, IdentifiabilityError
from hil.cli.options import add_force, add_geometry
from hil.cli.outputs import OutputPlan, check_output_folder
from hil.log import format as logformat
from hil.view import CALIBRATION_FIGURES, write_calibration_figures
from kinematics import atomic_write_text, load_geometry, save_geometry

SAMPLE_SUFFIXES = (".csv", ".mcap")


def load_samples(path: str | os.PathLike[str]) -> SampleSet:
    """Samples from a CSV file or from the samples topic of an MCAP log written by `stewart run`."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return read_samples_csv(path)
    if suffix == ".mcap":
        return logformat.read_samples(path)
    raise CalibrationError(f"{os.fspath(path)}: cannot read '{suffix or 'no suffix'}' sample files. Fix: give a "
                      f"{' or '.join(SAMPLE_SUFFIXES)} file (a log from 'stewart run' or 'stewart export')")


def write_json(path: str | os.PathLike[str], data: Any) -> None:
    """Write `data` as indented JSON, atomically."""
    atomic_write_text(path, json.dumps(data, indent=2, default=logformat.json_default) + "\n")


def add_subparser(subparsers: Any) -> None:
    """Register `calibrate`."""
    cal = subparsers.add_parser(
        "calibrate", help="identify kinematic parameters from samples, write a calibrated geometry",
        description="Identify 42, 48 or named parameters from calibration samples (an MCAP log from "
                    "'stewart run', or CSV: s1..s6,x,y,z,roll,pitch,yaw in mm and degrees) and write the "
                    "calibrated geometry. Prints the cross-validated Table 4/5 report and the parameters ±σ.")
    cal.add_argument("samples", help="samples file: RUN.mcap or SAMPLES.csv")
    add_geometry(cal, "nominal geometry TOML")
    cal.add_argument("--model", default="48", help="42, 48 or comma-separated names/globs such as "
                     "'leg*.offset,leg*.scale' (default 48)")
    cal.add_argument("--no-prior", action="store_true", help="plain least squares, no tolerance prior")
    cal.add_argument("--robust", nargs="?", const="soft_l1", choices=ROBUST_LOSSES,
                     help="robust loss (default soft_l1 when given without a value)")
    cal.add_argument("-o", "--output", required=True, help="calibrated geometry TOML to write")
    cal.add_argument("--json", metavar="REPORT.json", help="also write the full report as JSON")
    cal.add_argument("--figures", metavar="DIR", help="also write PNG figures here: pose errors before and after, "
                                                      "corrections ±σ, singular values of the error Jacobian")
    cal.add_argument("--ball-sigma", type=float, default=None,
                     help="CMM ball noise in mm to start from when the samples carry no pose covariance; the fit "
                          f"estimates the noise from the residuals (default {DEFAULT_BALL_SIGMA_MM})")
    cal.add_argument("--noise", choices=NOISE_MODES, default="auto",
                     help="auto: estimate the noise scale when the samples carry no covariance, check it when they "
                          "do; estimate: always; fixed: take it as given (default auto)")
    cal.add_argument("--folds", type=int, default=5, help="k of the k-fold validation; 0 skips it (default 5)")
    cal.add_argument("--seed", type=int, default=0, help="seed of the fold split")
    add_force(cal)
    cal.set_defaults(run=run_calibrate)


def run_calibrate(args: argparse.Namespace) -> int:
    """Identify, cross-validate, print the report and write the geometry (and JSON)."""
    OutputPlan().read(args.samples, args.geometry).write(args.output, "calibrated geometry") \
        .write(args.json, "JSON report").check(args.force)
    if args.figures:
        check_output_folder(Path(args.figures), CALIBRATION_FIGURES, args.force)
    geometry = load_geometry(args.geometry)
    samples = load_samples(args.samples)
    prior = not args.no_prior
    result = identify(geometry, samples, args.model, prior, args.robust, ball_sigma_mm=args.ball_sigma,
                      noise=args.noise)
    report = None
    if args.folds:
        models: list[Any] = ["42", "48"]
        if args.model not in models:
            models.append(model_mask(args.model))
        try:
            report = cross_validate(geometry, samples, models, args.folds, prior, args.robust, args.seed,
                                    args.ball_sigma, args.noise)
        except IdentifiabilityError as error:  # the fit itself succeeded; only the folds are too small
            print(f"cross-validation skipped: {error}\n")
    comment = (f"calibrated by stewart calibrate from {Path(args.samples).name}: {len(samples)} samples, "
               f"model {args.model}, prior {'on' if prior else 'off'}, loss {args.robust or 'linear'}\n"
               f"chi2/dof {result.reduced_chi2:.4g}, rank {result.observability.rank}, "
               f"condition {result.observability.condition:.4g}")
    save_geometry(result.geometry, args.output, comment)
    if args.json:
        write_json(args.json, {"calibration": to_dict(result),
                               "validation": None if report is None else report.to_dict()})
    if report is not None:
        print(report.table())
        print()
    print(parameter_table(result))
    print()
    print(summary(result))
    written = [args.output, *([args.json] if args.json else [])]
    if args.figures:
        written += [str(p) for p in write_calibration_figures(args.figures, result, samples)]
    print(f"wrote {', '.join(written)}")
    return 0
