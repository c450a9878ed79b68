"""`spread quickstart`: demonstrations, a short Sequential / ER / SPREAD comparison, a report.

On a fresh machine it records scripted demonstrations of the embedded benchmark (or reuses them),
learns a short task stream with each method, evaluates, prints the FWT / NBT / AUC table and writes
the full report (tables, figures) into ``--out``. Everything is cached: a second run reuses the
demonstrations and skips finished runs, so an interrupted demo picks up where it stopped.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

DEMO_BENCHMARK = "tabletop_goal"
DEMO_ALGOS = ("sequential", "er", "spread")
# the order the runs start in: SPREAD, the costliest, in the second process while Sequential (which
# trains the shared first stage, or waits for it) and then ER take the first
RUN_ORDER = ("sequential", "spread", "er")

# The budget: at most 15 minutes on any 2-core CPU machine of this project's kind (they differ up
# to 2x in speed), 10 on the one it was sized on (measured 7.9-8.4, docs/report.md). It keeps
# `quick`'s model and learning rate (small policy, 32 px, L = 4, lr 3e-3) and learns the first 2
# tasks of tabletop_goal ("put the red cube in the basket", then "... on the plate": one object, a
# new goal, which Sequential overwrites and replay keeps) from 50 demonstrations each: 25 passes
# for the first task (`quick`'s own; 10 learnt it to 1 of 5 episodes), trained once and shared by
# the three methods (spread/training/first_stage.py), 5 for the second, each evaluated at its
# start and end on 10 episodes of at most 150 steps in 5 worker processes. Measured:
# docs/report.md.
DEMO_BUDGET_MINUTES = 15
# For the estimate printed at the start: training windows per demonstration at L = 4 (the mean of
# the first two tasks' 50 demonstrations), the share that augmentation, evaluation, data loading
# and start-up add to the bare training steps it times (docs/report.md, "spread quickstart"), and the
# seconds to record one demonstration in one process.
WINDOWS_PER_DEMO = {"tabletop_goal": 65, "tabletop_object": 74, "tabletop_spatial": 69}
OVERHEAD = 1.9  # measured 1.2-1.4x the former 1.5 over three idle runs of 2026-12-24
RECORD_S_PER_DEMO = 0.33
DEMO_OVERRIDES: dict[str, tuple[str, ...]] = {
    "quick": (
        "protocol.n_tasks=2",
        "train.first_stage_epochs=25",
        "train.n_epochs=5",
        # the first stage's curve at its start and end: model selection keeps the end of its cosine
        # schedule, which 5-episode readings every 5 epochs traded for an earlier, worse epoch
        "eval.every=25",
        "eval.n_episodes=10",
        "eval.n_envs=5",  # in this process instead, 5 failing episodes of 1 policy took longer
        # successes take ~65 steps, a failure the benchmark's 250: cap the failures (40 demos
        # instead of 50 learnt nothing in these passes)
        "eval.max_steps=150",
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
        help="quick: the comparison (8 minutes on a 2-core CPU); smoke: seconds, a check of every stage",
    )
    parser.add_argument("--benchmark", default=DEMO_BENCHMARK, help="an embedded benchmark (tabletop_*)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="retrain even the runs that are finished")


def run(args: argparse.Namespace) -> int:
    from spread.cli import debug_enabled
    from spread.machine import free_cores
    from spread.report import build_report
    from spread.sweep import RunSpec, SweepError, run_sweep, train_run

    if not args.benchmark.startswith("tabletop_"):
        print(
            f"spread quickstart: error: {args.benchmark!r} is not an embedded benchmark; the demo records "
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
    free = free_cores()
    # one run per free core at 1 thread each: two such runs train ~2x the steps of one at 2 threads
    # (benchmarks/bench_threads.py); on one free core, one run after another. The shared first stage,
    # which the other runs wait for, trains on every free core (212-243 s against 277 at 1 thread)
    workers = min(free, len(specs))
    import torch

    torch.set_num_threads(free if workers == 1 else 1)  # the trainer keeps it (device.num_threads=0)
    start = time.perf_counter()
    print(
        f"spread quickstart: {', '.join(DEMO_ALGOS)} on {args.benchmark} "
        f"(preset {args.preset}, seed {args.seed}); "
        f"runs in {out / 'runs'}, demonstrations in {args.data or out / 'demos'}"
    )
    if args.preset == "quick":
        print(f"  budget: at most {DEMO_BUDGET_MINUTES} min on an idle 2-core CPU; finished steps are reused")
    if workers > 1:
        print(f"  {workers} processes of 1 torch thread each (cores left free by other work)")
    else:
        print(f"  torch threads: {free} (cores left free by other work)")
    specs = sorted(specs, key=lambda spec: RUN_ORDER.index(spec.algo))
    if args.preset == "quick":
        announce_estimate(specs, Path(data_root), workers, first_stage_threads=free)
    try:
        result = run_sweep(
            specs,
            out / "runs",
            backend="processes" if workers > 1 else "sequential",
            workers=workers,
            force=args.force,
            run_fn=functools.partial(train_run, first_stage_threads=free),
            report=False,
            log=_log(start),
            prepare=True,
        )
    except SweepError as err:
        if debug_enabled():
            raise
        print(f"spread quickstart: error: {err}", file=sys.stderr)
        return 2
    done = sorted(
        (o for o in result.outcomes if o.state != "failed"), key=lambda o: DEMO_ALGOS.index(o.spec.algo)
    )
    finished = [o.spec.run_dir(out / "runs") for o in done]  # the paper's order: SPREAD last
    if not finished:
        print("spread quickstart: every run failed; see the errors above", file=sys.stderr)
        return 1
    report = build_report(finished, out / "report", videos=True)
    print()
    print(report.text_tables())
    print(
        "FWT: success while learning a task (higher is better). NBT: how much earlier tasks were "
        "forgotten (lower is better). AUC: both together (higher is better)."
    )
    print(f"full report (tables, figures): {report.index}")
    print(closing_lines(finished, out / "report" / "videos"))
    print(f"spread quickstart: done in {(time.perf_counter() - start) / 60:.1f} min")
    return 1 if result.failed else 0


def closing_lines(run_dirs: list[Path], videos: Path) -> str:
    """Where the final policies and their films are, and the commands that evaluate and film them."""
    from spread.evaluation.video import VIDEO_SIZE

    lines = [
        f"rollout videos of the final policies on every task ({VIDEO_SIZE} px mp4): {videos}",
        "final policies (each folder stands alone: copy it anywhere, `spread eval` runs it):",
    ]
    lines += [f"  {run_dir / 'policy'}" for run_dir in run_dirs]
    last = run_dirs[-1]
    lines += [
        "evaluate one on held-out init states:",
        f"  spread eval {last / 'policy'} --init-states heldout",
        f"film it (mp4 videos of a success and a failure per task, {VIDEO_SIZE} px):",
        f"  spread eval {last / 'policy'} --episodes 2 --videos --out {last / 'eval' / 'watch'}",
    ]
    return "\n".join(lines)


def announce_estimate(specs, data_root: Path, workers: int = 1, first_stage_threads: int = 0) -> float:
    """Print how long the demo should take here (and warn past its budget); return the seconds."""
    estimate, step_s = estimate_seconds(
        specs, record=not _demos_exist(data_root), workers=workers, first_stage_threads=first_stage_threads
    )
    steps = ", ".join(f"{algo} {t:.2f} s" for algo, t in step_s.items())
    print(f"  estimate on this machine: about {estimate / 60:.0f} min (a training step: {steps})")
    if estimate > DEMO_BUDGET_MINUTES * 60:
        print(
            f"  warning: that is more than the {DEMO_BUDGET_MINUTES} minutes the demo is sized for: "
            "this machine is slower or busier than the one it was sized on",
            file=sys.stderr,
        )
    return estimate


def _demos_exist(root: Path) -> bool:
    return root.is_dir() and any(root.rglob("*_demo.hdf5"))


def step_seconds(cfg, batch_size: int, teacher: bool, repeats: int = 3) -> float:
    """Seconds of one training step of ``cfg``'s policy at ``batch_size`` (random data, this machine)."""
    from spread.models.policy import time_train_step
    from spread.training.trainer import build_policy_config

    joint_dim, gripper_dim, text_dim = input_dims(cfg.benchmark, cfg.policy.text_encoder)
    config = build_policy_config(cfg, joint_dim=joint_dim, gripper_dim=gripper_dim, text_dim=text_dim)
    return time_train_step(config, batch_size, repeats, teacher=teacher)


