"""The one training loop: every method, both protocols, LIBERO's evaluation schedule, resumable.

A run is a list of *stages* (one task each under ``sequential``; the first ``n_pretrain`` tasks
together under ``pretrain-then-sequential``; every task at once for ``multitask``). For a stage:

  1. ``method.start_task``; evaluate its task(s) before any update (epoch 0 of the curve);
  2. train ``n_epochs``; after epoch e with ``e % eval.every == 0`` evaluate again; keep the
     policy with the best score (model selection on the official init states, or on held-out
     ones, ``eval.model_selection``);
  3. reload the best policy, ``method.end_task`` (memory, Fisher, teacher, PackNet prune+finetune);
  4. evaluate every task seen so far on the official init states: the stage's success-matrix rows.

A checkpoint (policy, optimizer, lr schedule, method state, RNG states, results so far) is written
after the epoch-0 evaluation, after every epoch and after every stage; ``results.json`` after every
evaluation. A run started again with the same command resumes from the newest checkpoint and,
in deterministic CPU mode, ends with the same results (timings aside) as an uninterrupted run.
SIGINT / SIGTERM stop a run at the next step boundary with a checkpoint of the epoch so far, which
the same command resumes (``StopRequest``); a second signal stops at once.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import os
import random
import shlex
import signal
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from spread.algos import TrainContext, build_method
from spread.data.augment import Augmenter
from spread.data.dataset import BatchStream, SequenceDataset, to_policy_batch
from spread.data.demos import record_demos
from spread.files import sha256_file
from spread.models.policy import eval_mode
from spread.models.pretrained import PretrainedPolicy, PretrainedPolicyError
from spread.models.text import task_embeddings
from spread.results import RESULTS_FILE, new_results, write_results
from spread.signals import StopRequest
from spread.training.audit import GradientAudit
from spread.training.checkpoint import (
    CheckpointError,
    CheckpointStore,
    load_policy_state,
    save_policy,
    stage_policy_dir,
)
from spread.training.config import ConfigError, RunConfig, make_preset, resolve_config, validate
from spread.training.first_stage import (
    SHARED_RESULT_KEYS,
    FirstStageCache,
    FirstStageWarning,
    first_stage_key,
)
from spread.training.guards import FiniteGuard, StopAtStep, TrainingInterrupted
from spread.training.run_folder import prepare_run_folder
from spread.training.run_lock import RunLock
from spread.training.run_logging import RunLogger
from spread.training.runtime import autocast_context, resolve_device, torch_threads, versions
from spread.training.schedule import TaskSchedule, is_eval_epoch
from spread.training.seeding import (
    eval_init_ids,
    matrix_eval_seed,
    rng_state,
    selection_eval_seed,
    set_rng_state,
)
from spread.training.step import train_step

PROBE_WINDOWS = 32  # fixed probe batch for representation drift
FINAL_POLICY_DIR = "policy"  # beside results.json: the final policy, a folder that stands alone
METHOD_STATE_PREFIX = "method/"  # selected tensors of a method's own model (no module name has a /)


# ----------------------------------------------------------------------------------- small helpers


def make_stages(n_tasks: int, protocol: str, n_pretrain: int, joint_all: bool) -> list[list[int]]:
    """Stream positions learned in each stage."""
    if joint_all:
        return [list(range(n_tasks))]
    if protocol == "pretrain-then-sequential":
        return [list(range(n_pretrain))] + [[k] for k in range(n_pretrain, n_tasks)]
    return [[k] for k in range(n_tasks)]


def build_policy_config(cfg: RunConfig, joint_dim: int, gripper_dim: int, text_dim: int):
    from spread.models import PolicyConfig

    preset = {"paper": PolicyConfig.paper, "small": PolicyConfig.small, "tiny": PolicyConfig.tiny}
    return preset[cfg.policy.size](
        joint_dim,
        gripper_dim,
        text_dim,
        image_size=cfg.data.image_size,
        seq_len=cfg.data.seq_len,
        eval_noise=cfg.policy.eval_noise,
    )


def _same_weights(state: dict, expected: dict) -> bool:
    return state.keys() == expected.keys() and all(
        torch.equal(state[k].cpu(), v) for k, v in expected.items()
    )


def train_command(cfg: RunConfig, out: Path) -> str:
    """A ``spread train`` command that makes this run: its preset, and each key that differs from it."""
    preset = make_preset(cfg.preset, cfg.benchmark, cfg.algo.name, cfg.seed).to_dict()
    words = ["spread", "train", "--benchmark", cfg.benchmark, "--algo", cfg.algo.name]
    words += ["--seed", str(cfg.seed), "--preset", cfg.preset, "--out", str(out)]
    for section, values in cfg.to_dict().items():
        if not isinstance(values, dict):
            continue
        for key, value in values.items():
            if value != preset[section][key] and value is not None:
                text = str(value).lower() if isinstance(value, bool) else str(value)
                words.append(f"{section}.{key}={text}")
    return shlex.join(words)


def resolve_demo_dir(cfg: RunConfig, out: Path) -> Path:
    from spread.benchmarks import demo_cache_name

    if cfg.data.demo_dir:
        return Path(cfg.data.demo_dir).expanduser()
    return out.resolve().parent / "demos" / demo_cache_name(cfg.benchmark, cfg.data.image_size)


# ----------------------------------------------------------------------------------- the trainer


@dataclass(frozen=True)
class Selection:
    """Model selection so far in a phase: the best score, its epoch, and that policy's weights."""

    score: float
    epoch: int
    state: dict | None

    def progress(self, stage: int, epoch: int) -> dict:
        """The checkpoint's record of where the stage stands after ``epoch``."""
        return {"stage": stage, "epoch": epoch, "best_score": self.score, "best_epoch": self.epoch}


