"""The parts methods are built from: replay, a frozen teacher, distillation terms, EWC, PackNet.

Their settings' choices and ranges are declared in spread/algos/settings.py (the ``Literal``
types below come from there) and checked by ``config.validate`` before a run; a constructor checks
a choice against the same ``Literal`` (``check_choice``), for a part a user builds by hand.
"""

from __future__ import annotations

import copy
import typing

import torch
from torch import nn

from spread.algos.base import Part, TrainContext
from spread.algos.settings import (
    DistillKind,
    DistillOn,
    FeatureReduction,
    MemorySelection,
    PolicyReduction,
    TeacherMode,
    check_choice,
)
from spread.data.replay import ReplayMemory
from spread.losses import (
    feature_l2_distillation,
    latents_to_matrix,
    modality_subspace_losses,
    policy_distillation,
)
from spread.models.gmm import slice_gmm
from spread.models.policy import PolicyOutput

# loss-term name -> the policy latents (MODALITIES) it distils, as the paper groups them
FEATURE_GROUPS = {
    "distill/image": ("agentview", "eye_in_hand"),
    "distill/text": ("language",),
    "distill/extra": ("joint", "gripper"),
}


class Replay(Part):
    """ER memory: remember windows of every finished task, concatenate a replay batch to each batch."""

    plain_first_stage = True  # the memory is empty until the first task ends

    def __init__(self, n_memories: int, selection: MemorySelection, batch_size: int):
        self.settings = (n_memories, selection, batch_size)
        self.memory: ReplayMemory | None = None

    def _ensure_memory(self, ctx: TrainContext) -> ReplayMemory:
        if self.memory is None:  # seeded from the run's seed, known only once the loop starts
            self.memory = ReplayMemory(*self.settings, seed=ctx.seed)
        return self.memory

    def start_task(self, ctx: TrainContext) -> None:
        self._ensure_memory(ctx)

    def extend_batch(self, batch: dict, ctx: TrainContext) -> dict:
        memory = self._ensure_memory(ctx)
        ctx.replay_start = len(batch["actions"]) if len(memory) else None
        return memory.mix(batch)

    def end_task(self, ctx: TrainContext) -> None:
        memory = self._ensure_memory(ctx)
        for dataset in ctx.task_datasets[ctx.stage]:
            memory.add_task(dataset, task_position=len(memory.indices))

    def state_dict(self) -> dict:
        return {} if self.memory is None else self.memory.state_dict()

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        self.memory = None
        if state:
            remembered = [d for stage in ctx.task_datasets for d in stage][: len(state["indices"])]
            self._ensure_memory(ctx).load_state_dict(state, remembered)


TEACHER_MODES: tuple[str, ...] = typing.get_args(TeacherMode)


def set_teacher_mode(model: nn.Module, mode: TeacherMode) -> nn.Module:
    """Put a frozen teacher in ``mode``: "eval", or "train_stats" (BatchNorm on batch statistics).

    "train_stats" normalises each batch by its own statistics, as the train-mode student does, so
    the two see the same features at identical weights; its running statistics stay as they were
    (momentum 0) and dropout stays off.
    """
    if mode not in TEACHER_MODES:
        raise ValueError(f"unknown teacher mode {mode!r}; choose from {', '.join(TEACHER_MODES)}")
    model.eval()
    if mode == "train_stats":
        for module in model.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.momentum = 0.0
                module.train()
    return model


