"""`spread sweep`: a grid of runs (benchmarks x methods x seeds x override sets), on Ray, in processes
here or in sequence."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from spread.sweep import (
    BACKENDS,
    SweepError,
    grid_from_settings,
    load_grid_file,
    ray_available,
    run_state,
    run_sweep,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--grid", type=Path, help="a JSON or YAML grid file (flags given here replace its keys)"
    )
    parser.add_argument("--benchmarks", nargs="+", help="e.g. tabletop_object tabletop_goal")
    parser.add_argument("--algos", nargs="+", help="e.g. sequential er spread")
    parser.add_argument("--seeds", nargs="+", type=int, help="seed values, e.g. 0 1 2")
    parser.add_argument("--preset", help="trainer preset (default: quick)")
    parser.add_argument(
        "--override", action="append", default=None, metavar="KEY=VALUE", help="config override for every run"
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=None,
        metavar="'K=V K=V'",
        help="an extra override set (space-separated); repeat for several; 'default' = no overrides",
    )
    parser.add_argument("--out", type=Path, default=Path("runs"), help="root folder of the run folders")
    parser.add_argument(
        "--backend",
        choices=("auto", *BACKENDS),
        default="auto",
        help="ray: a Ray cluster (auto picks it when Ray is installed); processes: --workers processes "
        "here, 1 torch thread each; sequential: one run after another in this process",
    )
    parser.add_argument(
        "--workers", type=int, default=0, help="processes of --backend processes (default: one per core)"
    )
    parser.add_argument("--address", help="address of an existing Ray cluster (default: start a local one)")
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs each Ray task declares")
    parser.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs each Ray task declares")
    parser.add_argument("--force", action="store_true", help="rerun finished runs from scratch")
    parser.add_argument("--dry-run", action="store_true", help="print the runs and their state, run nothing")
    parser.add_argument("--no-report", action="store_true", help="skip the aggregate report at the end")


def settings_from_args(args: argparse.Namespace) -> dict[str, Any]:
    settings = load_grid_file(args.grid) if args.grid else {}
    for key in ("benchmarks", "algos", "seeds", "preset"):
        if getattr(args, key) is not None:
            settings[key] = getattr(args, key)
    if args.override is not None:
        settings["overrides"] = args.override
    if args.variant is not None:
        settings["variants"] = [[] if v.strip() == "default" else v.split() for v in args.variant]
    return settings


def run(args: argparse.Namespace) -> int:
    from spread.cli import debug_enabled

    try:
        specs = grid_from_settings(settings_from_args(args))
        if args.dry_run:
            for spec in specs:
                state = "new" if args.force else run_state(spec, args.out)
                print(f"{state:9s} {spec.run_dir(args.out)}  overrides: {' '.join(spec.overrides) or '-'}")
            return 0
        ray_options = {}
        if args.backend in ("auto", "ray"):
            ray_options = {
                "address": args.address,
                "cpus_per_run": args.cpus_per_run,
                "gpus_per_run": args.gpus_per_run,
            }
        if args.backend == "auto" and not ray_available():
            print("sweep: Ray is not installed; running the grid in sequence", file=sys.stderr)
            ray_options = {}
        result = run_sweep(specs, args.out, backend=args.backend, force=args.force, report=not args.no_report,
                           workers=args.workers, **ray_options)  # fmt: skip
    except SweepError as err:
        if debug_enabled():
            raise
        print(f"spread sweep: error: {err}", file=sys.stderr)
        return 2
    return 1 if result.failed else 0
