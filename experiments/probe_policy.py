"""Probe a policy a run saved after one stage: re-evaluate it, or check it follows its instruction.

    python experiments/probe_policy.py RUN_DIR STAGE [--seeds 6] [--episodes 10]
    python experiments/probe_policy.py RUN_DIR STAGE --swap [--episodes 10]
    python experiments/probe_policy.py RUN_DIR STAGE --reproduce
    python experiments/probe_policy.py RUN_DIR STAGE --bn-draws 4
    python experiments/probe_policy.py RUN_DIR STAGE --instruction-sensitivity
    python experiments/probe_policy.py RUN_DIR STAGE --open-loop [--checkpoint]

Default: every task learnt up to STAGE is evaluated with ``--seeds`` evaluation seeds, on the same
init states as the success matrix, and the mean is printed. A success-matrix entry is one such
evaluation (20 episodes in ``quick``, binomial noise ±0.11 at p = 0.5), and the model-selection
score behind it is the best of several, so it is optimistic.

``--swap``: rolls the policy out in the scene of every learnt task under each learnt task's
instruction. A policy that reads the instruction succeeds on the diagonal only; one that ignores it
scores the same along a row. On tabletop_spatial, tasks 0 and 1 share one scene and differ only
in "left"/"right of the plate", so the off-diagonal entries there are "did it pick the other cube".

``--reproduce``: replays the trainer's own evaluations of the saved policy with the trainer's seeds
and init states: the success-matrix row of STAGE (exit 1 when an entry differs) and the selection
score of the checkpoint that was kept. The selection replay can only match where the method's
end-of-task step leaves the policy as selected: before EWC's Fisher pass restored the BatchNorm
statistics it moved (December 2026), it did not. A replay runs on the CPU with the run's worker
count (``eval.n_envs``); it is exact for a run trained on the CPU (checked on grid 4), not promised
for one trained on a GPU. Runs whose results.json has ``eval_action_draws: per_episode`` drew each
episode's actions from its own stream, so their entries do not depend on that worker count;
older runs are replayed with the shared stream they used.
A method that adapts the policy per task at evaluation (PackNet's weight masks) is refused, and so
is one that acts through a hierarchical policy (BUDS, LOTUS: `spread eval` runs theirs).

``--bn-draws N``: how much of the selected score is the BatchNorm statistics. The policy is
evaluated in eval mode with running statistics that average roughly the last ten training
batches, and LIBERO's colour jitter draws one setting per batch, so those statistics are a draw.
Replays the selection evaluation of STAGE's task(s) with the saved statistics, then N times after
one train-mode pass over the stage's augmented batches (which moves nothing but the statistics),
then with the cumulative statistics of one pass of un-augmented batches ("clean"). Each line gives
the mean running variance of the first BatchNorm layer beside the score. The draws come from the
run's seeds, so a rerun repeats them. Nothing is written to RUN_DIR; the batches come from the
run's demonstrations (``data.demo_dir``), recorded there first if they are missing, as training
would. docs/training.md ("How quick was sized", item 13) has what it measured on grid 6.

``--teacher-floor N``: the distillation terms at identical weights. SPREAD's frozen teacher (the
policy after STAGE) runs in eval mode while the student trains in train mode, so even before the
student moves, BatchNorm (running against batch statistics) and dropout make their features, and
the feature terms, differ: a floor the BC gradient must fight from the first step. Over N
augmented batches of stage STAGE + 1 (its task's windows plus the replayed windows of every task
up to STAGE, as training mixes them), prints each weighted feature term (the run's weights, rank
and kind) with the teacher in each ``algo.teacher_mode``, under both ``algo.feature_reduction``s,
beside the BC loss of the train-mode student. docs/training.md ("Distillation scale") has what it
measured.

``--instruction-sensitivity``: how much the policy's tokens depend on the instruction, without a
rollout. Over one un-augmented pass of each learnt task's demonstrations, the instruction is
replaced by each other task's of the run's stream, and the relative change of every token that can
depend on it (both cameras through FiLM, the language token, and the action token the transformer
hands the GMM head) is printed, with the shift of the GMM's mean action (L2, in the policy's
action units, per step). A policy trained on one task can be asked this too, which shows what a
distillation teacher holds its student to. The batches come from the run's demonstrations, as for
``--bn-draws``; nothing is written to RUN_DIR.
``--open-loop``: does the policy reproduce its demonstrations, without a rollout? At every step of
each learnt task's demonstrations the policy gets the window evaluation would give it there (the
last ``data.seq_len`` frames up to that step) and its most likely action (the mean of the GMM's
heaviest mode) is compared with the demonstrated one: the RMSE of each translation and rotation axis
divided by that axis's spread in the demos (1.0 = no better than a constant; "n/a" for an axis
the demos hold constant), and the share of steps whose
gripper command has the demonstrated sign (top mode, and expected under the mixture's weights, as
evaluation samples it). Demos the run trained on (the file's first ``data.n_demos``) and any
further ones in the file are reported apart. A policy that fails closed-loop but fits here has a
rollout problem (compounding error, a state the demos never visit); one that does not fit here is
under-trained or too small for the inputs. docs/libero.md has what it measured on LIBERO-OBJECT.
``--checkpoint`` (any mode) probes the run's newest checkpoint instead of STAGE's saved policy:
a run still in its stage, between its evaluations.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from spread.algos import build_method
from spread.benchmarks import get_benchmark
from spread.evaluation import PolicyRunner
from spread.evaluation.policy_runner import evaluate_seeded
from spread.models.text import task_embeddings
from spread.training.checkpoint import CheckpointStore, load_policy, saved_policy_stages, stage_policy_dir
from spread.training.config import load_run_config
from spread.training.seeding import eval_init_ids, matrix_eval_seed, selection_eval_seed
from spread.training.trainer import Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("stage", type=int)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=6, help="evaluation seeds per task (re-evaluation)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--swap", action="store_true", help="scene x instruction table instead")
    mode.add_argument("--reproduce", action="store_true", help="replay the trainer's evaluations")
    mode.add_argument(
        "--bn-draws", type=int, default=0, metavar="N", help="re-draw BatchNorm statistics N times"
    )
    mode.add_argument(
        "--instruction-sensitivity", action="store_true", help="token change when the instruction is swapped"
    )
    mode.add_argument("--open-loop", action="store_true", help="the policy's actions on its demonstrations")
    mode.add_argument(
        "--teacher-floor", type=int, default=0, metavar="N", help="distillation terms at identical weights"
    )
    parser.add_argument(
        "--checkpoint",
        action="store_true",
        help="the run's newest checkpoint (e.g. mid-stage, between evaluations) instead of the policy "
        "saved after STAGE; STAGE still says which tasks it has learnt",
    )
    args = parser.parse_args()
    results_path = args.run_dir / "results.json"
    if not results_path.is_file():
        parser.error(f"{results_path} does not exist: RUN_DIR must be a run folder")
    results = json.loads(results_path.read_text())
    policy_dir = (
        newest_checkpoint(args.run_dir) if args.checkpoint else stage_policy_dir(args.run_dir, args.stage)
    )
    if args.checkpoint and policy_dir is None:
        parser.error(f"{args.run_dir} has no checkpoint (checkpoints/latest.json)")
    if args.stage < 0 or not policy_dir.is_dir():
        listed = ", ".join(f"stage_{k}" for k in saved_policy_stages(args.run_dir)) or "none"
        parser.error(f"{args.run_dir} has no policy saved after stage {args.stage} (saved: {listed})")
    cfg = load_run_config(args.run_dir)
    method = build_method(cfg.algo)
    if method.adapts_policy_per_task:
        parser.error(
            f"{cfg.algo.name} evaluates each task with its own version of the policy (PackNet: a weight "
            "mask), which the saved policy does not hold"
        )
    if not method.trains_policy:
        parser.error(
            f"{cfg.algo.name} acts through a hierarchical policy (sub-skills and a meta-controller); "
            "this probe reads a ResNet-T's tokens and its checkpoint's flat policy: use `spread eval`"
        )
    bench = get_benchmark(results["benchmark"])
    learnt = [k for stage in results["stages"][: args.stage + 1] for k in stage]
    order = results["task_order"]
    embeddings = task_embeddings(cfg, bench, order)
    policy = load_policy(policy_dir)

    # runs written before per-episode action streams drew from torch's global stream (replays of
    # those must use the run's worker count, which decided how the draws interleaved)
    per_episode = results.get("eval_action_draws") == "per_episode"

    def success(scene: int, instruction: int, seed: int, init_ids=None, n_workers: int = 0) -> float:
        runner = PolicyRunner(
            policy, embeddings[instruction], cfg.data.seq_len, seed=seed if per_episode else None
        )
        result = evaluate_seeded(
            runner, bench, order[scene], range(args.episodes) if init_ids is None else init_ids, seed,
            n_workers=n_workers, image_size=cfg.data.image_size, max_steps=cfg.eval.max_steps or None,
        )  # fmt: skip
        return result.success_rate

    if args.bn_draws < 0:
        parser.error(f"--bn-draws must be >= 0; got {args.bn_draws}")
    if args.reproduce:
        sys.exit(reproduce(args.stage, results, cfg, bench, learnt, success))
    if args.instruction_sensitivity:
        if len({k for stage in results["stages"] for k in stage}) < 2:
            parser.error(f"{args.run_dir}'s stream has one task: there is no other instruction to swap in")
        return instruction_sensitivity(args.stage, results, cfg, policy, embeddings, learnt)
    if args.open_loop:
        return open_loop(args.run_dir, args.stage, results, cfg, bench, policy, embeddings, learnt)
    if args.teacher_floor < 0:
        parser.error(f"--teacher-floor must be >= 0; got {args.teacher_floor}")
    if args.teacher_floor:
        if args.stage + 1 >= len(results["stages"]):
            parser.error(
                f"--teacher-floor takes its batches from stage {args.stage + 1}, which the run lacks"
            )
        return teacher_floor(args.stage, args.teacher_floor, results, cfg, policy)
    if args.bn_draws:
        norms = [m for m in policy.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        if not norms:
            parser.error(f"{args.run_dir}'s policy has no BatchNorm layer: nothing to re-draw")
        return bn_draws(args.stage, args.bn_draws, results, cfg, bench, policy, norms, success)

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


def reproduce(stage: int, results: dict, cfg, bench, learnt: list[int], success) -> int:
    """Replay the trainer's evaluations of the policy saved after ``stage``; 1 if the matrix row differs."""
    order, row_index = results["task_order"], results["stages"][stage][-1]
    row = results["success_matrix"][row_index]
    print(
        f"{results['algo']} on {results['benchmark']}: the trainer's evaluations of its stage-{stage} policy"
    )
    if results.get("eval_action_draws") == "shared_then_per_episode":
        print("note: this run was resumed by code that draws actions per episode; evaluations after "
              "that resume replay with the earlier shared stream and may differ")  # fmt: skip
    differs = 0
    for position in learnt:
        ids = eval_init_ids(cfg, bench, order[position], selection=False)
        seed = matrix_eval_seed(cfg.seed, position, stage)
        rate = success(position, position, seed, ids, cfg.eval.n_envs)
        same = math.isclose(rate, row[position])
        differs += not same
        print(f"success matrix [{row_index}][{position}]: recorded {row[position]:.2f}, replayed {rate:.2f}"
              f"{'' if same else '  DIFFERENT'}", flush=True)  # fmt: skip
    for position in results["stages"][stage]:
        epoch, recorded, rate = replay_selection(position, stage, results, cfg, bench, success)
        print(
            f"selection of task {position} at epoch {epoch}: recorded {recorded:.2f}, replayed {rate:.2f}",
            flush=True,
        )
    return 1 if differs else 0


