"""The real LIBERO suites behind the project's ``Benchmark`` interface.

``get_benchmark("libero_object" | "libero_goal" | "libero_spatial" | "libero_10" | "libero_90")``.
The LIBERO extra is imported lazily (on the first env or init-state request), so this module
imports without it. See docs/libero.md.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from spread.benchmarks.base import Benchmark, TaskSpec
from spread.benchmarks.libero.install import SUITES, LiberoSetupError, ensure_libero, libero_package_dir

MAX_STEPS = 600  # LIBERO's cfg.eval.max_steps
SETTLE_STEPS = 5  # zero actions after set_init_state in libero/lifelong/metric.py


def _suite_task_names(suite: str) -> list[str]:
    """The suite's tasks in LIBERO's canonical order (task order 0), read without importing torch."""
    from libero.libero.benchmark.libero_suite_task_map import libero_task_map

    return list(libero_task_map[suite])


def _language(task_name: str) -> str:
    """LIBERO's grab_language_from_filename: LIBERO-90/10 names carry a SCENE prefix."""
    if task_name[0].isupper():
        start = task_name.find("SCENE") + (8 if "SCENE10" in task_name else 7)
        return " ".join(task_name[start:].split("_"))
    return " ".join(task_name.split("_"))


# the version recorded demonstrations carry ("" until December 2026); bumped when they go stale:
# 1: demonstration starts have the official init states' arm noise (they had none)
# 2: the scripted experts' commands carry hand jitter (experts.HAND_JITTER)
VERSION = "2"


class LiberoBenchmark(Benchmark):
    """A LIBERO suite. Picklable: holds names and paths only; envs are built on demand."""

    max_steps = MAX_STEPS
    settle_steps = SETTLE_STEPS
    image_convention = "flipped"  # as LIBERO renders and as its official datasets store images
    version = VERSION

    def __init__(self, name: str):
        if name not in SUITES:
            raise ValueError(f"unknown LIBERO suite {name!r}; choose from {', '.join(SUITES)}")
        self.name = name
        ensure_libero((name,))
        self.tasks = [
            TaskSpec(index, task_name, _language(task_name))
            for index, task_name in enumerate(_suite_task_names(name))
        ]

    def __setstate__(self, state):
        self.__dict__.update(state)
        ensure_libero((self.name,))  # a fresh worker process must set LIBERO up before any env

    # ------------------------------------------------------------------ files
    @cached_property
    def _package_dir(self) -> Path:
        return libero_package_dir()

    def bddl_file(self, k: int) -> Path:
        return self._package_dir / "bddl_files" / self.name / f"{self.task(k).name}.bddl"

    def init_states_file(self, k: int) -> Path:
        return self._package_dir / "init_files" / self.name / f"{self.task(k).name}.pruned_init"

    def init_states(self, k: int) -> np.ndarray:
        """The official 50 evaluation init states of task ``k`` (float64, (50, state_dim))."""
        import torch

        path = self.init_states_file(k)
        if not path.is_file():
            raise LiberoSetupError(f"official init states of {self.name} task {k} missing: {path}")
        # the files are pickled numpy arrays: weights_only loading (torch >= 2.6 default) rejects them
        states = np.asarray(torch.load(path, weights_only=False), dtype=np.float64)
        if states.ndim != 2 or not np.all(np.isfinite(states)):
            raise LiberoSetupError(f"{path}: expected finite (n_init, state_dim) states; got {states.shape}")
        return states

    def task_orders(self) -> list[list[int]]:
        """LIBERO's 21 task orders for its 10-task suites (LIBERO-90 has only the canonical one)."""
        from libero.libero.benchmark import task_orders

        if self.n_tasks != len(task_orders[0]):
            return [list(range(self.n_tasks))]
        return [list(order) for order in task_orders]

    # ------------------------------------------------------------------ envs
    def make_env(
        self,
        k: int,
        image_size: int = 128,
        fast_reset: bool = True,
        fast_render: bool = False,
        cameras: bool = True,
        **kwargs,
    ):
        """A ``LiberoEnv`` for task ``k``; ``fast_render=True`` makes ``env.official`` False."""
        from spread.benchmarks.libero.env import LiberoEnv

        if kwargs:
            raise TypeError(f"unknown make_env arguments for LIBERO: {sorted(kwargs)}")
        task = self.task(k)
        return LiberoEnv(
            str(self.bddl_file(k)),
            self.init_states(k),
            image_size=image_size,
            max_steps=self.max_steps,
            settle_steps=self.settle_steps,
            fast_reset=fast_reset,
            fast_render=fast_render,
            cameras=cameras,
            task_name=task.name,
            language=task.language,
        )

    def demo_init_states(self, k: int, n: int, start: int = 0) -> np.ndarray:
        """Demonstration starts ``start .. start + n - 1`` of task ``k``: the states
        ``env.reset(options={"init_state": i, "split": "demo"})`` uses (fresh placements from
        LIBERO's own sampler, never an official evaluation state)."""
        env = self.make_env(k, cameras=False)
        try:
            return np.stack([env._demo_state(start + i) for i in range(n)])
        finally:
            env.close()

    def expert(self, k: int):
        """A scripted expert for task ``k`` (see ``spread.benchmarks.libero.experts``)."""
        from spread.benchmarks.libero.experts import make_expert

        return make_expert(self.bddl_file(k))


def make_benchmark(name: str, **kwargs) -> LiberoBenchmark:
    if kwargs:
        raise TypeError(f"unknown arguments for LIBERO benchmark {name!r}: {sorted(kwargs)}")
    return LiberoBenchmark(name)


__all__ = ["LiberoBenchmark", "LiberoSetupError", "make_benchmark", "MAX_STEPS", "SETTLE_STEPS", "VERSION"]