class Teacher(Part):
    """A frozen copy of the policy as it was at the end of the previous stage (pi^{k-1}).

    ``distill_on`` picks the windows the distillation terms compare teacher and student on: the
    whole step's batch, or only its replayed windows (which the replay part marks in
    ``ctx.replay_start``).
    """

    plain_first_stage = True  # there is no teacher before the first task ends

    def __init__(self, mode: TeacherMode = "eval", distill_on: DistillOn = "batch"):
        check_choice("teacher mode", mode, TeacherMode)
        check_choice("distill_on", distill_on, DistillOn)
        self.mode, self.distill_on = mode, distill_on
        self.model: nn.Module | None = None
        self._cache_step: int | None = None
        self._cache = None

    def _freeze(self, model: nn.Module) -> nn.Module:
        for p in model.parameters():
            p.requires_grad_(False)
        return set_teacher_mode(model, self.mode)

    def end_task(self, ctx: TrainContext) -> None:
        # runs last among the parts' end_task hooks (methods list it last), on the final policy
        self.model = self._freeze(copy.deepcopy(ctx.policy))
        self._cache_step = None

    def _start(self, ctx: TrainContext) -> int:
        if self.distill_on == "batch":
            return 0
        if ctx.replay_start is None:
            raise RuntimeError("distill_on=replay, but this step's batch has no replayed windows")
        return ctx.replay_start

    def outputs(
        self, batch: dict, output: PolicyOutput, ctx: TrainContext
    ) -> tuple[PolicyOutput, PolicyOutput]:
        """(teacher, student) outputs on the distilled windows; the teacher's computed once per step."""
        start = self._start(ctx)
        if self._cache_step != ctx.step:
            with torch.no_grad():
                self._cache = self.model(batch if start == 0 else {k: v[start:] for k, v in batch.items()})
            self._cache_step = ctx.step
        if start:
            output = PolicyOutput(
                slice_gmm(output.dist, slice(start, None)),
                {name: latent[start:] for name, latent in output.latents.items()},
            )
        return self._cache, output

    def state_dict(self) -> dict:
        return {} if self.model is None else {"model": dict(self.model.state_dict())}

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        if "model" in state:
            self.model = copy.deepcopy(ctx.policy)
            self.model.load_state_dict(state["model"])
            self._freeze(self.model)
        else:
            self.model = None
        self._cache_step = None


class FeatureDistillation(Part):
    """``distill/image``, ``distill/text``, ``distill/extra``: subspace (SPREAD Eq. 2) or raw L2 (M2Distill).

    A group whose weight is 0 is not computed at all, so an all-zero configuration is exactly the
    method without it (same gradients, same random numbers).
    """

    plain_first_stage = True  # a no-op without a teacher

    def __init__(
        self,
        teacher: Teacher,
        kind: DistillKind,
        rank: int,
        weights: dict[str, float],
        reduction: FeatureReduction = "sum",
    ):
        check_choice("distillation kind", kind, DistillKind)
        check_choice("feature reduction", reduction, FeatureReduction)
        unknown = set(weights) - set(FEATURE_GROUPS)
        if unknown:
            raise ValueError(
                f"unknown feature groups {sorted(unknown)}; choose from {sorted(FEATURE_GROUPS)}"
            )
        self.teacher, self.kind, self.rank, self.weights = teacher, kind, rank, weights
        self.reduction = reduction

    def _distances(self, teacher: dict, student: dict, modalities: list[str]) -> dict[str, torch.Tensor]:
        if self.kind == "l2":
            return {
                m: feature_l2_distillation(
                    latents_to_matrix(teacher[m].float()),
                    latents_to_matrix(student[m].float()),
                    reduction=self.reduction,
                )
                for m in modalities
            }
        n, length, dim = student[modalities[0]].shape
        # A batch can hold fewer samples (N*L) than the rank (a short last batch, a tiny preset):
        # the top-r subspace of a D x M matrix has at most M directions, so r is capped at M there.
        rank = min(self.rank or dim, dim, n * length)
        return modality_subspace_losses(
            {m: teacher[m].float() for m in modalities},
            {m: student[m].float() for m in modalities},
            rank,
            reduction=self.reduction,
        )

    def loss_terms(self, batch: dict, output, ctx: TrainContext) -> dict[str, torch.Tensor]:
        if self.teacher.model is None or not any(self.weights.values()):
            return {}
        teacher, student = self.teacher.outputs(batch, output, ctx)
        active = {name: weight for name, weight in self.weights.items() if weight}
        modalities = [m for name in active for m in FEATURE_GROUPS[name]]
        # one batched eigendecomposition for every distilled modality (they share (N, L, D))
        distances = self._distances(teacher.latents, student.latents, modalities)
        return {
            name: weight * sum(distances[m] for m in FEATURE_GROUPS[name]) for name, weight in active.items()
        }


class PolicyDistillation(Part):
    """``distill/policy``: Monte Carlo KL(pi^{k-1} || pi^k) on the top fraction of teacher samples."""

    plain_first_stage = True  # a no-op without a teacher

    def __init__(
        self,
        teacher: Teacher,
        weight: float,
        num_samples: int,
        top_fraction: float,
        reduction: PolicyReduction = "mean",
    ):
        self.teacher, self.weight = teacher, weight
        self.num_samples, self.top_fraction, self.reduction = num_samples, top_fraction, reduction

    def loss_terms(self, batch: dict, output, ctx: TrainContext) -> dict[str, torch.Tensor]:
        if self.teacher.model is None or not self.weight:
            return {}
        teacher, student = self.teacher.outputs(batch, output, ctx)
        kl = policy_distillation(
            teacher.dist, student.dist, self.num_samples, self.top_fraction, reduction=self.reduction
        )
        return {"distill/policy": self.weight * kl}


