"""What stops a run cleanly: a NaN / inf on the device (``FiniteGuard``); a signal is
``spread.signals.StopRequest`` (recording demos uses it too, without torch)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from spread.signals import StoppedBySignal


class NonFiniteLossError(FloatingPointError):
    """A loss term or the gradient became NaN or inf; the message names the step, stage, task and term."""


class TrainingInterrupted(StoppedBySignal):
    """SIGINT or SIGTERM stopped the run at a step boundary, after a checkpoint the same command resumes."""


class StopAtStep(Exception):
    """Raised inside an epoch at a step boundary once a stop was requested; carries the epoch so far."""

    def __init__(self, partial: dict):
        self.partial = partial


class FiniteGuard:
    """Watches loss terms and the gradient norm for NaN / inf on the device, read back on request.

    ``watch`` adds a few device ops per step and reads nothing; ``raise_if_bad`` reads one flag
    and raises ``NonFiniteLossError`` naming the first bad step's term (or the gradient norm,
    with every term's value then).
    """

    def __init__(self, device: torch.device):
        self.device = device
        self.bad = torch.zeros((), dtype=torch.bool, device=device)
        self.step = torch.full((), -1, dtype=torch.long, device=device)
        self.values: torch.Tensor | None = None
        self.names: list[str] = []

    def watch(self, step: int, terms: dict[str, torch.Tensor], grad_norm: torch.Tensor) -> None:
        values = torch.stack([*(v.detach().float().reshape(()) for v in terms.values()), grad_norm.float()])
        if self.values is None or list(terms) != self.names:
            self.names, self.values = list(terms), torch.zeros_like(values)
        new = ~torch.isfinite(values).all() & ~self.bad
        self.values = torch.where(new, values, self.values)
        self.step = torch.where(new, torch.tensor(step, device=self.device), self.step)
        self.bad = self.bad | new

    def raise_if_bad(self, where: Callable[[int], str]) -> None:
        if not bool(self.bad):
            return
        values, step = self.values.tolist(), int(self.step)
        for name, value in zip(self.names, values):
            if not math.isfinite(value):
                raise NonFiniteLossError(f"loss term {name!r} is {value} {where(step)}")
        losses = ", ".join(f"{name} {value:.4g}" for name, value in zip(self.names, values))
        raise NonFiniteLossError(f"the gradient norm is {values[-1]} {where(step)}; loss terms {losses}")
