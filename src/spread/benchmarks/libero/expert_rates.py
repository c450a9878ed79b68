"""Success rates of the scripted experts over official init states.

    python -m spread.benchmarks.libero.expert_rates --suite libero_object --init-states 5

Runs without cameras (the experts read the simulator, not pixels), so it measures the expert, not
the renderer. Prints one line per task and a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from spread.benchmarks import get_benchmark
from spread.benchmarks.libero.experts import UnsupportedTask


def run_episode(env, expert, init_state: int, settle_steps: int, max_steps: int) -> tuple[bool, int]:
    """One episode as LIBERO evaluates: reset, settle with zero actions, act until success.
    The reset seed (the init state's index) fixes the fixtures' placement, so a rate reruns exactly."""
    obs, info = env.reset(seed=init_state, options={"init_state": init_state})
    for _ in range(settle_steps):
        obs, *_ = env.step(np.zeros(7))
    expert.reset(env, np.random.default_rng(init_state))
    for step in range(max_steps):
        obs, _, terminated, _, info = env.step(expert.act(obs, env))
        if info["success"]:
            return True, step + 1
    return False, max_steps


def task_rate(bench, k: int, init_states: list[int], max_steps: int) -> dict:
    try:
        expert = bench.expert(k)
    except UnsupportedTask as exc:
        return {"task": k, "name": bench.task(k).name, "supported": False, "reason": str(exc)}
    env = bench.make_env(k, cameras=False)
    try:
        results = [run_episode(env, expert, i, bench.settle_steps, max_steps) for i in init_states]
    finally:
        env.close()
    successes = [ok for ok, _ in results]
    return {
        "task": k,
        "name": bench.task(k).name,
        "supported": True,
        "init_states": init_states,
        "successes": successes,
        "rate": float(np.mean(successes)),
        "mean_steps_success": float(np.mean([n for ok, n in results if ok])) if any(successes) else None,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--tasks", type=int, nargs="*", help="task indices (default: all)")
    parser.add_argument("--init-states", type=int, default=5, help="first N official init states per task")
    parser.add_argument("--max-steps", type=int, default=None, help="default: the benchmark's (600)")
    args = parser.parse_args(argv)
    bench = get_benchmark(args.suite)
    tasks = args.tasks if args.tasks else list(range(bench.n_tasks))
    max_steps = args.max_steps or bench.max_steps
    rows = []
    for k in tasks:
        start = time.time()
        row = task_rate(bench, k, list(range(args.init_states)), max_steps)
        row["seconds"] = round(time.time() - start, 1)
        rows.append(row)
        rate = f"{row['rate']:.2f}" if row["supported"] else "unsupported"
        print(f"{args.suite} task {k} {row['name']}: {rate} ({row['seconds']} s)", flush=True)
    print(json.dumps({"suite": args.suite, "max_steps": max_steps, "tasks": rows}))


if __name__ == "__main__":
    main()