def replay_selection(position: int, stage: int, results: dict, cfg, bench, success):
    """(epoch, recorded score, replayed score) of the selection evaluation that kept the checkpoint."""
    epoch = results["best_epochs"][position]
    recorded = results["curves"][position][results["curve_epochs"][position].index(epoch)]
    ids = eval_init_ids(cfg, bench, results["task_order"][position], selection=True)
    seed = selection_eval_seed(cfg.seed, position, stage, epoch)
    return epoch, recorded, success(position, position, seed, ids, cfg.eval.n_envs)


def bn_draws(stage: int, n_draws: int, results: dict, cfg, bench, policy, norms, success) -> None:
    """Replay STAGE's selection evaluations under re-drawn BatchNorm statistics (see the docstring)."""
    saved = {k: v.clone() for k, v in policy.state_dict().items()}
    with data_pipeline(cfg) as trainer:
        trainer.ctx.stage = stage

        def stage_pass():  # the stage's training batches, forward only
            for batch in trainer.stage_batches():
                policy(batch)

        def clean_pass():
            for module in norms:
                module.reset_running_stats()
                module.momentum = None  # a cumulative average over the pass
            trainer.augmenter.enabled = False  # un-augmented; the clean pass is the last of all
            stage_pass()

        print(f"{results['algo']} on {results['benchmark']}: selection replays of the stage-{stage} policy")
        draws = [("saved statistics", None)]
        draws += [(f"draw {i + 1} (one augmented pass)", stage_pass) for i in range(n_draws)]
        draws.append(("clean (one un-augmented pass, cumulative)", clean_pass))
        for label, redraw in draws:
            policy.load_state_dict(saved)
            if redraw is not None:
                policy.train()
                with torch.no_grad():
                    redraw()
            variance = norms[0].running_var.mean().item()
            for position in results["stages"][stage]:
                epoch, recorded, rate = replay_selection(position, stage, results, cfg, bench, success)
                print(
                    f"task {position}, epoch {epoch} (recorded {recorded:.2f}): {label}: {rate:.2f} "
                    f"(first BatchNorm running_var mean {variance:.4f})",
                    flush=True,
                )