def _flat_params(policy: nn.Module) -> torch.Tensor:
    return torch.cat([p.reshape(-1) for p in policy.parameters()])


class OnlineEWC(Part):
    """``ewc``: lambda * sum F (theta - theta*)^2 with LIBERO's online Fisher F <- gamma F + F_new.

    F_new is the mean over one pass of the stage's batches of the squared gradient of the batch's
    mean log-likelihood (LIBERO's ``ewc.py``); theta* is the parameter vector at the stage's end.

    The pass runs in training mode, as LIBERO's, but unlike LIBERO it then restores the policy's
    buffers: the pass would otherwise replace the BatchNorm running statistics of the selected
    policy, and the success matrix would score a policy no evaluation selected (measured: a
    selected 0.75 re-scored 0.00 after LIBERO's pass; docs/report.md, grid 6).
    """

    plain_first_stage = True  # no anchor before the first task ends

    def __init__(self, ewc_lambda: float, gamma: float):
        self.ewc_lambda, self.gamma = ewc_lambda, gamma
        self.fisher: torch.Tensor | None = None
        self.anchor: torch.Tensor | None = None

    def loss_terms(self, batch: dict, output, ctx: TrainContext) -> dict[str, torch.Tensor]:
        if self.anchor is None:
            return {}
        penalty = (self.fisher * (_flat_params(ctx.policy) - self.anchor).square()).sum()
        return {"ewc": self.ewc_lambda * penalty}

    def end_task(self, ctx: TrainContext) -> None:
        policy = ctx.policy
        buffers = {name: buffer.clone() for name, buffer in policy.named_buffers()}
        policy.train()
        fisher = torch.zeros_like(_flat_params(policy))
        n_batches = 0
        for batch in ctx.stage_batches():
            policy.zero_grad(set_to_none=True)
            log_likelihood = policy(batch).dist.log_prob(batch["actions"]).mean()
            log_likelihood.backward()
            grads = [
                torch.zeros_like(p).reshape(-1) if p.grad is None else p.grad.reshape(-1)
                for p in policy.parameters()
            ]
            fisher += torch.cat(grads).square()
            n_batches += 1
        policy.zero_grad(set_to_none=True)
        with torch.no_grad():
            for name, buffer in policy.named_buffers():
                buffer.copy_(buffers[name])
        fisher /= max(n_batches, 1)
        self.fisher = fisher if self.fisher is None else self.gamma * self.fisher + fisher
        self.anchor = _flat_params(policy).detach().clone()

    def state_dict(self) -> dict:
        return {} if self.anchor is None else {"fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        self.fisher = state.get("fisher")
        self.anchor = state.get("anchor")
        if self.fisher is not None:
            self.fisher, self.anchor = self.fisher.to(ctx.device), self.anchor.to(ctx.device)


def _is_norm(module: nn.Module) -> bool:
    return isinstance(module, nn.modules.batchnorm._BatchNorm | nn.LayerNorm | nn.GroupNorm)


class PackNet(Part):
    """PackNet as LIBERO runs it: per-weight task ownership masks over every Conv2d / Linear.

    Mask value 0 = free (pruned), s + 1 = owned by stage s. At a stage's start the free weights
    become the stage's; only they receive gradients; biases and norm layers are never trained
    (LIBERO). At its end the smallest ``prune_fraction`` of the stage's weights are freed (set to
    0) and the rest finetuned for ``post_prune_epochs``. A task of stage s is evaluated with every
    weight of later stages (and every free weight) zeroed.

    Unlike LIBERO, frozen values are restored after every optimizer step: AdamW's weight decay
    and momentum would otherwise move weights whose gradient is zero.
    """

    def __init__(self, prune_fraction: float, post_prune_epochs: int):
        self.prune_fraction, self.post_prune_epochs = prune_fraction, post_prune_epochs
        self.masks: dict[str, torch.Tensor] = {}
        self._frozen: dict[str, torch.Tensor] = {}
        self._pruning = False

    @staticmethod
    def _masked_modules(policy: nn.Module):
        return [(name, m) for name, m in policy.named_modules() if isinstance(m, nn.Conv2d | nn.Linear)]

    @staticmethod
    def _fixed_params(policy: nn.Module):
        """Parameters PackNet never trains: biases of masked layers and norm-layer parameters."""
        out = []
        for name, module in policy.named_modules():
            if isinstance(module, nn.Conv2d | nn.Linear) and module.bias is not None:
                out.append((f"{name}.bias", module.bias))
            elif _is_norm(module):
                out += [(f"{name}.{p_name}", p) for p_name, p in module.named_parameters(recurse=False)]
        return out

    def _freeze_norms(self, policy: nn.Module) -> None:
        for module in policy.modules():
            if _is_norm(module):
                module.eval()

    def _snapshot(self, ctx: TrainContext) -> None:
        self._frozen = {f"{n}.weight": m.weight.detach().clone() for n, m in self._masked_modules(ctx.policy)}
        self._frozen.update({n: p.detach().clone() for n, p in self._fixed_params(ctx.policy)})

    def start_task(self, ctx: TrainContext) -> None:
        owner = ctx.stage + 1
        for name, module in self._masked_modules(ctx.policy):
            mask = self.masks.get(name)
            if mask is None:
                mask = torch.zeros_like(module.weight, dtype=torch.int16)
            mask = mask.to(module.weight.device)
            mask[mask == 0] = owner
            self.masks[name] = mask
        self._freeze_norms(ctx.policy)
        self._snapshot(ctx)

    def after_train_mode(self, ctx: TrainContext) -> None:
        # BatchNorm must not update its running statistics (LIBERO puts norm layers in eval mode
        # in observe()), and the loop puts the whole policy in train mode every epoch
        self._freeze_norms(ctx.policy)

    def after_backward(self, ctx: TrainContext) -> None:
        owner = ctx.stage + 1
        for name, module in self._masked_modules(ctx.policy):
            if module.weight.grad is not None:  # masked_fill_, not mask indexing: no device read
                module.weight.grad.masked_fill_(self.masks[name] != owner, 0)
        for _, param in self._fixed_params(ctx.policy):
            if param.grad is not None:
                param.grad.zero_()

    @torch.no_grad()
    def after_step(self, ctx: TrainContext) -> None:
        owner = ctx.stage + 1
        for name, module in self._masked_modules(ctx.policy):
            keep = self.masks[name] != owner
            module.weight.copy_(torch.where(keep, self._frozen[f"{name}.weight"], module.weight))
        for name, param in self._fixed_params(ctx.policy):
            param.copy_(self._frozen[name])

    @torch.no_grad()
    def prune(self, ctx: TrainContext) -> None:
        owner = ctx.stage + 1
        for name, module in self._masked_modules(ctx.policy):
            mask, weight = self.masks[name], module.weight
            owned = mask == owner
            n_owned = int(owned.sum())
            cutoff_rank = round(self.prune_fraction * n_owned)
            if cutoff_rank < 1:
                continue
            cutoff = weight[owned].abs().flatten().cpu().kthvalue(cutoff_rank).values.to(weight.device)
            remove = owned & (weight.abs() <= cutoff)
            mask[remove] = 0
            weight[remove] = 0.0

    def end_task(self, ctx: TrainContext) -> None:
        self.prune(ctx)
        self._snapshot(ctx)  # pruned weights are now frozen at 0

    def post_task_epochs(self, ctx: TrainContext) -> int:
        return self.post_prune_epochs  # the finetuning, with the masks of this stage

    def eval_policy(self, policy: nn.Module, stage: int, ctx: TrainContext) -> nn.Module:
        if not self.masks or not self._has_later(stage):
            return policy  # free weights are already 0; nothing of a later stage to hide
        masked = copy.deepcopy(policy)
        with torch.no_grad():
            for name, module in self._masked_modules(masked):
                mask = self.masks[name]
                module.weight[(mask == 0) | (mask > stage + 1)] = 0.0
        return masked

    def _has_later(self, stage: int) -> bool:
        return any(bool((m > stage + 1).any()) for m in self.masks.values())

    def state_dict(self) -> dict:
        return {"masks": dict(self.masks), "frozen": dict(self._frozen)}

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        self.masks = {k: v.to(ctx.device) for k, v in state.get("masks", {}).items()}
        self._frozen = {k: v.to(ctx.device) for k, v in state.get("frozen", {}).items()}
