"""Does a policy follow its instruction? Success in each task's scene under each task's instruction.

    python experiments/instruction_swap.py RUN_DIR STAGE [--episodes 10]

Loads the policy a run saved after STAGE and rolls it out in the scene of every task learnt so
far, once with each of their instructions. A policy that reads the instruction succeeds on the
diagonal only; one that ignores it scores the same along a row. On tabletop_spatial tasks 0 and 1
share one scene and differ only in "left"/"right of the plate", so the off-diagonal entries are
exactly "did it pick the other cube".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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
    args = parser.parse_args()
    results = json.loads((args.run_dir / "results.json").read_text())
    cfg = load_run_config(args.run_dir)
    bench = get_benchmark(results["benchmark"])
    learnt = [k for stage in results["stages"][: args.stage + 1] for k in stage]
    order = results["task_order"]
    embeddings = task_embeddings(cfg, bench, order)
    policy = load_policy(args.run_dir / "policies" / f"stage_{args.stage}")
    print(
        f"{results['algo']} on {results['benchmark']}, policy after stage {args.stage} "
        f"(policy.text_norm={cfg.policy.text_norm}): success, scene (rows) x instruction (columns)"
    )
    print("scene \\ instruction | " + " | ".join(f"task {k}" for k in learnt))
    for scene in learnt:
        row = []
        for instruction in learnt:
            torch.manual_seed(cfg.seed)
            result = evaluate(
                PolicyRunner(policy, embeddings[instruction], cfg.data.seq_len), bench, order[scene],
                range(args.episodes), n_workers=0, image_size=cfg.data.image_size,
                max_steps=cfg.eval.max_steps or None, seed=cfg.seed,
            )  # fmt: skip
            row.append(f"{result.success_rate:.1f}")
        print(f"task {scene} | " + " | ".join(row), flush=True)


if __name__ == "__main__":
    main()
