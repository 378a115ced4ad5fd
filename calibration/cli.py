"""`stewart calibrate`, `stewart poses` and `stewart study`: thin wrappers over the calibration library."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError, IdentifiabilityError
from calibration.identify import DEFAULT_BALL_SIGMA_MM, ROBUST_LOSSES, identify
from calibration.model import model_mask
from calibration.observability import INDEX_KINDS, pose_set_figures
from calibration.poses import DEFAULT_MARGIN_MM, METHODS, generate_poses
from calibration.samples import load_samples, write_poses_csv
from calibration.study import NOISE_VARIANCES, PARAMETER_SETS, POSE_SETS, run_study
from calibration.validate import cross_validate
from kinematics import (
    Geometry,
    GeometryError,
    atomic_write_text,
    default_geometry_path,
    load_geometry,
    save_geometry,
)


def _add_geometry(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--geometry", default=str(default_geometry_path()),
                        help="nominal geometry TOML (default: the shipped configs/default.toml)")


def _csv_list(kind: type, choices: Sequence[Any] | None = None) -> Any:
    def parse(text: str) -> list[Any]:
        try:
            values = [kind(v.strip()) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a comma-separated list of {kind.__name__}") from None
        bad = [v for v in values if choices is not None and v not in choices]
        if bad or not values:
            raise argparse.ArgumentTypeError(f"'{text}': choose from {', '.join(str(c) for c in choices or [])}")
        return values
    return parse


def build_parser() -> argparse.ArgumentParser:
    """Parser for `stewart calibrate`, `stewart poses` and `stewart study`."""
    parser = argparse.ArgumentParser(prog="stewart", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    cal = sub.add_parser("calibrate", help="identify the kinematic parameters from samples",
                         description="Identify 42, 48 or named parameters from calibration samples (CSV: "
                                     "s1..s6,x,y,z,roll,pitch,yaw in mm and degrees) and write the calibrated "
                                     "geometry. Prints the cross-validated Table 4/5 report and the parameters ±σ.")
    cal.add_argument("samples", help="samples file (.csv; the HIL log format adds .mcap)")
    _add_geometry(cal)
    cal.add_argument("--model", default="48", help="42, 48 or comma-separated names/globs such as "
                     "'leg*.offset,leg*.scale' (default 48)")
    cal.add_argument("--no-prior", action="store_true", help="plain least squares, no tolerance prior")
    cal.add_argument("--robust", nargs="?", const="soft_l1", choices=ROBUST_LOSSES,
                     help="robust loss (default soft_l1 when given without a value)")
    cal.add_argument("-o", "--output", required=True, help="calibrated geometry TOML to write")
    cal.add_argument("--json", metavar="REPORT.json", help="also write the full report as JSON")
    cal.add_argument("--ball-sigma", type=float, default=DEFAULT_BALL_SIGMA_MM,
                     help="CMM ball noise in mm, used when the samples carry no pose covariance (default %(default)s)")
    cal.add_argument("--folds", type=int, default=5, help="k of the k-fold validation; 0 skips it (default 5)")
    cal.add_argument("--seed", type=int, default=0, help="seed of the fold split")

    poses = sub.add_parser("poses", help="generate calibration poses and print their observability",
                           description="Write calibration poses (x,y,z,roll,pitch,yaw in mm and degrees), all "
                                       "inside the stroke, and print the noise amplification index, condition "
                                       "and log det of their error Jacobian.")
    poses.add_argument("--method", required=True, choices=METHODS)
    poses.add_argument("-n", type=int, default=None, help="pose count (default 100; factorial is always 64)")
    poses.add_argument("--seed", type=int, default=0)
    _add_geometry(poses)
    poses.add_argument("--index", default="nai", choices=INDEX_KINDS,
                       help="what coordinate exchange maximises (default nai)")
    poses.add_argument("--margin", type=float, default=DEFAULT_MARGIN_MM,
                       help="stroke margin in mm every reading keeps (default %(default)s)")
    poses.add_argument("--model", default="48", help="parameters the figures refer to (default 48)")
    poses.add_argument("-o", "--output", required=True, help="poses CSV to write")

    study = sub.add_parser("study", help="the paper's §5.1 simulation study (Tables 1-3)",
                           description="Monte Carlo calibration study: parameter sets I-III, noise levels and "
                                       "pose sets 1-4 as in the paper's §5.1, with the Cramér–Rao floor per row.")
    study.add_argument("--trials", type=int, default=20, help="Monte Carlo trials per row (default 20)")
    study.add_argument("--seed", type=int, default=0)
    study.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    _add_geometry(study)
    study.add_argument("--sets", type=_csv_list(str, list(PARAMETER_SETS)), default=list(PARAMETER_SETS),
                       help="parameter sets, e.g. I,III (default all)")
    study.add_argument("--noise", type=_csv_list(float, list(NOISE_VARIANCES)), default=list(NOISE_VARIANCES),
                       help="noise variances in mm² (default 0.0001,0.001,0.01,0.1)")
    study.add_argument("--pose-sets", type=_csv_list(int, list(POSE_SETS)), default=list(POSE_SETS),
                       help="pose sets 1-4 (default all)")
    study.add_argument("--models", type=_csv_list(str), default=["48"],
                       help="identified models; the first fills the tables, others add a position column "
                            "(e.g. 48,42)")
    study.add_argument("--validation", type=int, default=50, help="validation poses per trial (default 50)")
    study.add_argument("--markdown", help="also write the tables as Markdown to this file")
    study.add_argument("--json", help="also write the result as JSON to this file")
    study.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _write_json(path: str, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def _calibrate(args: argparse.Namespace, geometry: Geometry) -> int:
    samples = load_samples(args.samples)
    prior = not args.no_prior
    result = identify(geometry, samples, args.model, prior, args.robust, ball_sigma_mm=args.ball_sigma)
    report = None
    if args.folds:
        models: list[Any] = ["42", "48"]
        if args.model not in models:
            models.append(model_mask(args.model))
        try:
            report = cross_validate(geometry, samples, models, args.folds, prior, args.robust, args.seed,
                                    args.ball_sigma)
        except IdentifiabilityError as error:  # the fit itself succeeded; only the folds are too small
            print(f"cross-validation skipped: {error}\n")
    comment = (f"calibrated by stewart calibrate from {Path(args.samples).name}: {len(samples)} samples, "
               f"model {args.model}, prior {'on' if prior else 'off'}, loss {args.robust or 'linear'}\n"
               f"chi2/dof {result.reduced_chi2:.4g}, rank {result.observability.rank}, "
               f"condition {result.observability.condition:.4g}")
    save_geometry(result.geometry, args.output, comment)
    if args.json:
        _write_json(args.json, {"calibration": result.to_dict(),
                                "validation": None if report is None else report.to_dict()})
    if report is not None:
        print(report.table())
        print()
    print(result.parameter_table())
    print()
    print(result.summary())
    print(f"wrote {args.output}" + (f" and {args.json}" if args.json else ""))
    return 0


def _poses(args: argparse.Namespace, geometry: Geometry) -> int:
    rng = np.random.default_rng(args.seed)
    poses = generate_poses(args.method, geometry, args.n, rng, args.index, args.model, args.margin)
    write_poses_csv(args.output, poses)
    print(f"{args.method}: {pose_set_figures(geometry, poses, args.model).describe()}")
    print(f"wrote {args.output}")
    return 0


def _study(args: argparse.Namespace, geometry: Geometry) -> int:
    result = run_study(geometry, args.trials, args.seed, args.jobs, args.sets, args.noise, args.pose_sets,
                       args.models, args.validation, progress=not args.no_progress)
    text = result.markdown()
    print(text)
    print(result.summary())
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n" + result.summary() + "\n")
    if args.json:
        _write_json(args.json, result.to_dict())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run `stewart calibrate|poses|study ...`; returns 0, or 1 with the error on stderr."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        geometry = load_geometry(args.geometry)
        if args.command == "calibrate":
            return _calibrate(args, geometry)
        if args.command == "poses":
            return _poses(args, geometry)
        return _study(args, geometry)
    except (CalibrationError, GeometryError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"error: {error.filename or ''}: {error.strerror}. Fix: check the path and its permissions",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
