"""Rollout videos (mp4) of each method's final policy on every task of its stream.

The final policy is the one the trainer saved after the last stage (``policies/stage_<last>``:
what the method acts with, BUDS' and LOTUS's hierarchical policy included); each task is rolled
out from its first evaluation init state with the seed of the success matrix's last row, so the
film is that row's first episode (same env reset, same action draws, for runs whose results.json
says ``eval_action_draws: per_episode``). Only the first seed of each method variant is filmed; a
policy that does not load (damaged, or the untrained flat policy an older BUDS or LOTUS run saved)
is named in a note and not filmed.
"""

from __future__ import annotations

from pathlib import Path

from spread.report.aggregate import Variant


def write_videos(variants: list[Variant], out_dir: Path, fps: int = 20) -> list[str]:
    """Film every task for each variant; return notes (what was written, what was not and why)."""

    from spread.algos import build_method
    from spread.benchmarks import get_benchmark
    from spread.evaluation import PolicyRunner, save_video
    from spread.evaluation.policy_runner import evaluate_seeded
    from spread.evaluation.video import VIDEO_SIZE
    from spread.models.text import task_embeddings
    from spread.training.checkpoint import CheckpointError, load_policy, saved_policy_stages, stage_policy_dir
    from spread.training.config import load_run_config
    from spread.training.seeding import matrix_eval_seed

    notes = []
    for variant in variants:
        if not variant.runs:
            continue
        run = sorted(variant.runs, key=lambda r: r.seed)[0]
        stages = saved_policy_stages(run.run_dir)
        if not stages or not (run.run_dir / "config.json").is_file():
            notes.append(f"videos not available for {variant.label} on {variant.benchmark}: {run.run_dir} "
                         "has no saved final policy (policies/stage_*) or config.json")  # fmt: skip
            continue
        cfg = load_run_config(run.run_dir)
        method = build_method(cfg.algo)
        if method.adapts_policy_per_task:
            why = "it evaluates each task with its own version of the policy (PackNet: a weight mask)"
            notes.append(f"videos not available for {variant.label}: {why}, which the saved one lacks")
            continue
        bench = get_benchmark(run.benchmark)
        last_stage = stages[-1]
        try:
            policy = load_policy(stage_policy_dir(run.run_dir, last_stage), method=method)
        except CheckpointError as exc:  # not filmed rather than filmed wrong (an old BUDS/LOTUS run)
            notes.append(f"videos not available for {variant.label} on {variant.benchmark}: {exc}")
            continue
        embeddings = task_embeddings(cfg, bench, run.task_order)
        folder = out_dir / run.benchmark / _safe(variant.key_label)
        written = 0
        for position, task_index in enumerate(run.task_order):
            seed = matrix_eval_seed(cfg.seed, position, last_stage)
            runner = PolicyRunner(policy, embeddings[position], cfg.data.seq_len, seed=seed)
            result = evaluate_seeded(
                runner, bench, task_index, [0], seed, n_workers=0, image_size=cfg.data.image_size,
                max_steps=cfg.eval.max_steps or None, video_episodes=[0], video_size=VIDEO_SIZE,
            )  # fmt: skip
            outcome = "success" if result.successes[0] else "failure"
            save_video(result.videos[0], folder / f"task{position + 1}_{outcome}.mp4", fps=fps)
            written += 1
        notes.append(
            f"{written} rollout videos of {variant.label} (seed {run.seed}) on {run.benchmark} in {folder}"
        )
    return notes


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in text).strip("_")
