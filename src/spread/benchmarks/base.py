"""The interface every benchmark implements (embedded tabletop and LIBERO alike).

Evaluation and data code see only this: a list of tasks with their language, an env factory,
and fixed evaluation init states. A benchmark object must be picklable so that sub-process
workers can build their own envs from it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

# Observation keys, as LIBERO's datasets name them.
OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states")
CAMERA_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
ACTION_DIM = 7


@dataclass(frozen=True)
class TaskSpec:
    index: int  # position in the benchmark's canonical order
    name: str  # identifier, e.g. "pick_the_ketchup_and_place_it_in_the_basket"
    language: str  # the instruction the policy is conditioned on


class Benchmark(ABC):
    """A suite of language-conditioned tasks.

    Subclasses set ``name``, ``tasks`` and implement the abstract methods.
    ``max_steps`` and ``settle_steps`` are the evaluation horizon and the number of no-op steps
    applied after a reset (LIBERO: 600 and 5).
    """

    name: str
    tasks: list[TaskSpec]
    max_steps: int = 600
    settle_steps: int = 0
    # how images are stored: "upright" (row 0 = top of the picture) or "flipped" (LIBERO's raw
    # render, row 0 = bottom). Datasets record it in their attributes.
    image_convention: str = "upright"
    # bumped when a change makes recorded demonstrations stale (observation units, layouts):
    # demo files record it and a mismatched file is never reused ("" = not versioned)
    version: str = ""

    @property
    def n_tasks(self) -> int:
        return len(self.tasks)

    def task(self, k: int) -> TaskSpec:
        if not 0 <= k < len(self.tasks):
            raise IndexError(f"{self.name} has {len(self.tasks)} tasks (0..{len(self.tasks) - 1}); got {k}")
        return self.tasks[k]

    @abstractmethod
    def make_env(self, k: int, image_size: int = 128, **kwargs):
        """A ``gymnasium.Env`` for task ``k``; ``reset(options={"init_state": i})`` pins the start."""

    @abstractmethod
    def init_states(self, k: int) -> np.ndarray:
        """The fixed evaluation initial states of task ``k``, shape (n_init, state_dim)."""

    def video_env_kwargs(self, size: int) -> dict:
        """``make_env`` arguments that add a ``video_rgb`` observation of ``size`` px for films; {}
        where the benchmark films what the policy sees."""
        return {}

    def task_orders(self) -> list[list[int]]:
        """Permutations of the task indices a study may use (LIBERO has 21); default: identity."""
        return [list(range(self.n_tasks))]
