"""Probe a policy a run saved after one stage: re-evaluate it, or check it follows its instruction.

    python experiments/probe_policy.py RUN_DIR STAGE [--seeds 6] [--episodes 10]
    python experiments/probe_policy.py RUN_DIR STAGE --swap [--episodes 10]

Default: every task learnt up to STAGE is evaluated with ``--seeds`` evaluation seeds, on the same
init states as the success matrix, and the mean is printed. A success-matrix entry is one such
evaluation (20 episodes in ``quick``, binomial noise ±0.11 at p = 0.5), and the model-selection
score behind it is the best of several, so it is optimistic.

``--swap``: rolls the policy out in the scene of every learnt task under each learnt task's
instruction. A policy that reads the instruction succeeds on the diagonal only; one that ignores it
scores the same along a row. On tabletop_spatial, tasks 0 and 1 share one scene and differ only
in "left"/"right of the plate", so the off-diagonal entries there are "did it pick the other cube".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from spread.benchmarks import get_benchmark
from spread.evaluation import PolicyRunner, evaluate
from spread.training.checkpoint import load_policy
from spread.training.trainer import load_run_config, task_embeddings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("stage", type=int)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=6, help="evaluation seeds per task (re-evaluation)")
    parser.add_argument("--swap", action="store_true", help="scene x instruction table instead")
    args = parser.parse_args()
    results_path = args.run_dir / "results.json"
    if not results_path.is_file():
        parser.error(f"{results_path} does not exist: RUN_DIR must be a run folder")
    results = json.loads(results_path.read_text())
    policy_dir = args.run_dir / "policies" / f"stage_{args.stage}"
    if args.stage < 0 or not policy_dir.is_dir():
        saved = sorted(d.name for d in (args.run_dir / "policies").glob("stage_*"))
        listed = ", ".join(saved) or "none"
        parser.error(f"{args.run_dir} has no policy saved after stage {args.stage} (saved: {listed})")
    cfg = load_run_config(args.run_dir)
    bench = get_benchmark(results["benchmark"])
    learnt = [k for stage in results["stages"][: args.stage + 1] for k in stage]
    order = results["task_order"]
    embeddings = task_embeddings(cfg, bench, order)
    policy = load_policy(policy_dir)

    def success(scene: int, instruction: int, seed: int) -> float:
        torch.manual_seed(seed)
        result = evaluate(
            PolicyRunner(policy, embeddings[instruction], cfg.data.seq_len), bench, order[scene],
            range(args.episodes), n_workers=0, image_size=cfg.data.image_size,
            max_steps=cfg.eval.max_steps or None, seed=seed,
        )  # fmt: skip
        return result.success_rate

    print(
        f"{results['algo']} on {results['benchmark']}, policy after stage {args.stage} "
        f"(policy.text_norm={cfg.policy.text_norm}, {args.episodes} episodes per evaluation)"
    )
    if args.swap:
        print("success, scene (rows) x instruction (columns)")
        print("scene \\ instruction | " + " | ".join(f"task {k}" for k in learnt))
        for scene in learnt:
            row = [f"{success(scene, instruction, cfg.seed):.1f}" for instruction in learnt]
            print(f"task {scene} | " + " | ".join(row), flush=True)
        return
    for task in learnt:
        rates = [success(task, task, seed) for seed in range(args.seeds)]
        listed = ", ".join(f"{rate:.1f}" for rate in rates)
        print(f"task {task}: mean {np.mean(rates):.2f} over {args.seeds} seeds ({listed})", flush=True)


if __name__ == "__main__":
    main()
