"""One optimizer step of the one training loop, for every method.

The behaviour-cloning term (unless a part trains a model of its own) plus the method's named
terms, backward, the whole gradient clipped, the method's gradient edits (PackNet's masks), AdamW,
the schedule, the method's parameter edits.
The trainer calls it for every batch (``Trainer.train_step`` adds its guard and audit); tests of
the parts call it on hand-made batches, so what they check is the step the trainer takes.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable

import torch

from spread.algos import Method, TrainContext
from spread.losses import trusted_inputs


def train_step(
    forward: Callable,
    method: Method,
    ctx: TrainContext,
    batch: dict,
    optimizer: torch.optim.Optimizer,
    *,
    schedule=None,
    grad_clip: float = 0.0,
    autocast=None,
    audit=None,
    first_of_stage: bool = False,
    before_update: Callable[[dict, torch.Tensor], None] | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One step on a policy-ready batch; the loss terms (detached) and their total.

    ``forward`` is the policy (or its compiled form); ``grad_clip`` 0 clips nothing (the norm is
    still taken). ``before_update(terms, grad_norm)`` sees the step before the optimizer does (the
    trainer's non-finite guard); ``audit`` measures the terms' gradients when it is due.
    Nothing here reads a value back from the device.
    """
    with autocast or contextlib.nullcontext(), trusted_inputs():
        output, terms = None, {}
        if method.trains_policy:  # else a part trains its own model (BUDS, LOTUS): no flat BC
            output = forward(batch)
            terms["bc"] = -output.dist.log_prob(batch["actions"]).mean()
        terms.update(method.loss_terms(batch, output, ctx))
    total = sum(terms.values())
    if audit is not None and audit.due(ctx.step, first_of_stage):
        audit.measure(terms, first_of_stage)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    # clip the whole gradient, then let parts edit it (LIBERO's PackNet clips, then masks)
    clip = grad_clip or math.inf
    total_norm = torch.nn.utils.clip_grad_norm_(ctx.policy.parameters(), clip)
    if audit is not None and audit.enabled:
        audit.clipping(total_norm, clip)
    if before_update is not None:
        before_update(terms, total_norm)
    method.after_backward(ctx)
    optimizer.step()
    if schedule is not None:
        schedule.after_optimizer_step()
    method.after_step(ctx)
    return {name: value.detach() for name, value in terms.items()}, total.detach()
