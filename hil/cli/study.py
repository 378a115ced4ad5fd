"""`stewart study`: the paper's §5.1 Monte Carlo calibration study (Tables 1-3), or a study file's."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from calibration.executors import make_executor
from calibration.study import (
    NOISE_VARIANCES,
    PARAMETER_SETS,
    POSE_SETS,
    TABLE_FORMATS,
    Journal,
    StudyResult,
    load_study_file,
    run_study,
    study_hash,
    write_table,
)
from hil.cli.calibrate import write_json
from hil.cli.options import add_force, add_geometry, add_progress, csv_list
from hil.cli.outputs import OutputError, OutputPlan, check_output_folder
from kinematics import atomic_write_text, load_geometry

JOURNAL, MARKDOWN, PLOT = "trials.jsonl", "tables.md", "reduction.png"


def add_backend(parser: argparse.ArgumentParser) -> None:
    """--jobs N and --dask ADDRESS|local: where the trials (or exchanges) run."""
    parser.add_argument("--jobs", type=int, default=1,
                        help="local worker processes (default 1); with --dask local: the cluster's workers")
    parser.add_argument("--dask", metavar="ADDRESS", default=None,
                        help="run on a Dask cluster: a scheduler address (tcp://host:8786) or 'local' for a "
                             "LocalCluster on this machine (needs the dask extra)")


def add_subparser(subparsers: Any) -> None:
    """Register `study`."""
    study = subparsers.add_parser(
        "study", help="the paper's §5.1 calibration simulation study (Tables 1-3), or a study file's",
        description="Monte Carlo calibration study: parameter sets I-III, noise levels and pose sets 1-4 as in "
                    "the paper's §5.1, with the Cramér–Rao floor per row; or the sets, levels, pose sets, models "
                    "and trials of a study file (--file), written to a folder and resumable.")
    study.add_argument("--trials", type=int, default=20, help="Monte Carlo trials per row (default 20)")
    study.add_argument("--seed", type=int, default=0)
    add_backend(study)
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
    study.add_argument("--file", metavar="STUDY.toml",
                       help="run the study this file describes (its axes replace --trials/--sets/--noise/...)")
    study.add_argument("--out", metavar="DIR", help=f"with --file: the folder for results.csv, {MARKDOWN}, {PLOT} "
                                                    f"and the resume journal {JOURNAL} (default: the file's name)")
    study.add_argument("--format", choices=TABLE_FORMATS, default="csv",
                       help="with --file: the table file's format (parquet needs pyarrow; default csv)")
    study.add_argument("--resume", action="store_true",
                       help=f"with --file: continue from the trials in DIR/{JOURNAL} (same study file only)")
    add_force(study)
    add_progress(study)
    study.set_defaults(run=run_study_command)


def run_study_command(args: argparse.Namespace) -> int:
    """Run the study, print the tables, write the Markdown and JSON when asked."""
    if args.file:
        return run_study_file(args)
    OutputPlan().read(args.geometry).write(args.markdown, "Markdown tables").write(args.json, "JSON result") \
        .check(args.force)
    geometry = load_geometry(args.geometry)
    executor = make_executor(args.jobs, args.dask)
    try:
        result = run_study(geometry, args.trials, args.seed, args.jobs, args.sets, args.noise, args.pose_sets,
                           args.models, args.validation, progress=not args.no_progress, executor=executor)
    finally:
        executor.close()
    text = result.markdown()
    print(text)
    print(result.summary())
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n" + result.summary() + "\n")
    if args.json:
        write_json(args.json, result.to_dict())
    return 0


def run_study_file(args: argparse.Namespace) -> int:
    """A study file's run: the table file, the Markdown tables and the plot in --out, resumable."""
    spec = load_study_file(args.file)
    geometry_path = spec.geometry or args.geometry
    out = Path(args.out) if args.out else Path(Path(args.file).stem)
    table = f"results.{args.format}"
    names = (table, MARKDOWN, PLOT, JOURNAL)
    if not args.resume:
        if (out / JOURNAL).exists() and not args.force:
            raise OutputError(f"{out}: already holds the trials of an earlier run ({JOURNAL}). Fix: give --resume "
                              "to continue it, --force to start afresh, or choose another --out")
        check_output_folder(out, names, args.force)
    plan = OutputPlan().read(args.file, geometry_path)
    for name in names:
        plan.write(out / name, name)
    plan.check(True)  # the folder check above decided about existing results
    geometry = load_geometry(geometry_path)
    journal = Journal(out / JOURNAL, study_hash(spec, Path(geometry_path).read_text(encoding="utf-8")))
    finished = journal.read() if args.resume else {}
    executor = make_executor(args.jobs, args.dask)
    total = len(spec.parameter_sets) * spec.trials
    if args.resume:
        print(f"resuming: {sum(k[1] < spec.trials for k in finished)} of {total} trials already in {journal.path}")
    journal.open(fresh=not args.resume)
    try:
        result = run_study(geometry, spec.trials, spec.seed, args.jobs, list(spec.parameter_sets),
                           spec.noise_variances, sorted(spec.pose_sets), spec.models, spec.validation_poses,
                           progress=not args.no_progress, executor=executor, variances=spec.parameter_sets,
                           pose_definitions=spec.pose_sets, finished=finished, done=journal.append)
    finally:
        journal.close()
        executor.close()
    result.settings["study_file"] = os.path.basename(args.file)
    text = result.markdown()
    print(text)
    print(result.summary())
    write_table(out / table, result)
    atomic_write_text(out / MARKDOWN, text + "\n" + result.summary() + "\n")
    plot_reduction(out / PLOT, result)
    print(f"wrote {out / table}, {out / MARKDOWN}, {out / PLOT}")
    return 0


def plot_reduction(path: Path, result: StudyResult) -> None:
    """Position-error reduction (%) against ball noise, one line per pose set, one panel per parameter set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(result.settings["parameter_sets"])
    fig, axes = plt.subplots(1, len(sets), figsize=(4.2 * len(sets), 3.8), sharey=True, squeeze=False)
    definitions = result.settings["pose_set_definitions"]
    for axis, name in zip(axes[0], sets, strict=True):
        for number in result.settings["pose_sets"]:
            rows = [r for r in result.rows if r.parameter_set == name and r.pose_set == number]
            method, count = definitions[number]
            line = axis.plot([r.noise_variance for r in rows], [100 * r.position_reduction for r in rows],
                             marker="o", label=f"{number}: {method} {count}")
            floor = [100 * (1 - r.floor_position / result.initial[name][1]) for r in rows]
            axis.plot([r.noise_variance for r in rows], floor, linestyle=":", color=line[0].get_color())
        axis.set_xscale("log")
        axis.set_title(f"parameter set {name}")
        axis.set_xlabel("ball noise σ² (mm²)")
        axis.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("position error reduction (%)\n(dotted: Cramér–Rao floor)")
    axes[0, -1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    temporary = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(temporary, dpi=110)
    plt.close(fig)
    temporary.replace(path)
