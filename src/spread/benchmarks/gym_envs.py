"""Every benchmark suite as a gymnasium id: ``gymnasium.make("spread/tabletop_goal-v0", task=3)``.

``import spread`` registers the ids (``spread.gym_registration``); this module is their entry
point. ``task`` is the task's index in the suite; other keyword arguments go to the suite's
``make_env`` (``image_size``; tabletop: ``max_steps``; LIBERO: ``fast_render``, ``cameras``, ...).
An env built so is the one ``bench.make_env(task)`` gives: the same observations, actions and
``reset(options={"init_state": i})``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from spread.benchmarks import BENCHMARK_NAMES, get_benchmark

NAMESPACE = "spread"
VERSION = 0
ENTRY_POINT = f"{__name__}:make_env"


def env_id(benchmark: str) -> str:
    """The gymnasium id of a benchmark suite, e.g. ``spread/tabletop_goal-v0``."""
    return f"{NAMESPACE}/{benchmark}-v{VERSION}"


def register_envs() -> None:
    """Register every suite's id (again: a no-op, so a second ``import spread`` never warns)."""
    for name in BENCHMARK_NAMES:
        if env_id(name) not in gym.registry:
            gym.register(id=env_id(name), entry_point=ENTRY_POINT, kwargs={"suite": name})


def make_env(suite: str, task: int = 0, image_size: int = 128, render_mode: str | None = None, **kwargs):
    """Task ``task`` of benchmark ``suite`` (the entry point of ``spread/<suite>-v0``)."""
    if isinstance(task, bool) or not isinstance(task, int | np.integer):
        raise TypeError(f"{env_id(suite)}: task must be a task index (an integer); got {task!r}")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"{env_id(suite)}: render_mode must be 'rgb_array' (or None); got {render_mode!r}")
    bench = get_benchmark(suite)
    bench.task(int(task))  # an index out of range: one line naming the suite's range
    env = bench.make_env(int(task), image_size=image_size, **kwargs)
    env.render_mode = "rgb_array"  # both kinds render pictures (their observations are pictures)
    return env


__all__ = ["ENTRY_POINT", "env_id", "make_env", "register_envs"]