@contextlib.contextmanager
def data_pipeline(cfg):
    """A trainer built on the run's config, for its batches; it writes into a scratch folder only."""
    cfg.log.progress = cfg.log.tensorboard = cfg.log.wandb = False
    with tempfile.TemporaryDirectory() as scratch:
        trainer = Trainer(cfg, Path(scratch) / "run")
        trainer.build()
        yield trainer


@torch.no_grad()
def teacher_floor(stage: int, n_batches: int, results: dict, cfg, policy) -> None:
    """The weighted feature terms between the frozen teacher and a train-mode copy of its weights."""
    from spread.algos.parts import TEACHER_MODES, FeatureDistillation, Replay, Teacher
    from spread.data.dataset import to_policy_batch

    a = cfg.algo
    weights = {
        "distill/image": a.lambda_image,
        "distill/text": a.lambda_text,
        "distill/extra": a.lambda_extra,
    }
    print(
        f"{results['algo']} on {results['benchmark']}, teacher = policy after stage {stage}, "
        f"{n_batches} augmented batches of stage {stage + 1} + replay; kind {a.distill_kind}, rank {a.rank}, "
        f"weights {weights}"
    )
    with data_pipeline(cfg) as trainer:
        ctx, replay = trainer.ctx, Replay(a.n_memories, a.memory_selection, a.replay_batch_size)
        ctx.policy = policy
        for past in range(stage + 1):  # remember every finished stage, as the run did
            ctx.stage = past
            replay.end_task(ctx)
        ctx.stage = stage + 1
        dataset = trainer.stage_dataset(stage + 1)
        trainer.stream.n_windows = len(dataset)
        teachers = {mode: Teacher(mode) for mode in TEACHER_MODES}
        for teacher in teachers.values():
            teacher.end_task(ctx)
        student = copy.deepcopy(policy).train()
        sums: dict[tuple[str, str, str], float] = {}
        bc, count = 0.0, 0
        for windows in trainer.stream.epoch(n_batches):
            batch = trainer.augmenter(
                to_policy_batch(replay.extend_batch(dataset.gather(windows), ctx), "cpu")
            )
            output = student(batch)
            bc += float(-output.dist.log_prob(batch["actions"]).mean())
            for mode, teacher in teachers.items():
                for reduction in ("sum", "mean"):
                    part = FeatureDistillation(teacher, a.distill_kind, a.rank, weights, reduction)
                    for name, value in part.loss_terms(batch, output, ctx).items():
                        key = (mode, reduction, name)
                        sums[key] = sums.get(key, 0.0) + float(value)
            ctx.step += 1
            count += 1
    print(f"BC loss of the train-mode student: {bc / count:.4g}")
    print("teacher_mode | feature_reduction | " + " | ".join(weights))
    for mode in TEACHER_MODES:
        for reduction in ("sum", "mean"):
            row = " | ".join(f"{sums.get((mode, reduction, n), 0.0) / count:.4g}" for n in weights)
            print(f"{mode} | {reduction} | {row}", flush=True)


