"""The gymnasium ids of the benchmark suites: registered by `import spread`, checked, and their errors."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import spread  # noqa: F401 - registers the ids
from spread.benchmarks import BENCHMARK_NAMES, get_benchmark
from spread.benchmarks.libero.install import LiberoSetupError, missing_extra_reason

SMALL = 16


def test_import_spread_registers_every_suite_and_leaves_gymnasium_unimported():
    # `spread --help` must not pay for gymnasium and numpy: the ids appear when gymnasium is imported
    code = (
        "import sys, spread\n"
        "assert 'gymnasium' not in sys.modules and 'numpy' not in sys.modules, 'imported too early'\n"
        "import gymnasium\n"
        "print(' '.join(i for i in gymnasium.registry if i.startswith('spread/')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    expected = [f"spread/{name}-v0" for name in BENCHMARK_NAMES]
    assert out.split() == expected
    assert all(env_id in gym.registry for env_id in expected)  # here gymnasium came first


def test_make_gives_the_suites_task_and_passes_the_env_checker():
    env = gym.make("spread/tabletop_goal-v0", task=3, image_size=SMALL)
    bench = get_benchmark("tabletop_goal")
    assert env.unwrapped.task.name == bench.task(3).name
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # the render check too: it makes a second env from env.spec
    # what it warns about: the unbounded end-effector position, and nothing else
    assert {"infinity" in str(w.message) for w in caught} <= {True}
    obs, info = env.reset(options={"init_state": 0})
    direct = bench.make_env(3, image_size=SMALL)
    expected, _ = direct.reset(options={"init_state": 0})
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
        expected, *_ = direct.step(np.zeros(7))
    assert all(np.array_equal(obs[key], expected[key]) for key in expected)
    assert set(info) == {"success"} and not (terminated or truncated)
    env.close()
    direct.close()


def test_a_bad_task_or_id_is_one_line():
    with pytest.raises(IndexError, match=r"^tabletop_object has 10 tasks \(0..9\); got 10$"):
        gym.make("spread/tabletop_object-v0", task=10)
    with pytest.raises(TypeError, match="task must be a task index"):
        gym.make("spread/tabletop_object-v0", task="3")
    with pytest.raises(gym.error.NameNotFound, match="tabletop_nope"):
        gym.make("spread/tabletop_nope-v0")


def test_a_libero_id_without_libero_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "libero", None)  # as if hf-libero were not installed
    with pytest.raises(LiberoSetupError, match="install the LIBERO extra") as error:
        gym.make("spread/libero_object-v0", task=0)
    assert "\n" not in str(error.value)


@pytest.mark.libero
@pytest.mark.skipif(missing_extra_reason() is not None, reason=str(missing_extra_reason()))
def test_a_libero_suite_through_the_same_id_scheme():
    # no cameras: building LIBERO's renderer costs seconds, and the ids pass options on as they are
    env = gym.make("spread/libero_object-v0", task=1, cameras=False)
    assert env.unwrapped.task_name == get_benchmark("libero_object").task(1).name
    obs, info = env.reset(options={"init_state": 0})
    obs, *_ = env.step(np.zeros(7, np.float32))
    assert obs["joint_states"].shape == (7,) and "agentview_rgb" not in obs
    env.close()
