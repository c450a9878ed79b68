"""The embedded tabletop benchmark: three fast MuJoCo suites with scripted experts.

``get_benchmark("tabletop_object" | "tabletop_spatial" | "tabletop_goal")`` builds one. See
docs/tabletop.md for the robot, the tasks, the init-state splits and measured figures.
"""

from __future__ import annotations

import ctypes.util
import os

# MuJoCo picks its GL backend when it is first imported: choose a headless one before that.
if "MUJOCO_GL" not in os.environ:
    if ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"
if os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np  # noqa: E402

from spread.benchmarks.base import Benchmark, TaskSpec  # noqa: E402
from spread.benchmarks.tabletop.tasks import SUITES, TaskDef  # noqa: E402

# 2: joint/gripper states scaled to their limits; LIBERO-like small placement regions
# 3: the gripper integrates the sign of its command, as robosuite's Panda gripper does
VERSION = "3"
N_EVAL_INIT_STATES = 50
BASE_SEED = 20260314
# each (suite, task, split, index) gets its own seed sequence, so splits can never share a draw
SPLITS = {"eval": 0, "val": 1, "demo": 2}
SPLIT_SIZES = {"eval": N_EVAL_INIT_STATES, "val": N_EVAL_INIT_STATES}


class TabletopBenchmark(Benchmark):
    """Ten tasks of one suite. Picklable: it holds only names and cached arrays."""

    max_steps = 250  # 12.5 s at 20 Hz; the experts need 60-200 steps
    settle_steps = 0  # init states are already at rest: nothing to settle
    image_convention = "upright"
    version = VERSION

    def __init__(self, name: str):
        if name not in SUITES:
            raise ValueError(f"unknown tabletop suite {name!r}; choose from {', '.join(SUITES)}")
        self.name = name
        self._defs: list[TaskDef] = SUITES[name]()
        self.tasks = [TaskSpec(k, t.name, t.language) for k, t in enumerate(self._defs)]
        self._cache: dict[tuple[int, str], np.ndarray] = {}
        self._sampler_envs: dict = {}

    # ------------------------------------------------------------------ init states
    def _rng(self, k: int, split: str, i: int) -> np.random.Generator:
        suite_id = list(SUITES).index(self.name)
        return np.random.default_rng(
            np.random.SeedSequence(BASE_SEED, spawn_key=(suite_id, k, SPLITS[split], i))
        )

    def _sampler(self, k: int):
        from spread.benchmarks.tabletop.env import TabletopEnv

        if k not in self._sampler_envs:  # physics only: never renders
            self._sampler_envs[k] = TabletopEnv(self._defs[k], np.zeros((0, 1)), image_size=16)
        return self._sampler_envs[k]

    def _draw(self, k: int, split: str, i: int) -> np.ndarray:
        from spread.benchmarks.tabletop.predicates import sample_init_state

        return sample_init_state(self._sampler(k), self._defs[k], self._rng(k, split, i))

    def init_states(self, k: int, split: str = "eval") -> np.ndarray:
        """Fixed init states of task ``k``: ``"eval"`` (the 50 evaluation ones) or ``"val"``
        (50 more for honest model selection). Demonstrations use ``demo_init_state``."""
        self.task(k)
        if split not in SPLIT_SIZES:
            raise ValueError(
                f"unknown split {split!r}; init_states takes 'eval' or 'val' (demos: demo_init_state)"
            )
        if (k, split) not in self._cache:
            self._cache[(k, split)] = np.stack([self._draw(k, split, i) for i in range(SPLIT_SIZES[split])])
        return self._cache[(k, split)].copy()

    def demo_init_state(self, k: int, i: int) -> np.ndarray:
        """The i-th demonstration init state of task ``k`` (any i >= 0; disjoint from eval/val)."""
        self.task(k)
        if not isinstance(i, int | np.integer) or i < 0:
            raise ValueError(f"demo init-state index must be a non-negative integer; got {i!r}")
        return self._draw(k, "demo", int(i))

    # ------------------------------------------------------------------ envs and experts
    def video_env_kwargs(self, size: int) -> dict:
        return {"video_size": int(size)}

    def make_env(self, k: int, image_size: int = 128, **kwargs):
        from functools import partial

        from spread.benchmarks.tabletop.env import TabletopEnv

        self.task(k)
        kwargs.setdefault("max_steps", self.max_steps)
        return TabletopEnv(
            self._defs[k],
            self.init_states(k),
            image_size=image_size,
            demo_state_fn=partial(_demo_state, self.name, k),
            **kwargs,
        )

    def expert(self, k: int):
        from spread.benchmarks.tabletop.expert import ScriptedExpert

        self.task(k)
        return ScriptedExpert(self._defs[k])

    def task_def(self, k: int) -> TaskDef:
        self.task(k)
        return self._defs[k]

    def __getstate__(self):
        # sampler envs hold MuJoCo objects; they are cheap to rebuild
        return {"name": self.name, "_cache": self._cache}

    def __setstate__(self, state):
        self.__init__(state["name"])
        self._cache = state["_cache"]


_BENCH_CACHE: dict[str, TabletopBenchmark] = {}


def _demo_state(name: str, k: int, i: int) -> np.ndarray:
    """Module-level (picklable) demo-state function for envs in worker processes."""
    if name not in _BENCH_CACHE:
        _BENCH_CACHE[name] = TabletopBenchmark(name)
    return _BENCH_CACHE[name].demo_init_state(k, i)


def make_benchmark(name: str, **kwargs) -> TabletopBenchmark:
    if kwargs:
        raise TypeError(f"tabletop benchmarks take no options; got {sorted(kwargs)}")
    return TabletopBenchmark(name)


__all__ = ["N_EVAL_INIT_STATES", "VERSION", "TabletopBenchmark", "make_benchmark"]