# the tokens an instruction can reach: FiLM conditions both cameras, the language token is its own
SENSITIVE_TOKENS = ("agentview", "eye_in_hand", "language")


@torch.no_grad()
def instruction_sensitivity(stage: int, results: dict, cfg, policy, embeddings, learnt: list[int]) -> None:
    """Relative token change under a swapped instruction, on each learnt task's demonstrations."""
    stream = [k for s in results["stages"] for k in s]
    print(
        f"{results['algo']} on {results['benchmark']}, policy after stage {stage}: relative change "
        "||t(obs, other) - t(obs, own)|| / ||t(obs, own)|| over one un-augmented pass of the demos"
    )
    names = [*SENSITIVE_TOKENS, "action token"]
    print(f"demos of | instruction of | {' | '.join(names)} | mean-action shift")

    def tokens_and_mean(batch):
        tokens = policy.encode_tokens(batch)
        tokens["action token"] = policy.temporal(tokens)
        return tokens, policy.head(tokens["action token"]).mean

    policy.eval()
    with data_pipeline(cfg) as trainer:
        trainer.augmenter.enabled = False
        for own in learnt:
            others = [k for k in stream if k != own]
            sums = {other: dict.fromkeys(names, 0.0) for other in others}
            norms, shifts, count = dict.fromkeys(names, 0.0), dict.fromkeys(others, 0.0), 0
            trainer.ctx.stage = next(s for s, tasks in enumerate(results["stages"]) if own in tasks)
            for batch in trainer.stage_batches():
                base, base_mean = tokens_and_mean(batch)  # once per batch, whatever the other instructions
                for name in names:
                    norms[name] += base[name].square().sum().item()
                count += base_mean.shape[0] * base_mean.shape[1]
                for other in others:
                    swapped, mean = tokens_and_mean(
                        dict(batch, task_emb=embeddings[other].expand_as(batch["task_emb"]))
                    )
                    for name in names:
                        sums[other][name] += (swapped[name] - base[name]).square().sum().item()
                    shifts[other] += (mean - base_mean).norm(dim=-1).sum().item()
            for other in others:
                changes = " | ".join(f"{math.sqrt(sums[other][n] / norms[n]):.3f}" for n in names)
                print(f"task {own} | task {other} | {changes} | {shifts[other] / count:.3f}", flush=True)


