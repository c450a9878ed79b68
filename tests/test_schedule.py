"""The per-task lr schedule against its formula written out in float64, and across a resume."""

import math

import pytest
import torch

from spread.training.schedule import TaskSchedule


def reference_rate(step: int, epoch: int, n_epochs: int, lr: float, lr_min: float, warmup: int) -> float:
    cosine = lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * epoch / n_epochs))
    return cosine * min(1.0, (step + 1) / warmup) if warmup else cosine


def rates(schedule: TaskSchedule, optimizer, n_epochs: int, steps_per_epoch: int, start_epoch: int = 0):
    """The lr of every optimizer step from ``start_epoch`` on, stepping the schedule as the trainer does."""
    seen = []
    for _ in range(start_epoch, n_epochs):
        for _ in range(steps_per_epoch):
            seen.append(optimizer.param_groups[0]["lr"])
            schedule.after_optimizer_step()
        schedule.after_epoch()
    return seen


def new_optimizer():
    return torch.optim.AdamW([torch.nn.Parameter(torch.zeros(3))], lr=1.0)


@pytest.mark.parametrize("warmup", [0, 5, 11])  # none, within the first epoch, into the third
def test_rates_follow_the_formula(warmup):
    n_epochs, steps, lr, lr_min = 6, 4, 3e-3, 3e-4
    optimizer = new_optimizer()
    got = rates(TaskSchedule(optimizer, n_epochs, lr, lr_min, warmup), optimizer, n_epochs, steps)
    want = [reference_rate(k, k // steps, n_epochs, lr, lr_min, warmup) for k in range(n_epochs * steps)]
    assert got == pytest.approx(want, rel=1e-12, abs=0)
    if warmup:
        assert got[0] == pytest.approx(lr / warmup)


def test_without_warmup_it_is_torchs_cosine_annealing():
    n_epochs, lr, lr_min = 7, 1e-3, 1e-5
    ours, theirs = new_optimizer(), new_optimizer()
    schedule = TaskSchedule(ours, n_epochs, lr, lr_min)
    for group in theirs.param_groups:
        group["lr"] = lr
    torch_schedule = torch.optim.lr_scheduler.CosineAnnealingLR(theirs, T_max=n_epochs, eta_min=lr_min)
    for _ in range(n_epochs):
        assert ours.param_groups[0]["lr"] == pytest.approx(theirs.param_groups[0]["lr"], rel=1e-12)
        schedule.after_epoch()
        theirs.step()  # no gradient: changes nothing, but torch expects a step before its scheduler's
        torch_schedule.step()


def test_a_resumed_schedule_continues_the_uninterrupted_one():
    n_epochs, steps, warmup = 5, 3, 7
    optimizer = new_optimizer()
    straight = rates(TaskSchedule(optimizer, n_epochs, 1e-3, 1e-4, warmup), optimizer, n_epochs, steps)
    first = new_optimizer()
    schedule = TaskSchedule(first, n_epochs, 1e-3, 1e-4, warmup)
    head = rates(schedule, first, 2, steps)  # two epochs, then "killed": the warm-up is not over
    state = schedule.state_dict()
    second = new_optimizer()
    resumed = TaskSchedule(second, n_epochs, 1e-3, 1e-4, warmup)
    resumed.load_state_dict(state)
    assert head + rates(resumed, second, n_epochs, steps, start_epoch=2) == straight
