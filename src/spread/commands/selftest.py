"""`spread selftest`: a few-second check that the installation works (imports, torch, MuJoCo render)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--benchmark", default="tabletop_object")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from spread import __version__
    from spread.benchmarks import get_benchmark

    bench = get_benchmark(args.benchmark)
    env = bench.make_env(0, image_size=64)
    obs, _ = env.reset(options={"init_state": 0})
    steps = 0
    for _ in range(10):
        obs, _, _, _, info = env.step(np.zeros(7, dtype=np.float32))
        steps += 1
    env.close()
    print(
        f"spread {__version__} | torch {torch.__version__} | {bench.name}: {bench.n_tasks} tasks, "
        f"task 0 = {bench.tasks[0].language!r}, {steps} env steps OK, "
        f"image {obs['agentview_rgb'].shape}"
    )
    return 0
