"""`spread quickstart` end to end with the smoke preset: demos, three methods, the report; then reuse."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from spread.benchmarks import demo_cache_name
from spread.cli import main
from spread.commands.quickstart import DEMO_ALGOS, DEMO_BENCHMARK
from spread.report.aggregate import method_name

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(autouse=True)
def _headless(monkeypatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))


def test_demo_smoke_runs_every_stage_then_reuses_everything(tmp_path: Path, capsys, monkeypatch) -> None:
    import spread.machine
    from spread.machine import usable_cores

    monkeypatch.setattr(spread.machine, "busy_cores", lambda: 0.0)  # all cores free: runs go to processes
    out, data = tmp_path / "demo", tmp_path / "data"
    assert main(["quickstart", "--preset", "smoke", "--out", str(out), "--data", str(data)]) == 0
    printed = capsys.readouterr().out
    if usable_cores() > 1:
        assert f"{min(usable_cores(), 3)} processes of 1 torch thread each" in printed
    assert "Table I" in printed and "preset smoke" in printed
    lines = printed.splitlines()
    shared = []
    for algo in DEMO_ALGOS:
        assert any(line.startswith(f"{method_name(algo)} ") for line in lines)  # the plain-text table
        results = out / "runs" / DEMO_BENCHMARK / algo / "seed0" / "results.json"
        results = json.loads(results.read_text())
        assert results["status"] == "complete"
        shared.append(results.get("first_stage_shared", False))
    # one run trains the first stage (the first, or in parallel processes whichever takes its key
    # first); the others load it (spread/training/first_stage.py)
    assert sorted(shared) == [False, True, True]
    demo_files = sorted((data / demo_cache_name(DEMO_BENCHMARK, 32)).glob("*.hdf5"))
    assert len(demo_files) == 2  # the smoke preset learns 2 tasks
    assert (out / "report" / "report.md").is_file()
    # the closing lines: each final policy's folder, and commands a user can type to evaluate and watch one
    folders = [out / "runs" / DEMO_BENCHMARK / algo / "seed0" / "policy" for algo in DEMO_ALGOS]
    assert all(f"  {folder}" in lines and (folder / "model.safetensors").is_file() for folder in folders)
    assert f"  spread eval {folders[-1]} --init-states heldout" in lines
    assert any(line.startswith(f"  spread eval {folders[-1]} --episodes 2 --videos --out ") for line in lines)
    assert (out / "report" / "figures" / f"success_matrix_{DEMO_BENCHMARK}.png").is_file()

    # rollout videos of each method's final policy, one per task, at a size a person can watch
    import imageio.v2 as imageio

    videos_dir = out / "report" / "videos"
    assert any(
        line.startswith("rollout videos of the final policies") and str(videos_dir) in line for line in lines
    )
    for algo in DEMO_ALGOS:
        videos = sorted((videos_dir / DEMO_BENCHMARK / algo).glob("task*.mp4"))
        assert [v.name.split("_")[0] for v in videos] == ["task1", "task2"]
        with imageio.get_reader(videos[0]) as reader:
            assert reader.get_data(0).shape == (128, 128, 3)
    capsys.readouterr()

    stamps = {p: p.stat().st_mtime_ns for p in demo_files}
    assert main(["quickstart", "--preset", "smoke", "--out", str(out), "--data", str(data)]) == 0
    again = capsys.readouterr().out
    assert "3 already complete, 0 to run" in again
    assert {p: p.stat().st_mtime_ns for p in demo_files} == stamps  # demos reused, not re-recorded


def test_demo_refuses_a_benchmark_without_scripted_demos(tmp_path: Path, capsys) -> None:
    assert main(["quickstart", "--benchmark", "libero_object", "--out", str(tmp_path)]) == 2
    assert "not an embedded benchmark" in capsys.readouterr().err


def test_free_cores_leave_busy_cores_alone(monkeypatch) -> None:
    import spread.machine as machine

    assert 0.0 <= machine.busy_cores(0.05) <= (os.cpu_count() or 1) + 1e-9
    monkeypatch.setattr(machine.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(machine, "busy_cores", lambda: 0.1)
    assert machine.free_cores() == 2
    monkeypatch.setattr(machine, "busy_cores", lambda: 1.2)
    assert machine.free_cores() == 1
    monkeypatch.setattr(machine, "busy_cores", lambda: 7.0)
    assert machine.free_cores() == 1  # never fewer than one


def test_demo_estimate_multiplies_its_schedule_by_a_measured_step(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    import spread.commands.quickstart as demo
    from spread.sweep import RunSpec

    specs = [
        RunSpec(demo.DEMO_BENCHMARK, a, 0, "quick", demo.DEMO_OVERRIDES["quick"]) for a in demo.DEMO_ALGOS
    ]
    monkeypatch.setattr(
        demo, "step_seconds", lambda cfg, batch_size, teacher: 0.001 * batch_size + 0.01 * teacher
    )
    monkeypatch.setattr("spread.machine.usable_cores", lambda: 2)
    estimate = demo.announce_estimate(specs, tmp_path / "no_demos")
    steps = -(-50 * demo.WINDOWS_PER_DEMO[demo.DEMO_BENCHMARK] // 32)  # per pass over 50 demos
    # 25 passes of stage 0 once at 32 (the sweep shares it); 5 of stage 1 at 32 (Sequential) or 64
    # (ER, SPREAD with its teacher)
    train = steps * (25 * 0.032 + 5 * (0.032 + 2 * 0.064 + 0.01))
    # the 2 tasks' 100 demonstrations record in 2 processes on the 2 cores
    assert estimate == pytest.approx(demo.OVERHEAD * train + demo.RECORD_S_PER_DEMO * 2 * 50 / 2)
    out, err = capsys.readouterr()
    assert f"about {estimate / 60:.0f} min" in out and "spread 0.07 s" in out and not err
    # in 2 processes, in the demo's order: Sequential's second stage then ER's in one, SPREAD's in the other
    ordered = sorted(specs, key=lambda spec: demo.RUN_ORDER.index(spec.algo))
    overlapped = demo.announce_estimate(ordered, tmp_path / "no_demos", workers=2)
    later = max(5 * 0.032 + 5 * 0.064, 5 * (0.064 + 0.01))
    assert overlapped == pytest.approx(
        demo.OVERHEAD * steps * (25 * 0.032 + later) + demo.RECORD_S_PER_DEMO * 2 * 50 / 2
    )
    capsys.readouterr()
    monkeypatch.setattr(demo, "step_seconds", lambda cfg, batch_size, teacher: 1.0)
    demo.announce_estimate(specs, tmp_path / "no_demos")
    assert "warning: that is more than the 15 minutes" in capsys.readouterr().err
