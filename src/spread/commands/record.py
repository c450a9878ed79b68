"""`spread record`: scripted-expert demonstrations into LIBERO-format HDF5 files (resumable, parallel)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from spread.data import demos


def _parse_tasks(text: str | None) -> list[int] | None:
    if text is None or text == "all":
        return None
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--tasks takes comma-separated indices like 0,1,2; got {text!r}"
        ) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--benchmark", required=True, help="e.g. tabletop_object, libero_object")
    parser.add_argument("--out", required=True, type=Path, help="directory for <task_name>_demo.hdf5 files")
    parser.add_argument("--num-demos", type=int, default=50, help="successful demos per task (default 50)")
    parser.add_argument(
        "--tasks", type=_parse_tasks, default=None, help="task indices, e.g. 0,1,2 (default all)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes (default: one per task up to the CPU count; 0: inline)",
    )
    parser.add_argument(
        "--image-size", type=int, default=128, help="camera images are size x size (default 128)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from spread.benchmarks import BENCHMARK_NAMES, get_benchmark

    if args.benchmark not in BENCHMARK_NAMES:  # get_benchmark's ValueError would be a traceback
        raise demos.RecordingRequestError(
            f"unknown benchmark {args.benchmark!r}; choose from {', '.join(BENCHMARK_NAMES)}"
        )
    bench = get_benchmark(args.benchmark)
    tasks = args.tasks if args.tasks is not None else list(range(bench.n_tasks))
    workers = args.workers if args.workers is not None else min(len(tasks), os.cpu_count() or 1)
    with demos.STOP:  # SIGINT / SIGTERM stop every recording process after its demo
        paths = demos.record_demos(
            bench,
            args.out,
            tasks,
            args.num_demos,
            workers=workers,
            image_size=args.image_size,
            seed=args.seed,
            progress=not args.no_progress,
        )
    for path in paths:
        print(path)
    return 0