@functools.cache
def input_dims(benchmark: str, text_encoder: str) -> tuple[int, int, int]:
    """(joint, gripper, instruction embedding) sizes a policy of ``benchmark`` reads."""
    from spread.benchmarks import get_benchmark
    from spread.models.text import get_text_encoder

    env = get_benchmark(benchmark).make_env(0, image_size=32)
    try:
        spaces = env.observation_space
        joint, gripper = spaces["joint_states"].shape[0], spaces["gripper_states"].shape[0]
    finally:
        env.close()
    return int(joint), int(gripper), int(get_text_encoder(text_encoder).dim)


def estimate_seconds(
    specs, record: bool, workers: int = 1, first_stage_threads: int = 0
) -> tuple[float, dict[str, float]]:
    """The demo's wall time here: its schedule's steps times a measured step, plus overheads.

    The shared first stage's steps are timed at ``first_stage_threads`` (0: as now). With
    ``workers`` processes the runs after it overlap: each starts, in the order of ``specs``, in the
    process that frees first.
    """
    from spread.algos import build_method
    from spread.machine import usable_cores
    from spread.training import resolve_config
    from spread.training.runtime import torch_threads

    first_stage, later_stages, record_s, step_s, first_stage_trained = 0.0, [], 0.0, {}, False
    for spec in specs:
        cfg = resolve_config(spec.benchmark, spec.algo, spec.seed, spec.preset, list(spec.overrides))
        shares = build_method(cfg.algo).shares_first_stage  # the sweep trains a shared first stage once
        train_first = not (shares and first_stage_trained)
        first_stage_trained |= shares
        replay = spec.algo != "sequential"
        with torch_threads(first_stage_threads):
            first = step_seconds(cfg, cfg.train.batch_size, teacher=False) if train_first else 0.0
        later = step_seconds(
            cfg, cfg.train.batch_size + (cfg.algo.replay_batch_size if replay else 0), spec.algo == "spread"
        )
        step_s[spec.algo] = later
        steps_per_pass = -(-cfg.data.n_demos * WINDOWS_PER_DEMO[spec.benchmark] // cfg.train.batch_size)
        n_tasks = cfg.protocol.n_tasks
        first_epochs = cfg.train.first_stage_epochs or cfg.train.n_epochs
        first_stage += OVERHEAD * steps_per_pass * first_epochs * first * train_first
        later_stages.append(OVERHEAD * steps_per_pass * (n_tasks - 1) * cfg.train.n_epochs * later)
        if record and spec is specs[0]:
            # the sweep records one task per process on the free cores
            record_s = RECORD_S_PER_DEMO * cfg.data.n_demos * n_tasks / min(n_tasks, usable_cores())
    free_at = [0.0] * max(1, workers)
    for seconds in later_stages:
        free_at[free_at.index(min(free_at))] += seconds
    return record_s + first_stage + max(free_at), step_s


def _log(start: float):
    def log(message: str) -> None:
        print(f"[{time.perf_counter() - start:6.0f} s] {message}", flush=True)

    return log
