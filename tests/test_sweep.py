"""`spread sweep`: grid expansion, run-folder naming, skip/resume/failure bookkeeping, backends.

The run function is a fake that writes a small schema-correct results.json, so the grid logic
is tested in milliseconds; one test runs the real trainer with the smoke preset.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from spread import sweep
from spread.benchmarks import demo_cache_name
from spread.results import new_results
from spread.sweep import (
    REQUEST_FILE,
    RunSpec,
    SweepError,
    Variant,
    expand_grid,
    grid_from_settings,
    load_grid_file,
    overrides_tag,
    run_state,
    run_sweep,
)

K = 2


def fake_results(spec: RunSpec, status: str = "complete") -> dict:
    results = new_results(
        benchmark=spec.benchmark,
        algo=spec.algo,
        seed=spec.seed,
        preset=spec.preset,
        protocol={"name": "sequential", "n_pretrain": 0},
        model_selection="official",
        config={"algo": {"name": spec.algo}, "overrides": list(spec.overrides), "seed": spec.seed},
        tasks=[{"index": k, "name": f"t{k}", "language": f"task {k}"} for k in range(K)],
        task_order=list(range(K)),
        stages=[[k] for k in range(K)],
        versions={},
    )
    results.update(status=status, curves=[[0.0, 0.9], [0.2, 0.8]], drift={})
    results["success_matrix"][0][0] = 0.9
    if status == "complete":
        results["success_matrix"][1] = [0.5, 0.8]
        results["metrics"] = {"fwt": 0.6, "nbt": 0.2, "auc": 0.55 + 0.01 * spec.seed}
    return results


class FakeTrainer:
    """Records calls; fails on chosen runs; leaves chosen runs 'interrupted' (status running)."""

    def __init__(self, fail=(), interrupt=()):
        self.calls: list[tuple[str, bool]] = []
        self.fail, self.interrupt = set(fail), set(interrupt)

    def __call__(self, spec: RunSpec, out: Path, force: bool) -> dict:
        run_dir = spec.run_dir(out)
        self.calls.append((spec.name, force))
        if spec.name in self.fail:
            raise RuntimeError(f"boom in {spec.name}")
        status = "running" if spec.name in self.interrupt else "complete"
        results = fake_results(spec, status)
        (run_dir / "results.json").write_text(json.dumps(results))
        if status == "running":
            raise KeyboardInterruptLike("interrupted")
        return results


class KeyboardInterruptLike(RuntimeError):
    pass


def quiet(*_args, **_kwargs) -> None:
    pass


def grid(**kw) -> list[RunSpec]:
    settings = {"benchmarks": ["tabletop_object"], "algos": ["sequential", "er"], "seeds": [0, 1]}
    settings.update(kw)
    return grid_from_settings(settings)


def test_grid_expansion_order_merge_and_restriction() -> None:
    specs = expand_grid(
        ["tabletop_object", "tabletop_goal"],
        ["er", "spread"],
        [0, 1, 2],
        overrides=["train.n_epochs=5"],
        variants=[Variant(), Variant(("algo.rank=12",), algos=("spread",)), Variant(("train.n_epochs=7",))],
    )
    # 2 benchmarks x (2 algos x default + 1 algo x rank + 2 algos x epochs) x 3 seeds
    assert len(specs) == 2 * (2 + 1 + 2) * 3
    assert specs[0] == RunSpec("tabletop_object", "er", 0, "quick", ("train.n_epochs=5",))
    rank = [s for s in specs if "algo.rank=12" in s.overrides]
    assert {s.algo for s in rank} == {"spread"}
    assert rank[0].overrides == ("algo.rank=12", "train.n_epochs=5")  # common + variant, sorted by key
    epochs7 = [s for s in specs if "train.n_epochs=7" in s.overrides]
    assert all("train.n_epochs=5" not in s.overrides for s in epochs7)  # the variant's value wins
    assert len(set(specs)) == len(specs)


def test_duplicate_variants_collapse() -> None:
    specs = expand_grid(["tabletop_object"], ["er"], [0], variants=[Variant(), Variant(())])
    assert len(specs) == 1


def test_run_dir_layout_and_tags(tmp_path: Path) -> None:
    """<benchmark>/<method>/seed<k>; a variant's own overrides (not the grid's common ones) name
    a folder between, by their leaf keys; the full overrides stay in the request and the config."""
    specs = expand_grid(
        ["tabletop_goal"], ["spread"], [2], overrides=["train.n_epochs=5", "device.num_threads=1"],
        variants=[Variant(), Variant(("algo.rank=16", "train.n_epochs=5"))],
    )  # fmt: skip
    default, variant = specs
    assert default.run_dir(tmp_path) == tmp_path / "tabletop_goal" / "spread" / "seed2"
    assert variant.run_dir(tmp_path) == tmp_path / "tabletop_goal" / "spread" / "rank=16" / "seed2"
    assert variant.request()["overrides"] == ["algo.rank=16", "device.num_threads=1", "train.n_epochs=5"]
    assert (
        RunSpec("tabletop_goal", "er", 0, "quick").run_dir(tmp_path)
        == tmp_path / "tabletop_goal" / "er" / "seed0"
    )
    assert overrides_tag(["b=1", "a=2"]) == overrides_tag(["a=2", "b=1"]) == "a=2,b=1"
    odd = overrides_tag(["data.demo_dir=/x y"])
    assert "/" not in odd and " " not in odd and "~" in odd
    long_a = overrides_tag([f"k{i}=value{i}" for i in range(20)])
    long_b = overrides_tag([f"k{i}=value{i}" for i in range(21)])
    assert len(long_a) <= 80 and long_a != long_b


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"benchmarks": ["nope"]}, "unknown benchmark 'nope'"),
        ({"algos": ["magic"]}, "unknown method 'magic'"),
        ({"preset": "huge"}, "unknown preset 'huge'"),
        ({"seeds": [0, 0]}, "repeats a seed"),
        ({"seeds": 0}, r"count must be in \[1, 10000\]"),
        ({"seeds": ["a"]}, "not a non-negative integer"),
        ({"overrides": ["norank"]}, "not of the form key=value"),
        ({"overrides": ["=3"]}, "not a dotted config key"),
        ({"variants": [{"algoz": ["er"]}]}, "unknown key"),
        ({"variants": [{"algos": ["er"]}], "algos": ["sequential"]}, "grid is empty"),
    ],
)
def test_bad_grids_are_clear_errors(settings: dict, message: str) -> None:
    with pytest.raises(SweepError, match=message):
        grid(**settings)


def test_grid_files_json_and_yaml(tmp_path: Path) -> None:
    yaml_file = tmp_path / "grid.yaml"
    yaml_file.write_text(
        "benchmarks: [tabletop_object]\nalgos: [er, spread]\nseeds: 2\n"
        "variants:\n  - []\n  - {algos: [spread], overrides: [algo.rank=8]}\n"
    )
    specs = grid_from_settings(load_grid_file(yaml_file))
    assert len(specs) == 2 * 2 + 2
    json_file = tmp_path / "grid.json"
    json_file.write_text(json.dumps({"benchmarks": ["tabletop_goal"], "algos": ["er"], "seeds": [4]}))
    assert grid_from_settings(load_grid_file(json_file))[0].seed == 4
    bad = tmp_path / "bad.json"
    bad.write_text('{"benchmarks": [')
    with pytest.raises(SweepError, match="bad.json: not valid JSON"):
        load_grid_file(bad)
    unknown = tmp_path / "unknown.json"
    unknown.write_text('{"benchmark": ["tabletop_goal"]}')
    with pytest.raises(SweepError, match="unknown key.*'benchmark'"):
        load_grid_file(unknown)


def test_a_signal_that_stops_a_run_stops_the_sequential_sweep(tmp_path: Path) -> None:
    from spread.training.guards import TrainingInterrupted

    started = []

    def stopped(spec, out, force):
        started.append(spec)
        raise TrainingInterrupted("stopped by SIGTERM after epoch 1 of stage 0 (step 4)", 15)

    with pytest.raises(TrainingInterrupted, match="SIGTERM"):
        run_sweep(grid(), tmp_path, backend="sequential", run_fn=stopped, log=quiet, report=False)
    assert len(started) == 1  # the next run of the grid did not start


def test_sequential_sweep_skips_finished_and_reports(tmp_path: Path) -> None:
    specs = grid()
    trainer = FakeTrainer()
    first = run_sweep(specs, tmp_path, backend="sequential", run_fn=trainer, log=quiet)
    assert first.count("complete") == 4 and not first.failed
    assert (tmp_path / "report" / "report.md").is_file()
    for spec in specs:
        assert json.loads((spec.run_dir(tmp_path) / REQUEST_FILE).read_text()) == spec.request()
    again = run_sweep(specs, tmp_path, backend="sequential", run_fn=trainer, log=quiet, report=False)
    assert again.count("skipped") == 4 and len(trainer.calls) == 4  # nothing ran twice
    forced = run_sweep(specs[:1], tmp_path, backend="sequential", run_fn=trainer, force=True, log=quiet)
    assert forced.count("complete") == 1 and trainer.calls[-1] == (specs[0].name, True)


def test_failure_does_not_stop_others_and_interrupted_resumes(tmp_path: Path) -> None:
    specs = grid()
    broken, interrupted = specs[1].name, specs[2].name
    trainer = FakeTrainer(fail={broken}, interrupt={interrupted})
    lines: list[str] = []
    result = run_sweep(specs, tmp_path, backend="sequential", run_fn=trainer, log=lines.append, report=False)
    assert result.count("complete") == 2 and result.count("failed") == 2
    failed = {o.spec.name: o.error for o in result.failed}
    assert "boom" in failed[broken] and (specs[1].run_dir(tmp_path) / "sweep_error.txt").is_file()
    assert any("FAILED" in line and broken in line for line in lines)
    assert run_state(specs[2], tmp_path) == "resume"
    # the next sweep reruns only what is unfinished, with the same request (the trainer resumes)
    retry = FakeTrainer()
    result = run_sweep(specs, tmp_path, backend="sequential", run_fn=retry, log=quiet, report=False)
    assert sorted(name for name, _ in retry.calls) == sorted([broken, interrupted])
    assert result.count("skipped") == 2 and result.count("complete") == 2


def test_other_request_in_the_folder_is_a_conflict(tmp_path: Path) -> None:
    (spec,) = grid(algos=["er"], seeds=[0])
    run_sweep([spec], tmp_path, backend="sequential", run_fn=FakeTrainer(), log=quiet, report=False)
    other = RunSpec(spec.benchmark, spec.algo, spec.seed, "smoke", spec.overrides)
    assert run_state(other, tmp_path) == "conflict"
    result = run_sweep([other], tmp_path, backend="sequential", run_fn=FakeTrainer(), log=quiet, report=False)
    assert result.count("failed") == 1 and "--force" in result.failed[0].error


def test_cli_dry_run_and_errors(tmp_path: Path, capsys) -> None:
    from spread.cli import main

    args = ["sweep", "--benchmarks", "tabletop_object", "--algos", "er", "spread", "--seeds", "0", "1"]
    assert (
        main(args + ["--variant", "default", "--variant", "algo.rank=8", "--out", str(tmp_path), "--dry-run"])
        == 0
    )
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    # ER reads no rank: its copy of the rank variant is its default run, listed once
    assert len(lines) == 6 and all(line.startswith("new") for line in lines)
    assert any("algo.rank=8" in line and "seed1" in line for line in lines)
    assert not any("/er/" in line and "rank" in line for line in lines)
    assert main(["sweep", "--benchmarks", "nope", "--algos", "er", "--out", str(tmp_path)]) == 2
    assert "unknown benchmark" in capsys.readouterr().err


def test_unknown_backend_and_missing_ray(tmp_path: Path, monkeypatch) -> None:
    with pytest.raises(SweepError, match="unknown backend"):
        run_sweep(grid(), tmp_path, backend="slurm", run_fn=FakeTrainer(), log=quiet)
    monkeypatch.setattr(sweep, "ray_available", lambda: False)
    with pytest.raises(SweepError, match="needs Ray"):
        run_sweep(grid(), tmp_path, backend="ray", run_fn=FakeTrainer(), log=quiet)
    result = run_sweep(grid(), tmp_path, backend="auto", run_fn=FakeTrainer(), log=quiet, report=False)
    assert result.count("complete") == 4  # auto falls back to the sequential backend


@pytest.mark.slow  # starting a local Ray instance takes 10-50 s on a loaded 2-core machine
def test_ray_backend_runs_tasks_and_isolates_failures(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (pip install '.[ray]')")
    import sys

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import tests/
    specs = grid(algos=["er"])
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    try:
        trainer = FakeTrainer(fail={specs[1].name})
        result = run_sweep(specs, tmp_path, backend="ray", run_fn=trainer, log=quiet, cpus_per_run=1)
    finally:
        ray.shutdown()
    assert result.count("complete") == 1 and result.count("failed") == 1
    assert "boom" in result.failed[0].error
    assert json.loads((specs[0].run_dir(tmp_path) / "results.json").read_text())["status"] == "complete"


def test_real_trainer_smoke_run_then_skip(tmp_path: Path, monkeypatch) -> None:
    import torch

    monkeypatch.setenv("MUJOCO_GL", "egl")
    (spec,) = grid_from_settings(
        {"benchmarks": ["tabletop_object"], "algos": ["er"], "seeds": [0], "preset": "smoke"}
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # torch's one-thread-per-core default crawls on a busy 2-core machine
    try:
        result = run_sweep([spec], tmp_path, backend="sequential", log=quiet)
    finally:
        torch.set_num_threads(threads)
    assert result.count("complete") == 1, result.failed and result.failed[0].error
    results = json.loads((spec.run_dir(tmp_path) / "results.json").read_text())
    assert results["status"] == "complete" and results["preset"] == "smoke"
    assert results["config"]["data"]["demo_dir"] == str(
        (tmp_path / "demos" / demo_cache_name("tabletop_object", 32)).resolve()
    )
    assert (tmp_path / "report" / "table1.md").is_file()
    assert run_sweep([spec], tmp_path, backend="sequential", log=quiet, report=False).count("skipped") == 1


def test_demos_are_recorded_one_process_per_task_on_the_free_cores(tmp_path: Path, monkeypatch) -> None:
    import spread.data.demos

    calls = []
    monkeypatch.setattr(spread.data.demos, "record_demos", lambda *a, **kw: calls.append(kw))
    spec = RunSpec("tabletop_goal", "er", 0, "smoke", ("protocol.n_tasks=2",))
    monkeypatch.setattr(sweep, "usable_cores", lambda: 4)
    sweep.prepare_demos([spec], tmp_path, log=lambda message: None)
    assert calls[-1]["tasks"] == [0, 1] and calls[-1]["workers"] == 2
    monkeypatch.setattr(sweep, "usable_cores", lambda: 1)
    sweep.prepare_demos([spec], tmp_path, log=lambda message: None)
    assert calls[-1]["workers"] == 0  # one core: in this process, without spawning


def run_in_worker(spec: RunSpec, out: Path, force: bool) -> dict:
    """A run function for the processes backend (importable by name in a spawned worker): notes its
    process and torch threads in the results it writes; fails on seed 1."""
    import os
    import time

    import torch

    if spec.seed == 1:
        raise RuntimeError(f"boom in {spec.name}")
    time.sleep(1.0)  # long enough that the second worker takes the next run
    results = fake_results(spec)
    results["config"]["process"] = {"pid": os.getpid(), "threads": torch.get_num_threads()}
    (spec.run_dir(out) / "results.json").write_text(json.dumps(results))
    return results


def test_processes_backend_runs_each_in_a_one_thread_worker_and_isolates_failures(tmp_path: Path) -> None:
    import os

    specs = grid(algos=["er"], seeds=[0, 1, 2])
    lines = []
    result = run_sweep(
        specs, tmp_path, backend="processes", workers=2, run_fn=run_in_worker, log=lines.append, report=False
    )
    assert result.count("complete") == 2 and result.count("failed") == 1
    assert "boom in" in result.failed[0].error and "sweep: 2 processes of 1 torch thread each" in lines
    processes = [
        json.loads((spec.run_dir(tmp_path) / "results.json").read_text())["config"]["process"]
        for spec in specs
        if spec.seed != 1
    ]
    assert all(p["threads"] == 1 for p in processes) and os.getpid() not in {p["pid"] for p in processes}
    again = run_sweep(
        specs, tmp_path, backend="processes", workers=2, run_fn=run_in_worker, log=quiet, report=False
    )
    assert again.count("skipped") == 2 and again.count("failed") == 1  # finished runs are not redone
    with pytest.raises(SweepError, match="workers=-1"):
        run_sweep(specs, tmp_path, backend="processes", workers=-1, run_fn=run_in_worker, log=quiet)
