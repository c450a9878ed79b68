"""Retrain one stage of a finished Sequential run from the policy it started with, under another stream.

    python experiments/retrain_stage.py RUN_DIR STAGE OUT [--seed N] [--every 5] [key=value ...]

The stage starts from the policy the run saved after stage STAGE - 1 (a fresh policy for stage 0),
trains with the run's config, the overrides (``train.lr=1e-3``, ``train.warmup_steps=100``, ...)
and ``--seed``, which draws the batch order, augmentation and dropout (and, for stage 0, the
initial weights). Every ``--every`` epochs it evaluates the stage's task on the selection init
states with one evaluation seed for every epoch, stream and setting, so the scores compare
training trajectories and not evaluation draws. It prints one line per evaluation and writes
OUT/scores.json. This is how docs/training.md's item 12 measured how often a new task is never
learnt ("collapses").

Only Sequential runs: ER, EWC and the distillation methods start a task with state from earlier
stages (replay memory, Fisher, teacher) that the saved policies do not hold.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from spread.files import atomic_write_json
from spread.training.checkpoint import load_policy_state, stage_policy_dir
from spread.training.config import ConfigError, apply_overrides, load_run_config
from spread.training.run_folder import RunFolderError
from spread.training.seeding import selection_eval_seed
from spread.training.trainer import Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("stage", type=int)
    parser.add_argument("out", type=Path, help="a new folder (replaced if it holds an earlier retraining)")
    parser.add_argument("--seed", type=int, default=None, help="the training stream (default: the run's)")
    parser.add_argument("--every", type=int, default=5, help="evaluate every this many epochs")
    parser.add_argument("overrides", nargs="*", help="config key=value on top of the run's config")
    args = parser.parse_intermixed_args()  # overrides may follow the flags

    if not (args.run_dir / "config.json").is_file():
        parser.error(f"{args.run_dir / 'config.json'} does not exist: RUN_DIR must be a run folder")
    cfg = load_run_config(args.run_dir)
    if cfg.algo.name != "sequential":
        parser.error(f"{args.run_dir} is a {cfg.algo.name} run; only Sequential runs can be retrained here")
    run_seed = cfg.seed
    try:
        cfg = apply_overrides(cfg, args.overrides)
    except ConfigError as error:
        parser.error(str(error))
    if args.seed is not None:
        cfg.seed = args.seed
    cfg.log.progress = cfg.log.tensorboard = cfg.log.wandb = False
    start = stage_policy_dir(args.run_dir, args.stage - 1)
    if args.stage > 0 and not start.is_dir():
        parser.error(f"{args.run_dir} has no policy saved after stage {args.stage - 1}")
    if (args.out / "scores.json").is_file():
        shutil.rmtree(args.out)  # an earlier retraining's folder: this one replaces it

    try:
        trainer = Trainer(cfg, args.out)
        trainer.build()  # the run's data, policy, streams and method, without starting a run
    except (ConfigError, RunFolderError) as error:
        parser.error(str(error))
    trainer.results = trainer.fresh_results()
    if not 0 <= args.stage < len(trainer.stages) or len(trainer.stages[args.stage]) != 1:
        parser.error(f"stage {args.stage} is not a one-task stage of this run ({len(trainer.stages)} stages)")
    (position,) = trainer.stages[args.stage]
    if args.stage > 0:
        trainer.policy.load_state_dict(load_policy_state(start))
    trainer.ctx.stage = args.stage
    optimizer, schedule = trainer.make_optimizer(cfg.train.n_epochs, fresh_policy=args.stage == 0)
    trainer.method.start_task(trainer.ctx)
    eval_seed = selection_eval_seed(run_seed, position, args.stage, cfg.train.n_epochs)
    scores = {"run": str(args.run_dir), "stage": args.stage, "seed": cfg.seed, "overrides": args.overrides,
              "eval_seed": eval_seed, "epochs": [], "success": [], "bc": []}  # fmt: skip
    for epoch in range(1, cfg.train.n_epochs + 1):
        means = trainer.train_epoch(optimizer, schedule, epoch)
        schedule.after_epoch()
        if epoch % args.every == 0 or epoch == cfg.train.n_epochs:
            rate = trainer.evaluate_task(trainer.policy, position, args.stage, selection=True, seed=eval_seed)
            scores["epochs"].append(epoch)
            scores["success"].append(rate)
            scores["bc"].append(means["bc"])
            atomic_write_json(args.out / "scores.json", scores)
            print(f"stage {args.stage} seed {cfg.seed} epoch {epoch}: success {rate:.2f}, "
                  f"bc {means['bc']:.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
