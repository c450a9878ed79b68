"""The training-loop part of BUDS and LOTUS: skill discovery, sub-skills, meta-controller, replay.

Per stage, in the trainer's hooks (docs/training.md, "BUDS and LOTUS"):

  start_task   discover the new task's skills (LOTUS: the incremental rule against the library
               after the first stage; BUDS: its own spectral clustering, always new skills), train
               every skill the new task uses on its windows plus the replayed old demonstrations'
               (``skill_epochs``, LOTUS's selection by training loss every 5 epochs), then compute
               the meta-controller's targets with the trained subgoal encoders
  extend_batch the step's batch becomes a batch of the meta-controller's windows (new task and
               replayed demonstrations)
  loss_terms   ``lotus/skill_id``, ``lotus/subgoal``, ``lotus/kl``; ``after_step`` steps the
               meta-controller's own AdamW
  acting_policy  the hierarchical policy (the skills and the meta-controller): every evaluation
               acts through it, and it is what the trainer saves after each stage and as RUN/policy
  selected_state  the meta-controller's weights, which the trainer's model selection keeps with
               each candidate epoch and restores for the epoch it selects

``trains_policy = False``: the trainer takes no behaviour-cloning step on its flat ResNet-T (which
stays as built and is never evaluated nor saved); the meta-controller is the model its epochs train.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch import nn

from spread.algos.base import Part, TrainContext
from spread.data.augment import Augmenter
from spread.skills.clustering import Segment, SkillLibrary, cluster_segments
from spread.skills.features import demo_frames, get_step_features
from spread.skills.policies import HierarchicalConfig, HierarchicalPolicy, MetaController, SubskillPolicy
from spread.skills.segmentation import segment_demo
from spread.skills.windows import TaskSegments, meta_frames, meta_window_rows, skill_windows

SEGMENTS_PER_DEMO = 1  # LOTUS's README run: agglomoration.segment_scale=1 (the root's children)
SKILL_SELECT_EVERY = 5  # LOTUS's learn_one_skill keeps the best training loss every eval_every epochs
GRAD_CLIP = 100.0  # LIBERO's train.grad_clip, which LOTUS's sub-skills and meta-controller use
FRAME_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "actions")


def gather(task: TaskSegments, rows: torch.Tensor) -> dict[str, torch.Tensor]:
    """Frames of ``rows`` (W, L) of one task's dataset, as the trainer's uint8 batches."""
    ds = task.dataset
    rows = rows.to(ds.frames["actions"].device)
    batch = {key: ds.frames[key][rows] for key in FRAME_KEYS}
    batch["task_emb"] = ds.task_embs[task.task_emb_row].expand(len(rows), -1)
    batch["pad_mask"] = torch.ones(rows.shape, dtype=torch.bool, device=rows.device)
    return batch


def _cat(parts: list[dict]) -> dict:
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


class SkillHierarchy(Part):
    """BUDS (``continual=False``) or LOTUS (``continual=True``) over the trainer's stages."""

    trains_policy = False  # the meta-controller (and the skills, in start_task) are what it trains

    def __init__(self, cfg, continual: bool):
        """``cfg``: the run's ``algo`` section; its ``SkillSettings`` keys are read here, once."""
        from types import SimpleNamespace

        from spread.algos.settings import SkillSettings

        self.cfg = SimpleNamespace(
            **{f.name: getattr(cfg, f.name) for f in dataclasses.fields(SkillSettings)}
        )
        self.continual = continual
        self.library = SkillLibrary()
        self.learnt: list[TaskSegments] = []  # every finished task with all its demos' segments
        self.stage_tasks: list[TaskSegments] = []
        self.skills = nn.ModuleList()  # the policy's, once built
        self.meta: MetaController | None = None
        self.policy: HierarchicalPolicy | None = None
        self.optimizer = None
        self._features = None

    # -- building ---------------------------------------------------------------------------
    def _ensure_models(self, ctx: TrainContext) -> None:
        if self.meta is None:  # no skill yet: each is added as the library discovers it
            config = HierarchicalConfig(ctx.policy.config, meta_every=self.cfg.meta_every)
            self.policy = HierarchicalPolicy(config).to(ctx.device)
            self.meta, self.skills = self.policy.meta, self.policy.skills

    def _new_skill(self, ctx: TrainContext) -> None:
        torch.manual_seed(ctx.seed * 1000 + len(self.skills))  # a skill's start depends on the seed
        self.skills.append(SubskillPolicy(ctx.policy.config).to(ctx.device))

    # -- skill discovery --------------------------------------------------------------------
    def _demo_features(self, dataset) -> list[np.ndarray]:
        if self._features is None:
            self._features = get_step_features(self.cfg.skill_features)
        return [self._features(demo_frames(dataset, d)) for d in range(len(dataset.demo_lengths))]

    def discover(self, datasets: list, first_task: int) -> list[TaskSegments]:
        """Label the segments of every demo of ``datasets`` (one task each) with skill ids."""
        c = self.cfg
        features = [self._demo_features(ds) for ds in datasets]
        bounds = [
            [segment_demo(f, c.agglomeration_step, "global_pooling", "cos", SEGMENTS_PER_DEMO) for f in task]
            for task in features
        ]
        if self.continual and self.library.entries:
            labelled = [
                self.library.add_task(b, f, first_task + i, c.skill_footprint_scale)
                for i, (b, f) in enumerate(zip(bounds, features))
            ]
        else:
            flat_bounds = [demo for task in bounds for demo in task]
            flat_features = [demo for task in features for demo in task]
            flat = cluster_segments(
                flat_bounds, flat_features, c.skill_k, c.skill_min_length, c.skill_footprint_scale
            )
            offset = self.library.n_skills  # BUDS: a task's skills are its own
            labelled, start = [], 0
            for i, task in enumerate(bounds):
                segs = [
                    [Segment(k, s.start, s.end, s.skill + offset) for s in flat[start + k]]
                    for k in range(len(task))
                ]
                start += len(task)
                labelled.append(segs)
                footprints = [
                    np.concatenate([f[s.start], f[(s.start + s.end) // 2], f[s.end]])
                    * c.skill_footprint_scale
                    for f, demo in zip(features[i], segs)
                    for s in demo
                ]
                self.library.add(np.stack(footprints), [s.skill for d in segs for s in d], first_task + i)
        return [TaskSegments(ds, segs) for ds, segs in zip(datasets, labelled)]

    def replayed(self) -> list[TaskSegments]:
        """The old tasks' first ``replay_demos`` demonstrations (LOTUS's old_task_demo_num)."""
        n = self.cfg.replay_demos
        return [TaskSegments(t.dataset, t.segments[:n]) for t in self.learnt if n]

    # -- sub-skills -------------------------------------------------------------------------
    def _skill_batches(self, sources, skill, ctx, generator):
        seq_len, horizon = ctx.policy.config.seq_len, self.cfg.subgoal_horizon
        parts = [(t, *skill_windows(t, skill, seq_len, horizon)) for t in sources]
        parts = [p for p in parts if len(p[1])]
        sizes = torch.tensor([len(p[1]) for p in parts])
        order = torch.randperm(int(sizes.sum()), generator=generator)
        batches = order.split(self.cfg.skill_batch_size)
        if self.cfg.skill_steps_per_epoch:
            batches = batches[: self.cfg.skill_steps_per_epoch]
        bounds = torch.cat([torch.zeros(1, dtype=torch.long), sizes.cumsum(0)])
        for flat in batches:
            out = []
            for k, (task, rows, goals) in enumerate(parts):
                local = flat[(flat >= bounds[k]) & (flat < bounds[k + 1])] - bounds[k]
                if len(local):
                    batch = gather(task, rows[local])
                    batch["subgoal_rgb"] = task.dataset.frames["agentview_rgb"][goals[local].to(rows.device)]
                    out.append(batch)
            yield _cat(out)

    def _ready(self, batch: dict, ctx: TrainContext, augmenter: Augmenter | None) -> dict:
        batch = {k: v.to(ctx.device) for k, v in batch.items()}
        for key in ("agentview_rgb", "eye_in_hand_rgb", "subgoal_rgb"):
            batch[key] = batch[key].float().div(255.0)
        return augmenter(batch) if augmenter is not None else batch

    def _skill_loss(self, skill: SubskillPolicy, batch: dict) -> torch.Tensor:
        return -skill(batch).log_prob(batch["actions"]).mean()

    @torch.no_grad()
    def _eval_loss(self, skill, sources, index, ctx, seed) -> float:
        skill.eval()
        generator = torch.Generator().manual_seed(seed)
        losses = [
            float(self._skill_loss(skill, self._ready(b, ctx, None)))
            for b in self._skill_batches(sources, index, ctx, generator)
        ]
        return float(np.mean(losses))

    def train_skill(self, index: int, sources: list[TaskSegments], ctx: TrainContext, desc: str = "") -> None:
        """LOTUS's learn_one_skill: AdamW + cosine, keep the lowest training loss (epoch 0 included);
        its epochs in the run's progress bars as ``desc``."""
        c, skill = self.cfg, self.skills[index]
        seed = ctx.seed * 7919 + ctx.stage * 101 + index
        generator = torch.Generator().manual_seed(seed)
        augmenter = Augmenter(seed, translation=max(2, ctx.policy.config.image_size // 16))
        optimizer = torch.optim.AdamW(skill.parameters(), lr=c.skill_lr, weight_decay=1e-4)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, max(c.skill_epochs, 1), eta_min=c.skill_lr / 10
        )
        best_loss, best_state = self._eval_loss(skill, sources, index, ctx, seed), None
        for epoch in ctx.progress(range(1, c.skill_epochs + 1), desc or f"skill {index}"):
            skill.train()
            for batch in self._skill_batches(sources, index, ctx, generator):
                loss = self._skill_loss(skill, self._ready(batch, ctx, augmenter))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(skill.parameters(), GRAD_CLIP)
                optimizer.step()
            schedule.step()
            if epoch % SKILL_SELECT_EVERY == 0 or epoch == c.skill_epochs:
                loss = self._eval_loss(skill, sources, index, ctx, seed)
                if loss <= best_loss:
                    best_loss, best_state = loss, copy.deepcopy(skill.state_dict())
        if best_state is not None:
            skill.load_state_dict(best_state)
        skill.eval()

    # -- meta-controller data ---------------------------------------------------------------
    @torch.no_grad()
    def _meta_targets(self, task: TaskSegments, ctx: TrainContext) -> tuple[torch.Tensor, torch.Tensor]:
        """Per frame of the task's dataset: skill id and subgoal embedding target (0 where unused)."""
        frames, skills, goals = meta_frames(task, self.cfg.subgoal_horizon)
        agentview = task.dataset.frames["agentview_rgb"]
        n_frames = len(agentview)
        skill_of = torch.zeros(n_frames, dtype=torch.long, device=ctx.device)
        target = torch.zeros(n_frames, ctx.policy.config.embed_dim, device=ctx.device)
        frames, skills, goals = frames.to(ctx.device), skills.to(ctx.device), goals.to(ctx.device)
        for k in skills.unique().tolist():
            chosen = skills == k
            images = agentview[goals[chosen]].float().div(255.0)
            self.skills[k].eval()
            embedding = torch.cat([self.skills[k].subgoal_embedding(x) for x in images.split(256)])
            skill_of[frames[chosen]] = k
            target[frames[chosen]] = embedding
        return skill_of, target

    def _prepare_meta(self, ctx: TrainContext) -> None:
        seq_len = ctx.policy.config.seq_len
        self.meta_sources = [*self.stage_tasks, *self.replayed()]
        self.meta_rows = [meta_window_rows(t, seq_len) for t in self.meta_sources]
        self.meta_targets = [self._meta_targets(t, ctx) for t in self.meta_sources]
        self.meta_bounds = torch.tensor([0] + [len(r) for r in self.meta_rows]).cumsum(0)
        self.meta.set_skills(len(self.skills))

    def _meta_batch(self, n: int) -> dict:
        total = int(self.meta_bounds[-1])
        flat = torch.randint(total, (n,), generator=self.generator)
        parts = []
        for k, task in enumerate(self.meta_sources):
            local = (
                flat[(flat >= self.meta_bounds[k]) & (flat < self.meta_bounds[k + 1])] - self.meta_bounds[k]
            )
            if len(local):
                rows = self.meta_rows[k][local]
                batch = gather(task, rows)
                skill_of, target = self.meta_targets[k]
                rows = rows.to(skill_of.device)
                batch["skill_id"], batch["subgoal_target"] = skill_of[rows], target[rows]
                parts.append(batch)
        return _cat(parts)

    # -- hooks ------------------------------------------------------------------------------
    def start_task(self, ctx: TrainContext) -> None:
        self._ensure_models(ctx)
        first_task = sum(len(t) for t in ctx.task_datasets[: ctx.stage])
        self.stage_tasks = self.discover(ctx.task_datasets[ctx.stage], first_task)
        used = sorted({s.skill for t in self.stage_tasks for demo in t.segments for s in demo})
        while len(self.skills) < self.library.n_skills:
            self._new_skill(ctx)
        sources = [*self.stage_tasks, *self.replayed()]
        for n, index in enumerate(used, 1):  # LOTUS's train_dataset_id: the skills the new task has data of
            self.train_skill(index, sources, ctx, f"skill {index} ({n} of {len(used)})")
        self.generator = torch.Generator().manual_seed(ctx.seed * 31 + ctx.stage)
        self._prepare_meta(ctx)
        self.optimizer = torch.optim.AdamW(self.meta.parameters(), lr=self.cfg.meta_lr, weight_decay=1e-4)

    def extend_batch(self, batch: dict, ctx: TrainContext) -> dict:
        return self._meta_batch(len(batch["actions"]))

    def after_train_mode(self, ctx: TrainContext) -> None:
        if self.meta is not None:
            self.meta.train()
            self.skills.eval()

    def loss_terms(self, batch: dict, output, ctx: TrainContext) -> dict[str, torch.Tensor]:
        return {f"lotus/{name}": value for name, value in self.meta.losses(batch).items()}

    def after_step(self, ctx: TrainContext) -> None:
        nn.utils.clip_grad_norm_(self.meta.parameters(), GRAD_CLIP)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)

    def acting_policy(self, policy: nn.Module, ctx: TrainContext) -> nn.Module:
        if self.policy is None:  # built by the first start_task or a loaded state, before any use
            raise RuntimeError("the hierarchical policy is asked for before the first stage built it")
        return self.policy

    def selected_state(self, ctx: TrainContext) -> dict[str, torch.Tensor]:
        return {} if self.meta is None else {f"meta.{k}": v for k, v in self.meta.state_dict().items()}

    def load_selected_state(self, state: dict[str, torch.Tensor], ctx: TrainContext) -> None:
        self.meta.load_state_dict({k.removeprefix("meta."): v for k, v in state.items()})

    def end_task(self, ctx: TrainContext) -> None:
        self.learnt += self.stage_tasks
        self.stage_tasks = []

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict:
        if self.meta is None:
            return {}
        segments = [[[[s.demo, s.start, s.end, s.skill] for s in d] for d in t.segments] for t in self.learnt]
        current = [
            [[[s.demo, s.start, s.end, s.skill] for s in d] for d in t.segments] for t in self.stage_tasks
        ]
        return {
            "library": [[e.footprint, e.skill, e.task] for e in self.library.entries],
            "learnt": segments,
            "stage_tasks": current,
            "skills": [dict(s.state_dict()) for s in self.skills],
            "meta": dict(self.meta.state_dict()),
            "optimizer": self.optimizer.state_dict() if self.optimizer is not None else None,
            "generator": self.generator.get_state() if self.stage_tasks else None,
        }

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        if not state:
            return
        from spread.skills.clustering import LibraryEntry

        self._ensure_models(ctx)
        self.library = SkillLibrary(
            [LibraryEntry(np.asarray(f), int(s), int(t)) for f, s, t in state["library"]]
        )
        datasets = [d for stage in ctx.task_datasets for d in stage]

        def tasks(saved, first):
            return [
                TaskSegments(datasets[first + i], [[Segment(*map(int, s)) for s in d] for d in t])
                for i, t in enumerate(saved)
            ]

        self.learnt = tasks(state["learnt"], 0)
        self.stage_tasks = tasks(state["stage_tasks"], len(self.learnt))
        while len(self.skills) < len(state["skills"]):
            self._new_skill(ctx)
        for skill, saved in zip(self.skills, state["skills"]):
            skill.load_state_dict(saved)
        self.meta.load_state_dict(state["meta"])
        if self.stage_tasks:
            self.generator = torch.Generator()
            self.generator.set_state(state["generator"])
            self._prepare_meta(ctx)
            self.optimizer = torch.optim.AdamW(self.meta.parameters(), lr=self.cfg.meta_lr, weight_decay=1e-4)
            if state["optimizer"] is not None:
                self.optimizer.load_state_dict(state["optimizer"])
