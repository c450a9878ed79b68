"""Golden artifacts: fixed runs whose results must not change while the code is reshaped (issue 23).

Each case is a deterministic CPU run; its results.json, less what depends on the machine or the
clock (timings, versions, the demo folder), is compared with the file in tests/golden/: exactly,
but for floats, which must agree to REL_TOL (ABS_TOL near zero). On one machine a run repeats bit
for bit; across CPUs torch picks other kernels (AVX2 against AVX-512) whose sums round otherwise
(seen on a second machine in drift and loss values, success rates the same; a longer run drifts
further, so the files are re-recorded where CI runs, from the code before any change).
A change of behaviour made on purpose rewrites them, said so in its commit:

    SPREAD_RECORD_GOLDEN=1 .venv/bin/python -m pytest tests/test_golden.py
"""

import json
import math
import os
from pathlib import Path

import pytest
import torch

from spread.algos import method_names
from spread.training import run_training

torch.set_num_threads(1)
GOLDEN = Path(__file__).parent / "golden"
DETERMINISTIC = ["train.deterministic=true", "device.device=cpu", "device.num_threads=1"]
# `quick`'s model, data and distillation over two short stages, so the teacher and replay act
QUICK_SHORT = [
    "protocol.n_tasks=2", "train.n_epochs=2", "train.first_stage_epochs=2", "train.max_steps_per_epoch=6",
    "train.warmup_steps=3", "eval.n_episodes=2", "eval.n_envs=0", "eval.heldout_episodes=1",
    "eval.max_steps=30", "eval.every=1", "data.n_demos=4",
]  # fmt: skip
REL_TOL = 1e-3
ABS_TOL = 1e-6  # a near-zero distillation term (a difference of near-equal projections) keeps no digits


def differing_keys(golden: dict, got: dict) -> list[str]:
    """Top-level keys (the config aside) whose values differ, floats beyond REL_TOL."""
    return sorted(k for k in set(golden) | set(got) if k != "config" and not same(golden.get(k), got.get(k)))


def same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (a, b))
        return numbers and math.isclose(a, b, rel_tol=REL_TOL, abs_tol=ABS_TOL)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


CASES = {f"smoke_{algo}": (algo, "smoke", []) for algo in method_names()}
CASES["quick_spread"] = ("spread", "quick", QUICK_SHORT)


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


def comparable(results: dict) -> dict:
    """What must not change: everything but the clock, the versions and where the demos were."""
    out = {k: v for k, v in results.items() if k not in ("timings", "versions")}
    out["config"] = {**out["config"], "data": {**out["config"]["data"], "demo_dir": None}}
    return json.loads(json.dumps(out))  # tuples -> lists, as read back from the file


@pytest.mark.parametrize("case", sorted(CASES))
def test_results_equal_the_golden_artifact(case, demo_dir, tmp_path):
    algo, preset, overrides = CASES[case]
    results = run_training(
        "tabletop_object", algo, 0, tmp_path / case, preset,
        [f"data.demo_dir={demo_dir / preset}", *DETERMINISTIC, *overrides],
    )  # fmt: skip
    path = GOLDEN / f"{case}.json"
    if os.environ.get("SPREAD_RECORD_GOLDEN") == "1":
        GOLDEN.mkdir(exist_ok=True)
        path.write_text(json.dumps(comparable(results), indent=1, sort_keys=True) + "\n")
        pytest.skip(f"recorded {path.name}")
    assert path.is_file(), f"no golden artifact {path}; record it with SPREAD_RECORD_GOLDEN=1"
    golden = json.loads(path.read_text())
    got = comparable(results)
    differing = differing_keys(golden, got)
    assert not differing, f"{case}: results differ from the golden artifact in {differing}"
    # a key added to the config since is fine (its default is what ran before); a changed one is not
    changed = [
        f"{section}.{key}" if isinstance(values, dict) else section
        for section, values in golden["config"].items()
        for key in (values if isinstance(values, dict) else [None])
        if (got["config"][section].get(key) if key else got["config"].get(section))
        != (values[key] if key else values)
    ]
    assert not changed, f"{case}: config values differ from the golden artifact: {changed}"