def newest_checkpoint(run_dir: Path) -> Path | None:
    """The folder of a run's newest checkpoint, which holds a policy as a stage's does."""
    return CheckpointStore(run_dir / "checkpoints").latest_folder()


def open_loop(
    run_dir: Path, stage: int, results: dict, cfg, bench, policy, embeddings, learnt: list[int]
) -> None:
    """The policy's most likely action at every demonstrated step against the demonstrated one."""
    from spread.data.dataset import SequenceDataset
    from spread.data.demos import record_demos
    from spread.training.trainer import resolve_demo_dir

    print(
        f"{results['algo']} on {results['benchmark']}, policy after stage {stage}: open-loop actions on "
        "the demonstrations (RMSE / demo spread per axis; gripper command sign agreement)"
    )
    print("task | demos | steps | x | y | z | rx | ry | rz | gripper (top mode) | gripper (expected)")
    policy.eval()
    order = results["task_order"]
    demo_dir = resolve_demo_dir(cfg, run_dir)
    paths = record_demos(
        bench,
        demo_dir,
        tasks=learnt,
        num_demos=cfg.data.n_demos,
        image_size=cfg.data.image_size,
        progress=False,
    )
    for task, path in zip(learnt, paths):
        position = order.index(task)
        every = SequenceDataset.from_file(path, embeddings[position], seq_len=cfg.data.seq_len)
        n_trained = min(cfg.data.n_demos or len(every.demo_lengths), len(every.demo_lengths))
        splits = {"trained": range(n_trained), "held out": range(n_trained, len(every.demo_lengths))}
        axis_spread = every.frames["actions"][:, :6].std(0)
        starts = np.cumsum([0, *every.demo_lengths])
        for split, demos in splits.items():
            if not demos:
                continue
            rows = [_demo_actions(policy, every, int(starts[d]), every.demo_lengths[d]) for d in demos]
            top = torch.cat([r[0] for r in rows])
            grip_expected = torch.cat([r[1] for r in rows])
            truth = torch.cat([r[2] for r in rows])
            rmse = (top[:, :6] - truth[:, :6]).pow(2).mean(0).sqrt() / axis_spread
            agree = ((top[:, 6] > 0) == (truth[:, 6] > 0)).float().mean().item()
            # an axis the demonstrations never move (a constant command) has no spread to compare with
            axes = " | ".join(f"{v:.2f}" if s > 0 else "n/a" for v, s in zip(rmse.tolist(), axis_spread))
            print(
                f"task {task} | {split} ({len(demos)}) | {len(truth)} | {axes} | {agree:.3f} | "
                f"{grip_expected.mean().item():.3f}",
                flush=True,
            )


@torch.no_grad()
def _demo_actions(policy, dataset, start: int, length: int):
    """(top-mode action, expected gripper-sign agreement, demonstrated action) at each step of a demo.

    The window ending at step t is the dataset window starting at t - L + 1, read at its last
    position; before step L - 1 it is the demo's first window read at position t (the causal
    transformer sees frames 0..t there, as evaluation's shorter early windows give it).
    """
    from spread.data.dataset import to_policy_batch

    seq = dataset.seq_len
    steps = torch.arange(length)
    window = start + (steps - seq + 1).clamp_min(0)
    position = steps.clamp_max(seq - 1)
    batch = to_policy_batch(dataset.gather(window), "cpu")
    dist = policy(batch).dist
    weights = dist.mixture_distribution.probs[steps, position]  # (T, K)
    means = dist.component_distribution.mean[steps, position]  # (T, K, A)
    top = means[steps, weights.argmax(-1)]
    truth = batch["actions"][steps, position]
    right_sign = (means[..., 6] > 0) == (truth[:, None, 6] > 0)
    return top, (weights * right_sign).sum(-1), truth


if __name__ == "__main__":
    main()
