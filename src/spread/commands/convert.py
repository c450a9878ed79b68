"""`spread convert`: our LIBERO-layout HDF5 demonstrations to a LeRobotDataset folder, and back.

    spread convert DEMOS --to lerobot --out DATASET   # a demo file, or a folder of them (one task each)
    spread convert DATASET --to hdf5 --out DEMOS      # one <task_name>_demo.hdf5 per task

The engine is spread.data.lerobot; docs/data_and_evaluation.md ("LeRobot datasets") has the mapping.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a positive integer; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"want a positive integer; got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "src", type=Path, help="HDF5 demo file or folder (--to lerobot), or a LeRobot dataset folder"
    )
    parser.add_argument("--to", required=True, choices=("lerobot", "hdf5"), help="the format to write")
    parser.add_argument("--out", required=True, type=Path, help="the folder to write")
    parser.add_argument("--force", action="store_true", help="replace an existing output")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    lerobot = parser.add_argument_group("--to lerobot")
    lerobot.add_argument(
        "--images",
        action="store_true",
        help="camera frames as PNG in the parquet files (lossless) instead of mp4 videos",
    )
    lerobot.add_argument("--codec", choices=("av1", "h264"), default="av1", help="video codec (default av1)")
    lerobot.add_argument("--crf", type=int, default=30, help="video quality, lower is better (default 30)")
    lerobot.add_argument(
        "--fps", type=_positive, default=20, help="frames per second (default 20, the control rate)"
    )
    lerobot.add_argument("--robot-type", default=None, help="info.json's robot_type (e.g. panda)")
    hdf5 = parser.add_argument_group("--to hdf5")
    hdf5.add_argument(
        "--benchmark",
        default=None,
        help="name files after this benchmark's tasks (matched by instruction); orient images as its env",
    )
    hdf5.add_argument("--image-size", type=_positive, default=None, help="resize camera frames to N x N")


def run(args: argparse.Namespace) -> int:
    from spread.data.lerobot import hdf5_to_lerobot, lerobot_to_hdf5

    progress = not args.no_progress
    if args.to == "lerobot":
        out = hdf5_to_lerobot(
            args.src,
            args.out,
            video=not args.images,
            fps=args.fps,
            codec=args.codec,
            crf=args.crf,
            robot_type=args.robot_type,
            force=args.force,
            progress=progress,
        )
        print(out)
    else:
        if args.benchmark is not None:
            from spread.benchmarks import BENCHMARK_NAMES

            if args.benchmark not in BENCHMARK_NAMES:
                raise ConvertRequestError(
                    f"unknown benchmark {args.benchmark!r}; choose from {', '.join(BENCHMARK_NAMES)}"
                )
        paths = lerobot_to_hdf5(
            args.src,
            args.out,
            benchmark=args.benchmark,
            image_size=args.image_size,
            force=args.force,
            progress=progress,
        )
        for path in paths:
            print(path)
    return 0


class ConvertRequestError(ValueError):
    """A conversion that cannot be asked for (an unknown benchmark)."""
