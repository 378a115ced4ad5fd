"""`stewart study`: the paper's §5.1 Monte Carlo calibration study (Tables 1-3)."""

from __future__ import annotations

import argparse
from typing import Any

from calibration.study import NOISE_VARIANCES, PARAMETER_SETS, POSE_SETS, run_study
from hil.cli.calibrate import write_json
from hil.cli.options import add_force, add_geometry, add_progress, csv_list
from hil.cli.outputs import OutputPlan
from kinematics import atomic_write_text, load_geometry


def add_subparser(subparsers: Any) -> None:
    """Register `study`."""
    study = subparsers.add_parser(
        "study", help="the paper's §5.1 calibration simulation study (Tables 1-3)",
        description="Monte Carlo calibration study: parameter sets I-III, noise levels and pose sets 1-4 as in "
                    "the paper's §5.1, with the Cramér–Rao floor per row.")
    study.add_argument("--trials", type=int, default=20, help="Monte Carlo trials per row (default 20)")
    study.add_argument("--seed", type=int, default=0)
    study.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    add_geometry(study, "nominal geometry TOML")
    study.add_argument("--sets", type=csv_list(str, list(PARAMETER_SETS)), default=list(PARAMETER_SETS),
                       help="parameter sets, e.g. I,III (default all)")
    study.add_argument("--noise", type=csv_list(float, list(NOISE_VARIANCES)), default=list(NOISE_VARIANCES),
                       help="noise variances in mm² (default 0.0001,0.001,0.01,0.1)")
    study.add_argument("--pose-sets", type=csv_list(int, list(POSE_SETS)), default=list(POSE_SETS),
                       help="pose sets 1-4 (default all)")
    study.add_argument("--models", type=csv_list(str), default=["48"],
                       help="identified models; the first fills the tables, others add a position column "
                            "(e.g. 48,42)")
    study.add_argument("--validation", type=int, default=50, help="validation poses per trial (default 50)")
    study.add_argument("--markdown", help="also write the tables as Markdown to this file")
    study.add_argument("--json", help="also write the result as JSON to this file")
    add_force(study)
    add_progress(study)
    study.set_defaults(run=run_study_command)


def run_study_command(args: argparse.Namespace) -> int:
    """Run the study, print the tables, write the Markdown and JSON when asked."""
    OutputPlan().read(args.geometry).write(args.markdown, "Markdown tables").write(args.json, "JSON result") \
        .check(args.force)
    geometry = load_geometry(args.geometry)
    result = run_study(geometry, args.trials, args.seed, args.jobs, args.sets, args.noise, args.pose_sets,
                       args.models, args.validation, progress=not args.no_progress)
    text = result.markdown()
    print(text)
    print(result.summary())
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n" + result.summary() + "\n")
    if args.json:
        write_json(args.json, result.to_dict())
    return 0
