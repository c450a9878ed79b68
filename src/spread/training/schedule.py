"""The learning-rate schedule of one task: cosine annealing per epoch, with an optional linear warm-up.

Cosine annealing from ``lr`` to ``lr_min`` over the task's epochs, stepped once per epoch, is
LIBERO's schedule. The warm-up scales it by ``(k + 1) / warmup_steps`` for the task's first
``warmup_steps`` optimizer steps (k = 0, 1, ...): every task starts a fresh AdamW, whose first
updates move every weight by about the learning rate whatever the gradient's size, and on a
policy already trained on earlier tasks that first jolt can land it where the new task is never
learnt. The trainer leaves the first stage, whose policy is fresh, unwarmed unless asked
(``train.warmup_first_stage``): there the large first steps helped (docs/training.md, "How
quick was sized", item 12).

The rate is written in closed form from (epoch, step), so a resumed schedule is exactly the
uninterrupted one.
"""

from __future__ import annotations

import math

import torch


class TaskSchedule:
    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        n_epochs: int,
        lr: float,
        lr_min: float,
        warmup_steps: int = 0,
    ):
        self.optimizer = optimizer
        self.n_epochs, self.lr, self.lr_min, self.warmup_steps = n_epochs, lr, lr_min, warmup_steps
        self.epoch = 0  # epochs finished
        self.step_count = 0  # optimizer steps taken
        self._apply()

    def rate(self) -> float:
        """The learning rate of the next optimizer step."""
        progress = self.epoch / self.n_epochs
        cosine = self.lr_min + (self.lr - self.lr_min) * (1 + math.cos(math.pi * progress)) / 2
        if self.step_count < self.warmup_steps:
            return cosine * (self.step_count + 1) / self.warmup_steps
        return cosine

    def _apply(self) -> None:
        rate = self.rate()
        for group in self.optimizer.param_groups:
            group["lr"] = rate

    def after_optimizer_step(self) -> None:
        self.step_count += 1
        if self.step_count <= self.warmup_steps:
            self._apply()

    def after_epoch(self) -> None:
        self.epoch += 1
        self._apply()

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "step_count": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.step_count = int(state["epoch"]), int(state["step_count"])
        self._apply()


def is_eval_epoch(epoch: int, n_epochs: int, every: int) -> bool:
    """Evaluate every ``every`` epochs and always after the last one (every phase's end is a candidate)."""
    return epoch % every == 0 or epoch == n_epochs
