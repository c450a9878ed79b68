"""`spread demo`: the quick start — demonstrations, a short Sequential / ER / SPREAD comparison, a report.

On a fresh machine it records scripted demonstrations of the embedded benchmark (or reuses them),
learns a short task stream with each method, evaluates, prints the FWT / NBT / AUC table and writes
the full report (tables, figures) into ``--out``. Everything is cached: a second run reuses the
demonstrations and skips finished runs, so an interrupted demo picks up where it stopped.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEMO_BENCHMARK = "tabletop_object"
DEMO_ALGOS = ("sequential", "er", "spread")

# The budget: the whole demo must finish within 15 minutes on a 2-core CPU machine. The `quick`
# preset alone does not (3 tasks x 15 epochs, ~50 min for the three methods). The demo keeps its
# model, data and learning rate (small policy, 32 px, L = 4, 50 demos, lr 3e-3) and learns 2
# tasks for 10 full passes (~1170 steps) each, evaluating at epoch 0 and at the end on 5
# episodes. Measured on the 2-core machine: a step costs 0.07 s at batch 32 and 0.105 s at 64
# (replay doubles the batch) with 2 threads, SPREAD's teacher adds ~35 %: ~10 min of training
# for the three methods; an offline probe of this schedule reached 5/10 on tabletop_object task 0
# (docs/training.md). `smoke` is the seconds-long test setting.
DEMO_BUDGET_MINUTES = 15
DEMO_OVERRIDES: dict[str, tuple[str, ...]] = {
    "quick": (
        "protocol.n_tasks=2",
        "train.n_epochs=10",
        "eval.every=10",
        "eval.n_episodes=5",
        "eval.n_envs=5",
        "eval.heldout_episodes=5",
    ),
    "smoke": (),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=Path("spread_demo"), help="folder for runs and the report"
    )
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="demonstration cache (default: OUT/demos; reused when present)",
    )
    parser.add_argument(
        "--preset",
        choices=sorted(DEMO_OVERRIDES),
        default="quick",
        help="quick: the 15-minute comparison; smoke: a seconds-long check of every stage",
    )
    parser.add_argument("--benchmark", default=DEMO_BENCHMARK, help="an embedded benchmark (tabletop_*)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="retrain even the runs that are finished")


def run(args: argparse.Namespace) -> int:
    from spread.cli import debug_enabled
    from spread.report import build_report
    from spread.sweep import RunSpec, SweepError, run_sweep

    if not args.benchmark.startswith("tabletop_"):
        print(
            f"spread demo: error: {args.benchmark!r} is not an embedded benchmark; the demo records "
            "scripted demonstrations, so use tabletop_object, tabletop_spatial or tabletop_goal",
            file=sys.stderr,
        )
        return 2
    out = args.out
    data_root = str(args.data if args.data is not None else out / "demos")
    overrides = DEMO_OVERRIDES[args.preset]
    specs = [
        RunSpec(args.benchmark, algo, args.seed, args.preset, overrides, demo_root=data_root)
        for algo in DEMO_ALGOS
    ]
    threads = training_threads()
    import torch

    torch.set_num_threads(threads)  # the trainer keeps it (device.num_threads=0 = leave torch's setting)
    start = time.perf_counter()
    print(
        f"spread demo: {', '.join(DEMO_ALGOS)} on {args.benchmark} (preset {args.preset}, seed {args.seed}); "
        f"runs in {out / 'runs'}, demonstrations in {args.data or out / 'demos'}"
    )
    if args.preset == "quick":
        print(
            f"  budget: about {DEMO_BUDGET_MINUTES} minutes on an idle 2-core CPU; finished steps are reused"
        )
    print(f"  torch threads: {threads} (cores left free by other work)")
    try:
        result = run_sweep(
            specs, out / "runs", backend="sequential", force=args.force, report=False, log=_log(start)
        )
    except SweepError as err:
        if debug_enabled():
            raise
        print(f"spread demo: error: {err}", file=sys.stderr)
        return 2
    finished = [o.spec.run_dir(out / "runs") for o in result.outcomes if o.state != "failed"]
    if not finished:
        print("spread demo: every run failed; see the errors above", file=sys.stderr)
        return 1
    report = build_report(finished, out / "report")
    print()
    print(report.markdown_tables())
    print(
        "FWT: success while learning a task (higher is better). NBT: how much earlier tasks were "
        "forgotten (lower is better). AUC: both together (higher is better)."
    )
    print(f"full report (tables, figures): {report.index}")
    print(f"spread demo: done in {(time.perf_counter() - start) / 60:.1f} min")
    return 1 if result.failed else 0


def training_threads() -> int:
    """Torch threads for the demo: the cores other work leaves free, at least one.

    torch's default (one per core) collapses on a busy machine: at load average ~10 on 2 cores a
    training step took 6.0 s with 2 threads and 0.7 s with 1 (threads spin-wait for each other).
    "Busy" is measured now (CPU time over half a second), not by the load average, which still
    counts the `pip install` that README's command ran just before.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    busy = busy_cores()
    return max(1, min(cores, round(cores - busy)))


def busy_cores(interval: float = 0.5) -> float:
    """How many cores other processes keep busy, from two reads of /proc/stat (Linux); else the
    1-minute load average."""

    def read() -> tuple[int, int] | None:
        try:
            with open("/proc/stat") as f:
                fields = [int(v) for v in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        return sum(fields), idle

    first = second = read()
    if first is not None:
        time.sleep(interval)
        second = read()
    if second is None:
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    total, idle = second[0] - first[0], second[1] - first[1]
    n_cpus = os.cpu_count() or 1
    return n_cpus * (total - idle) / total if total > 0 else 0.0


def _log(start: float):
    def log(message: str) -> None:
        print(f"[{time.perf_counter() - start:6.0f} s] {message}", flush=True)

    return log