class Trainer:
    """Learns the task stream of ``cfg`` into ``out``; ``run()`` returns the results dict."""

    def __init__(
        self,
        cfg: RunConfig,
        out: str | os.PathLike,
        force: bool = False,
        first_stage_cache: str | os.PathLike | None = None,
        first_stage_threads: int = 0,
    ):
        """``first_stage_cache``: a folder where runs share their first stage (first_stage.py);
        ``first_stage_threads``: torch's CPU threads while this run trains that stage, for the
        runs that wait on it (0: as the rest of the run). How fast, not what it learns: not config."""
        from spread.benchmarks import get_benchmark

        self.cfg, self.out = cfg, Path(out)
        validate(cfg)
        self.bench = get_benchmark(cfg.benchmark)
        # the policy's feature size depends on its size preset alone, not on the benchmark's dimensions
        validate(
            cfg, feature_dim=build_policy_config(cfg, 1, 1, 1).embed_dim, n_benchmark_tasks=self.bench.n_tasks
        )
        orders = self.bench.task_orders()
        if cfg.protocol.task_order >= len(orders):
            raise ConfigError(
                f"protocol.task_order={cfg.protocol.task_order}: {cfg.benchmark} has {len(orders)} task "
                f"orders; valid range [0, {len(orders) - 1}]"
            )
        self.task_order = list(orders[cfg.protocol.task_order])[: cfg.protocol.n_tasks or None]
        self.method = build_method(cfg.algo)
        self.stages = make_stages(
            len(self.task_order), cfg.protocol.name, cfg.protocol.n_pretrain, self.method.joint_all_tasks
        )
        self._check_init_states()
        prepare_run_folder(self.out, cfg.to_dict(), force)
        self.stop = StopRequest()
        shared = first_stage_cache is not None and self.method.shares_first_stage
        self.first_stages = FirstStageCache(first_stage_cache) if shared else None
        self._first_stage_hold = contextlib.ExitStack()  # the first stage's lock while it trains
        self.first_stage_threads = first_stage_threads

    # -- setup ------------------------------------------------------------------------------
    def _check_init_states(self) -> None:
        e = self.cfg.eval
        for k in self.task_order:
            n_init = len(self.bench.init_states(k))
            needed = e.n_episodes + (e.heldout_episodes if e.model_selection == "heldout" else 0)
            if needed > n_init:
                raise ConfigError(
                    f"eval.n_episodes={e.n_episodes}"
                    + (
                        f" + eval.heldout_episodes={e.heldout_episodes}"
                        if e.model_selection == "heldout"
                        else ""
                    )
                    + f" needs {needed} init states; {self.cfg.benchmark} task {k} has {n_init}"
                )

    def _load_data(self) -> None:
        from spread.models.text import get_text_encoder

        cfg = self.cfg
        encoder = get_text_encoder(cfg.policy.text_encoder)
        embeddings = task_embeddings(cfg, self.bench, self.task_order, encoder)
        # every task's, for the final policy's folder: the stream's rows are the vectors above
        self.suite_embeddings = task_embeddings(cfg, self.bench, range(self.bench.n_tasks), encoder)
        demo_dir = resolve_demo_dir(cfg, self.out)
        paths = record_demos(  # reuses finished files, resumes partial ones, records the rest
            self.bench, demo_dir, tasks=self.task_order, num_demos=cfg.data.n_demos,
            image_size=cfg.data.image_size, progress=cfg.log.progress,
        )  # fmt: skip
        self.task_datasets = []
        for path, emb in zip(paths, embeddings):
            dataset = SequenceDataset.from_file(
                path, emb, seq_len=cfg.data.seq_len, max_demos=cfg.data.n_demos
            )
            if dataset.image_size != cfg.data.image_size:
                raise ConfigError(
                    f"{path} holds {dataset.image_size}px images but data.image_size={cfg.data.image_size}; "
                    "point data.demo_dir elsewhere or change data.image_size"
                )
            self.task_datasets.append(dataset.to(self.device))
        self.embeddings = embeddings
        self.demo_dir = demo_dir
        self.demo_files = paths
        first = self.task_datasets[0]
        self.joint_dim = int(first.frames["joint_states"].shape[-1])
        self.gripper_dim = int(first.frames["gripper_states"].shape[-1])
        self.text_dim = int(embeddings.shape[-1])

    def build(self) -> None:
        """The run's data, policy, method, streams and checkpoint store, seeded: what ``run()`` sets
        up before it trains, and what a tool that inspects a run (experiments/) needs."""
        from spread.models import ResNetTPolicy

        cfg = self.cfg
        self.device = resolve_device(cfg)
        if cfg.device.num_threads:
            torch.set_num_threads(cfg.device.num_threads)
        if cfg.train.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self._load_data()
        self.policy_config = build_policy_config(cfg, self.joint_dim, self.gripper_dim, self.text_dim)
        torch.manual_seed(cfg.seed)  # the policy's initial weights depend on the seed only
        self.policy = ResNetTPolicy(self.policy_config).to(self.device)
        self.forward = torch.compile(self.policy) if cfg.device.compile else self.policy
        self.audit = GradientAudit(self.policy, cfg.train.audit_every)
        self.augmenter = Augmenter(
            cfg.seed + 1, cfg.train.translation, cfg.train.augment, cfg.train.color_jitter
        )
        self.stream = BatchStream(1, cfg.train.batch_size, cfg.seed + 2)
        self.ctx = TrainContext(policy=self.policy, algo=cfg.algo, device=self.device, seed=cfg.seed)
        self.ctx.task_datasets = [[self.task_datasets[k] for k in stage] for stage in self.stages]
        self.ctx.stage_batches = self.stage_batches
        self.store = CheckpointStore(self.out / "checkpoints")
        probe_ds = self.stage_dataset(0)
        generator = torch.Generator().manual_seed(cfg.seed + 3)
        probe = torch.randperm(len(probe_ds), generator=generator)[:PROBE_WINDOWS]
        self.probe_batch = to_policy_batch(probe_ds.gather(probe), self.device)
        self.logger = RunLogger(cfg, self.out)
        self.ctx.progress = self.logger.progress

    def stage_dataset(self, stage: int) -> SequenceDataset:
        datasets = self.ctx.task_datasets[stage]
        if not hasattr(self, "_stage_cache"):
            self._stage_cache = {}
        if stage not in self._stage_cache:
            self._stage_cache[stage] = datasets[0] if len(datasets) == 1 else SequenceDataset.concat(datasets)
        return self._stage_cache[stage]

    # -- results ----------------------------------------------------------------------------
    def fresh_results(self) -> dict:
        """This run's results before it has learnt anything (spread.results.new_results)."""
        cfg = self.cfg
        return new_results(
            benchmark=cfg.benchmark,
            algo=cfg.algo.name,
            seed=cfg.seed,
            preset=cfg.preset,
            protocol={"name": cfg.protocol.name, "n_pretrain": cfg.protocol.n_pretrain},
            model_selection=cfg.eval.model_selection,
            config=cfg.to_dict(),
            tasks=[
                {"index": t.index, "name": t.name, "language": t.language}
                for t in (self.bench.task(i) for i in self.task_order)
            ],
            task_order=self.task_order,
            stages=self.stages,
            versions=versions(),
        )

    def write_results(self) -> None:
        write_results(self.out / RESULTS_FILE, self.results)

    # -- evaluation -------------------------------------------------------------------------
    def evaluate_task(self, policy, position: int, stage: int, selection: bool, seed: int) -> float:
        """Success rate of ``policy`` on the task at stream position ``position``."""
        return float(self.evaluate_episodes(policy, position, stage, selection, seed).success_rate)

    def evaluate_episodes(
        self, policy, position: int, stage: int, selection: bool, seed: int, video_episodes=()
    ):
        """``evaluate_task``'s ``EvalResult``, with the frames of ``video_episodes``."""
        from spread.evaluation.policy_runner import PolicyRunner, evaluate_seeded
        from spread.evaluation.video import VIDEO_SIZE

        cfg = self.cfg
        task = self.task_order[position]
        policy = self.method.eval_policy(self.method.acting_policy(policy, self.ctx), stage, self.ctx)
        runner = PolicyRunner(policy, self.embeddings[position], cfg.data.seq_len, self.device, seed=seed)
        started = time.perf_counter()
        result = evaluate_seeded(
            runner,
            self.bench,
            task,
            eval_init_ids(cfg, self.bench, task, selection),
            seed,
            cuda_devices=[self.device.index or 0] if self.device.type == "cuda" else [],
            n_workers=cfg.eval.n_envs,
            image_size=cfg.data.image_size,
            max_steps=cfg.eval.max_steps or None,
            video_episodes=video_episodes,
            video_size=VIDEO_SIZE,
        )
        self.results["timings"]["eval_s"] += time.perf_counter() - started
        if cfg.log.progress:  # evaluations take minutes on a CPU: say what just happened
            from tqdm.auto import tqdm

            language = self.results["tasks"][position]["language"]
            tqdm.write(
                f"  eval task {position} ({language!r}) in stage {stage}: "
                f"{sum(result.successes)}/{len(result.successes)} in {time.perf_counter() - started:.0f} s"
            )
        return result

    def _selection_eval(self, stage: int, epoch: int, record: bool, phase: int = 0) -> float:
        scores = []
        for position in self.stages[stage]:
            seed = selection_eval_seed(self.cfg.seed, position, stage, epoch, phase)
            rate = self.evaluate_task(self.policy, position, stage, selection=True, seed=seed)
            scores.append(rate)
            if record:
                self.results["curves"][position].append(rate)
                self.results["curve_epochs"][position].append(epoch)
                self.logger.scalar(f"curve/task{position}", rate, self.ctx.step)
        if record:
            self.write_results()
        return float(np.mean(scores))

    # -- one epoch --------------------------------------------------------------------------
    def stage_batches(self):
        """One pass of policy-ready, augmented batches of the current stage (no replay)."""
        dataset = self.stage_dataset(self.ctx.stage)
        self.stream.n_windows = len(dataset)
        for windows in self.stream.epoch(self.cfg.train.max_steps_per_epoch):
            yield self.augmenter(to_policy_batch(dataset.gather(windows), self.device))

    def train_epoch(
        self,
        optimizer,
        schedule: TaskSchedule,
        epoch: int,
        partial: dict | None = None,
        stoppable: bool = False,
    ) -> dict[str, float]:
        """One pass over the stage's batches; mean loss terms.

        ``partial`` (what an interrupted epoch left in its checkpoint) resumes the epoch: the same
        batch order, its first steps already done. With ``stoppable``, a requested stop ends the
        epoch at the next step boundary by raising ``StopAtStep`` with that state.
        """
        cfg, ctx = self.cfg, self.ctx
        dataset = self.stage_dataset(ctx.stage)
        self.stream.n_windows = len(dataset)
        self._train_mode()
        if partial is not None:
            self.stream.load_state_dict(partial["stream"])
        stream_before = self.stream.state_dict()
        # loss sums stay on the device (float64, as Python's float sums were) until read back
        sums = {name: torch.tensor(value, dtype=torch.float64, device=self.device)
                for name, value in (partial["sums"] if partial else {}).items()}  # fmt: skip
        n_steps = first_step = partial["steps"] if partial else 0
        sync_every = self.sync_every()
        guard = FiniteGuard(self.device)
        stopped = False
        timings = self.results["timings"]
        epoch_start = time.perf_counter()
        for windows in self.stream.epoch(cfg.train.max_steps_per_epoch)[first_step:]:
            data_start = time.perf_counter()
            batch = to_policy_batch(self.method.extend_batch(dataset.gather(windows), ctx), self.device)
            augment_start = time.perf_counter()
            timings["data_wait_s"] += augment_start - data_start
            batch = self.augmenter(batch)
            timings["augment_s"] += time.perf_counter() - augment_start
            first_of_stage = epoch == 1 and n_steps == 0
            terms, total = self.train_step(
                batch, optimizer, schedule, guard, sync_every == 1, epoch, first_of_stage
            )
            for name, value in {**terms, "total": total}.items():
                sums[name] = sums[name] + value.double() if name in sums else value.double()
            n_steps += 1
            ctx.step += 1
            if sync_every > 1 and n_steps % sync_every == 0:
                guard.raise_if_bad(lambda step: self._where(epoch, step))
            stopped = stoppable and self.stop.signum is not None
            if stopped:
                break
        guard.raise_if_bad(lambda step: self._where(epoch, step))
        totals = {name: float(value) for name, value in sums.items()}  # the epoch's one read-back
        timings["train_s"] += time.perf_counter() - epoch_start
        timings["steps"] += n_steps - first_step
        if stopped:
            raise StopAtStep({"epoch": epoch, "steps": n_steps, "sums": totals, "stream": stream_before})
        return {name: value / max(n_steps, 1) for name, value in totals.items()}

    def train_step(
        self,
        batch: dict,
        optimizer,
        schedule: TaskSchedule,
        guard: FiniteGuard,
        check: bool,
        epoch: int,
        first_of_stage: bool = False,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One optimizer step on a policy-ready batch (spread/training/step.py): the loss terms
        (detached) and their total.

        Nothing here reads a value back from the device unless ``check`` (or the audit) asks:
        the guard records a non-finite term or gradient norm, and with ``check`` raises before
        the optimizer step; otherwise the caller reads it at its next sync point.
        """

        def guard_step(terms: dict, grad_norm: torch.Tensor) -> None:
            guard.watch(self.ctx.step, terms, grad_norm)
            if check:
                guard.raise_if_bad(lambda step: self._where(epoch, step))

        return train_step(
            self.forward, self.method, self.ctx, batch, optimizer,
            schedule=schedule, grad_clip=self.cfg.train.grad_clip,
            autocast=autocast_context(self.cfg, self.device), audit=self.audit,
            first_of_stage=first_of_stage, before_update=guard_step,
        )  # fmt: skip

    def sync_every(self) -> int:
        """How often the loop reads back from the device (``device.sync_every``, 0 = by device)."""
        return self.cfg.device.sync_every or (1 if self.device.type == "cpu" else 50)

    def _where(self, epoch: int, step: int) -> str:
        """Where a fault happened, for its message; what is on disk is still the last checkpoint's."""
        ctx = self.ctx
        return (
            f"at step {step} (stage {ctx.stage}, task(s) "
            f"{[self.task_order[p] for p in self.stages[ctx.stage]]}, epoch {epoch}); "
            f"the last checkpoint and results.json in {self.out} are intact"
        )

    def _stop_if_requested(self, where: str) -> None:
        """After a checkpoint: end the run if SIGINT / SIGTERM asked for it."""
        if self.stop.signum is not None:
            raise TrainingInterrupted(
                f"stopped by {signal.Signals(self.stop.signum).name} {where} (step {self.ctx.step}), "
                f"checkpoint written; the same command resumes the run in {self.out}",
                self.stop.signum,
            )

    def _train_mode(self) -> None:
        self.policy.train()
        self.method.after_train_mode(self.ctx)

    @torch.no_grad()
    def _zero_shot_pass(self) -> None:
        """LIBERO's epoch 0: one no-grad pass over the new task's augmented batches in train mode.

        LIBERO computes the zero-shot loss this way before its epoch-0 evaluation, and in train
        mode BatchNorm moves its running statistics towards the new task's; the epoch-0
        evaluation, and the epoch-0 policy model selection may keep, carry them.
        """
        self._train_mode()
        with autocast_context(self.cfg, self.device):
            for batch in self.stage_batches():
                self.forward(batch)

    def make_optimizer(self, n_epochs: int, fresh_policy: bool = False):
        """A stage's AdamW and its lr schedule over ``n_epochs`` (warm-up unless a fresh first policy)."""
        t = self.cfg.train
        # foreach: the update in a few multi-tensor ops, as torch already does on CUDA; on the CPU the
        # same numbers bit for bit as its per-parameter loop, ~2 ms a step sooner (benchmarks/bench_step.py)
        optimizer = torch.optim.AdamW(
            self.policy.parameters(), lr=t.lr, weight_decay=t.weight_decay, foreach=True
        )
        warmup = 0 if (fresh_policy and not t.warmup_first_stage) else t.warmup_steps
        return optimizer, TaskSchedule(optimizer, n_epochs, t.lr, t.lr_min, warmup)

    def _post_task_phase(self, stage: int, n_epochs: int) -> None:
        """The second phase a part asked for (PackNet's post-prune finetuning), not in the curves.

        As LIBERO's PackNet: a fresh optimizer whose cosine spans the phase's own epochs, and the
        policy it starts from is never a candidate (its best score starts at -1), so an epoch of
        the phase is always what the stage keeps.
        """
        optimizer, schedule = self.make_optimizer(n_epochs)
        best = self._train_phase(stage, n_epochs, optimizer, schedule, Selection(-1.0, 0, None), phase=1)
        if best.state is not None:
            self._restore_selected(best.state)

    def _record_losses(self, stage: int, epoch: int, means: dict[str, float]) -> None:
        losses = self.results["losses"].setdefault(str(stage), {})
        for name, value in means.items():
            losses.setdefault(name, []).append(value)
        entries = {f"loss/{name}": value for name, value in means.items()}
        self.logger.scalars({**entries, "progress/epoch": epoch}, self.ctx.step)

    def _record_audit(self, stage: int, epoch: int, phase: int = 0) -> None:
        summary = self.audit.epoch_summary()
        if summary is None:
            return
        summary = {"epoch": epoch, "phase": phase, **summary}
        self.results.setdefault("audit", {}).setdefault(str(stage), []).append(summary)
        entries = {"audit/clip_fraction": summary["clip_fraction"] or 0.0}
        for term, stats in summary["terms"].items():
            for key, value in stats.items():
                if value is not None:
                    entries[f"audit/{term}/{key}"] = value
        self.logger.scalars(entries, self.ctx.step)

    # -- checkpoints ------------------------------------------------------------------------
    def _checkpoint(self, progress: dict, optimizer=None, schedule=None, best_state=None) -> None:
        state = {
            "progress": progress,
            "results": self.results,
            "method": self.method.state_dict(),
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "scheduler": schedule.state_dict() if schedule is not None else None,
            "best_policy": best_state,
            "rng": rng_state(),
            "stream": self.stream.state_dict(),
            "augmenter": self.augmenter.state_dict(),
            "step": self.ctx.step,
            "probe_latents": self.probe_latents,
        }
        self.store.save(self.policy, state)

    def _restore(self):
        loaded = self.store.load_latest()
        if loaded is None:
            return None
        policy_state, state = loaded
        self.policy.load_state_dict(policy_state)
        self.results = state["results"]
        self.ctx.stage = state["progress"]["stage"]
        self.method.load_state_dict(state["method"], self.ctx)
        set_rng_state(state["rng"])
        self.stream.load_state_dict(state["stream"])
        self.augmenter.load_state_dict(state["augmenter"])
        self.ctx.step = state["step"]
        self.probe_latents = state["probe_latents"]
        return state

    # -- the run ----------------------------------------------------------------------------
    def run(self) -> dict:
        """Hold ``out`` (``RunLockError`` at once if another process does), learn, release it."""
        with RunLock(self.out), self.stop, self._first_stage_hold:
            return self._run()

    def _run(self) -> dict:
        started = time.perf_counter()
        self.build()
        self.results = self.fresh_results()
        self.probe_latents = None
        state = self._restore()
        if self.results["status"] == "complete":
            self.write_results()  # a damaged or deleted results.json comes back from the checkpoint
            self._repair_saved_policies()  # and so do the policy files it holds
            return self.results
        if state is not None:
            self.results["timings"]["resumed"] = self.results["timings"].get("resumed", 0) + 1
        self.logger.resume(self.ctx.step if state is not None else None)
        progress = (
            state["progress"] if state else {"stage": 0, "epoch": -1, "best_score": -1.0, "best_epoch": 0}
        )
        try:
            for stage in range(progress["stage"], len(self.stages)):
                self.ctx.stage = stage
                resume = state if (state and state["progress"]["stage"] == stage) else None
                self._run_stage(stage, progress if resume else None, resume)
                if stage + 1 < len(self.stages):
                    self._stop_if_requested(f"after stage {stage}")
                state, progress = None, {"stage": stage + 1, "epoch": -1, "best_score": -1.0, "best_epoch": 0}
            self.results["metrics"] = self._metrics()
            metrics = {f"metrics/{k}": v for k, v in self.results["metrics"].items() if isinstance(v, float)}
            self.logger.scalars(metrics, self.ctx.step)
            self.results["status"] = "complete"
            self.results["timings"]["total_s"] = self.results["timings"].get("total_s", 0.0)
            self.results["timings"]["total_s"] += time.perf_counter() - started
            self.write_results()
            self._save_final_policy()
            self._checkpoint({"stage": len(self.stages), "epoch": -1, "best_score": -1.0, "best_epoch": 0})
        finally:
            self.logger.close()
        return self.results

    def _train_phase(
        self,
        stage: int,
        n_epochs: int,
        optimizer,
        schedule: TaskSchedule,
        best: Selection,
        first_epoch: int = 1,
        partial: dict | None = None,
        phase: int = 0,
    ) -> Selection:
        """Train epochs ``first_epoch..n_epochs`` of a stage, evaluating on LIBERO's schedule; the
        best evaluated policy (LIBERO's model selection, or the last under ``eval.keep=last``).

        Phase 0, the stage's own, records losses and curves and checkpoints every epoch, so a
        stopped run resumes inside it; a part's post-task phase (1) only selects.
        """
        cfg, main = self.cfg, phase == 0
        epochs = range(first_epoch, n_epochs + 1)
        if main:
            epochs = self.logger.progress(epochs, f"stage {stage + 1}/{len(self.stages)}")
        for epoch in epochs:
            lr = optimizer.param_groups[0]["lr"]  # the epoch's first step's (warm-up moves it within)
            try:
                means = self.train_epoch(optimizer, schedule, epoch, partial, stoppable=main)
            except StopAtStep as stop:
                progress = {**best.progress(stage, epoch - 1), "partial": stop.partial}
                self._checkpoint(progress, optimizer, schedule, best.state)
                self._stop_if_requested(f"in epoch {epoch} of stage {stage}")
            partial = None
            self.logger.scalar("train/lr", lr, self.ctx.step)
            if main:
                self._record_losses(stage, epoch, means)
            self._record_audit(stage, epoch, phase=phase)
            if is_eval_epoch(epoch, n_epochs, cfg.eval.every):
                score = self._selection_eval(stage, epoch, record=main, phase=phase)
                if score > best.score or (cfg.eval.keep == "last" and epoch == n_epochs):
                    best = Selection(score, epoch, self._selected_state())
            schedule.after_epoch()
            if main:
                self._checkpoint(best.progress(stage, epoch), optimizer, schedule, best.state)
                self._stop_if_requested(f"after epoch {epoch} of stage {stage}")
        return best

    def _run_stage(self, stage: int, progress: dict | None, state: dict | None) -> None:
        cfg = self.cfg
        n_epochs = (cfg.train.first_stage_epochs if stage == 0 else 0) or cfg.train.n_epochs
        optimizer, schedule = self.make_optimizer(n_epochs, fresh_policy=stage == 0)
        stage_start = time.perf_counter()
        # resumed too: hold the key (a parallel run waits) or take the stage another run finished
        if stage == 0 and self._load_first_stage():
            return
        with torch_threads(self.first_stage_threads if stage == 0 else 0):
            best = self._learn_stage(stage, n_epochs, optimizer, schedule, progress, state)
        if stage == 0:
            self._save_first_stage(best.state, best.epoch)
        self._end_stage(stage, best.state, best.epoch)
        self.results["timings"]["stages"].append(time.perf_counter() - stage_start)

    def _learn_stage(self, stage, n_epochs, optimizer, schedule, progress, state) -> Selection:
        """The stage's epoch-0 evaluation (or its resumed state) and its epochs: the kept policy."""
        cfg = self.cfg
        if progress is None or progress["epoch"] < 0:
            self.logger.scalar("progress/stage", stage, self.ctx.step)
            self.method.start_task(self.ctx)
            if cfg.train.zero_shot_pass:
                self._zero_shot_pass()
            score = self._selection_eval(stage, 0, record=True)
            best = Selection(score, 0, self._selected_state())
            first_epoch, partial = 1, None
            self._checkpoint(best.progress(stage, 0), optimizer, schedule, best.state)
            self._stop_if_requested(f"after the epoch-0 evaluation of stage {stage}")
        else:
            optimizer.load_state_dict(state["optimizer"])
            schedule.load_state_dict(state["scheduler"])
            best_state = {k: v.to(self.device) for k, v in state["best_policy"].items()}
            best = Selection(progress["best_score"], progress["best_epoch"], best_state)
            first_epoch = progress["epoch"] + 1
            partial = progress.get("partial")  # an epoch a signal interrupted
        return self._train_phase(stage, n_epochs, optimizer, schedule, best, first_epoch, partial)

    # -- the first stage shared between methods (first_stage.py) --------------------------------
    @functools.cached_property  # hashed once: the key is asked before the first stage and after it
    def _first_stage_demo_digests(self) -> list[str]:
        return [sha256_file(self.demo_files[position]) for position in self.stages[0]]

    def _first_stage_key(self) -> str:
        return first_stage_key(self.cfg.to_dict(), versions(), self._first_stage_demo_digests)

    def _save_first_stage(self, best_state: dict, best_epoch: int) -> None:
        if self.first_stages is None:
            return
        key = self._first_stage_key()
        # which snapshot every run that shares it started from, and the CPU kind that trained it
        self.results["first_stage"] = {"key": key, "trained_on_cpu": versions()["cpu"]}
        snapshot = {
            "best_policy": best_state,
            "best_epoch": best_epoch,
            "results": {k: self.results[k] for k in SHARED_RESULT_KEYS if k in self.results},
            "rng": rng_state(),
            "stream": self.stream.state_dict(),
            "augmenter": self.augmenter.state_dict(),
            "step": self.ctx.step,
        }
        note = f"trained here and saved to the first-stage cache {self.first_stages.root}, key {key}"
        try:
            self.first_stages.save(key, snapshot, source=str(self.out))
        except OSError as exc:  # a cache that cannot be written costs the next run time, not this run
            warnings.warn(f"first stage not shared: {exc}", FirstStageWarning, stacklevel=2)
            note = f"trained here, not shared ({exc}), key {key}"
        self.logger.scalar("first_stage/loaded", 0.0, self.ctx.step)
        self.logger.text("first_stage", note, self.ctx.step)
        self._first_stage_hold.close()  # a run waiting for this stage loads it now

    def _load_first_stage(self) -> bool:
        """Take the first stage another run trained identically; False when there is none."""
        if self.first_stages is None:
            return False
        started = time.perf_counter()
        key = self._first_stage_key()
        self._first_stage_hold.enter_context(self.first_stages.hold(key))  # held until it is saved
        snapshot = self.first_stages.load(key)
        if snapshot is None:
            return False
        self._first_stage_hold.close()
        self.method.start_task(self.ctx)
        self.results.update(snapshot["results"])
        set_rng_state(snapshot["rng"])
        self.stream.load_state_dict(snapshot["stream"])
        self.augmenter.load_state_dict(snapshot["augmenter"])
        self.ctx.step = snapshot["step"]
        best_state = {k: v.to(self.device) for k, v in snapshot["best_policy"].items()}
        self.results["first_stage_shared"] = True
        self._log_loaded_first_stage(key)
        self._end_stage(0, best_state, snapshot["best_epoch"])
        self.results["timings"]["stages"].append(time.perf_counter() - started)
        return True

    def _log_loaded_first_stage(self, key: str) -> None:
        """Log a loaded first stage as the run that trained it did, at the same steps (each epoch
        of the stage takes as many optimizer steps); a resumed run only the steps it has not."""
        log = self.logger
        if not log.enabled:
            return
        n_epochs = self.cfg.train.first_stage_epochs or self.cfg.train.n_epochs
        per_epoch, since = self.ctx.step // n_epochs, log.first_new_step
        log.scalar("first_stage/loaded", 1.0, 0)
        log.text("first_stage", f"loaded from the first-stage cache {self.first_stages.root}, key {key}", 0)
        if since == 0:
            log.scalar("progress/stage", 0, 0)
        for position in self.stages[0]:
            for epoch, rate in zip(self.results["curve_epochs"][position], self.results["curves"][position]):
                if epoch * per_epoch >= since:
                    log.scalar(f"curve/task{position}", rate, epoch * per_epoch)
        _, schedule = self.make_optimizer(n_epochs, fresh_policy=True)  # to replay the stage's lr
        losses = self.results["losses"].get("0", {})
        for epoch in range(1, n_epochs + 1):
            if epoch * per_epoch < since:
                continue
            schedule.load_state_dict({"epoch": epoch - 1, "step_count": (epoch - 1) * per_epoch})
            log.scalar("train/lr", schedule.rate(), epoch * per_epoch)
            entries = {
                f"loss/{name}": values[epoch - 1] for name, values in losses.items() if len(values) >= epoch
            }
            log.scalars({**entries, "progress/epoch": epoch}, epoch * per_epoch)

    def _log_stage_end(self, stage: int, row: dict[int, float]) -> None:
        """The success of every task seen so far (the matrix row) and the matrix as an image."""
        entries = {f"success/task{position}": rate for position, rate in row.items()}
        entries["success/mean"] = float(np.mean(list(row.values())))
        self.logger.scalars(entries, self.ctx.step)
        self.logger.success_matrix(self.results["success_matrix"], self.ctx.step)

    def _log_video(self, stage: int, position: int, result) -> None:
        """Episode 0 of a stage-end evaluation (``log.videos``): OUT/videos/*.mp4 and the log."""
        from spread.evaluation.video import save_video

        frames = result.videos[0]
        outcome = "success" if result.successes[0] else "failure"
        path = save_video(frames, self.out / "videos" / f"stage{stage}_task{position}_{outcome}.mp4")
        self.logger.video(f"video/task{position}", frames, path, self.ctx.step)

    def _selected_state(self) -> dict:
        """What model selection keeps of an epoch: the policy's weights, and the tensors of a
        model the method trains instead (under METHOD_STATE_PREFIX)."""
        state = copy.deepcopy(self.policy.state_dict())
        selected = self.method.selected_state(self.ctx)
        state.update({METHOD_STATE_PREFIX + k: v.detach().clone() for k, v in selected.items()})
        return state

    def _restore_selected(self, state: dict) -> None:
        own = {
            k[len(METHOD_STATE_PREFIX) :]: v for k, v in state.items() if k.startswith(METHOD_STATE_PREFIX)
        }
        self.policy.load_state_dict({k: v for k, v in state.items() if not k.startswith(METHOD_STATE_PREFIX)})
        if own:
            self.method.load_selected_state(own, self.ctx)

    def _end_stage(self, stage: int, best_state: dict, best_epoch: int) -> None:
        self._restore_selected(best_state)
        for position in self.stages[stage]:
            self.results["best_epochs"][position] = best_epoch
        self.method.end_task(self.ctx)
        post_task_epochs = self.method.post_task_epochs(self.ctx)
        if post_task_epochs:
            self._post_task_phase(stage, post_task_epochs)
        seen = [p for s in self.stages[: stage + 1] for p in s]
        stage_of = {p: s for s, members in enumerate(self.stages) for p in members}
        row = {}
        for position in self.logger.progress(seen, f"evaluate {len(seen)} task(s)"):
            seed = matrix_eval_seed(self.cfg.seed, position, stage)
            film = [0] if self.cfg.log.videos else []  # frames the evaluation has anyway
            result = self.evaluate_episodes(
                self.policy, position, stage_of[position], selection=False, seed=seed, video_episodes=film
            )
            row[position] = float(result.success_rate)
            if result.videos:
                self._log_video(stage, position, result)
        for tau in self.stages[stage]:  # a jointly learned stage fills each of its rows the same way
            for position, rate in row.items():
                if position <= tau:
                    self.results["success_matrix"][tau][position] = rate
        self._log_stage_end(stage, row)
        self._record_drift()
        save_policy(stage_policy_dir(self.out, stage), self.acting_policy)
        self.write_results()
        self._checkpoint({"stage": stage + 1, "epoch": -1, "best_score": -1.0, "best_epoch": 0})

    @torch.no_grad()
    def _record_drift(self) -> None:
        from spread.metrics import representation_drift

        if not self.method.acts_with_trainer_policy:
            return  # BUDS' and LOTUS's ResNet-T never acts: its drift (BatchNorm statistics) says nothing
        with eval_mode(self.policy):
            latents = {k: v.float().cpu() for k, v in self.policy(self.probe_batch).latents.items()}
        if self.probe_latents is not None:
            for name, value in representation_drift(self.probe_latents, latents).items():
                self.results["drift"].setdefault(name, []).append(value)
        self.probe_latents = latents

    @property
    def acting_policy(self) -> torch.nn.Module:
        """What the method acts with and the run saves: the trainer's policy, or the model a part
        trains in its place (BUDS' and LOTUS's hierarchical policy; ``Part.acting_policy``)."""
        return self.method.acting_policy(self.policy, self.ctx)

    def _repair_saved_policies(self) -> None:
        """A complete run's saved policies against its checkpoint, which holds the last stage's:
        that stage's policy and RUN/policy are rewritten when damaged, missing or of another model
        (the flat policy a BUDS or LOTUS run saved before it saved its hierarchical one); a damaged
        earlier stage is named in a warning (no checkpoint holds it any more)."""
        policy = self.acting_policy
        expected = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
        last = len(self.stages) - 1
        for stage in range(last + 1):
            folder = stage_policy_dir(self.out, stage)
            try:
                state = load_policy_state(folder)
            except CheckpointError as exc:
                if stage < last:
                    warnings.warn(f"{exc}; no checkpoint holds stage {stage}'s policy any more", stacklevel=2)
                    continue
                state = {}
            if stage == last and not _same_weights(state, expected):
                save_policy(folder, policy)
        try:
            final = PretrainedPolicy.from_pretrained(self.out / FINAL_POLICY_DIR).policy.state_dict()
        except PretrainedPolicyError:
            final = {}
        if not _same_weights(final, expected):
            self._save_final_policy()

    def _save_final_policy(self) -> None:
        """RUN/policy/: the final policy as a folder that stands alone (spread.models.pretrained)."""
        if self.method.adapts_policy_per_task:
            return  # PackNet acts with a weight mask per task, which a policy folder does not hold
        self.acting_policy.save_pretrained(
            self.out / FINAL_POLICY_DIR,
            benchmark=self.cfg.benchmark,
            tasks=self.bench.tasks,
            task_embeddings=self.suite_embeddings,
            text_encoder=self.cfg.policy.text_encoder,
            text_norm=self.cfg.policy.text_norm,
            image_convention=self.bench.image_convention,
            results=self.results,
            command=train_command(self.cfg, self.out),
        )

    def _metrics(self) -> dict:
        from spread.metrics import lifelong_metrics

        return lifelong_metrics(self.results["success_matrix"], self.results["curves"])


# ----------------------------------------------------------------------------------- demos


def run_training(
    benchmark: str,
    algo: str,
    seed: int = 0,
    out: str | os.PathLike = "runs/run",
    preset: str = "quick",
    overrides=(),
    force: bool = False,
    first_stage_cache: str | os.PathLike | None = None,
    first_stage_threads: int = 0,
) -> dict:
    """Train ``algo`` on ``benchmark`` into ``out`` (resuming if it holds this run); return the results."""
    cfg = resolve_config(benchmark, algo, seed, preset, overrides)
    trainer = Trainer(cfg, out, force, first_stage_cache, first_stage_threads)
    return trainer.run()
