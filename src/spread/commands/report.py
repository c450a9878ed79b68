"""`spread report RUN_DIR... [--out DIR]`: Table I, ablation tables and figures from run folders."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "run_dirs", nargs="+", type=Path, help="run folders (searched recursively for results.json)"
    )
    parser.add_argument("--out", type=Path, default=Path("report"), help="folder to write the report into")
    parser.add_argument(
        "--strict",
        action="store_true",
        help="fail on an invalid results.json instead of skipping it with a warning",
    )
    parser.add_argument("--no-figures", action="store_true", help="tables only")
    parser.add_argument(
        "--videos",
        action="store_true",
        help="also render mp4 rollouts of each method's final policy per task",
    )


def run(args: argparse.Namespace) -> int:
    from spread.cli import debug_enabled
    from spread.files import check_folder
    from spread.report.build import build_report
    from spread.results import ResultsError

    check_folder(args.out)  # a file, or under one: one line (NotAFolderError), before any run is read
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = _print_warning
        try:
            report = build_report(
                args.run_dirs, args.out, strict=args.strict, figures=not args.no_figures, videos=args.videos
            )
        except (ResultsError, FileNotFoundError) as err:
            if debug_enabled():
                raise
            print(f"spread report: error: {err}", file=sys.stderr)
            return 2
    print(report.text_tables())
    for note in report.notes:
        print(f"note: {note}")
    print(f"report written to {report.index}")
    return 0


def _print_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)
