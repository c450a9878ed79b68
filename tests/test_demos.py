"""The demo-recording driver: successful episodes only, demo init states, resume, skip, errors, workers."""

from __future__ import annotations

import fcntl
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from spread.commands.record import _parse_tasks, add_arguments
from spread.data.demos import ExpertFailure, record_demos
from spread.data.hdf5 import DemoWriter, partial_path, read_task_demos
from test_evaluation import ToyBench


def record(bench, out, num_demos=3, **kw):
    kw.setdefault("image_size", 8)
    return record_demos(bench, out, num_demos=num_demos, progress=False, **kw)


def attempts(path):
    demos = read_task_demos(path)
    with h5py.File(path, "r") as f:
        return [int(f[f"data/{name}"].attrs["attempt"]) for name in demos.demo_names]


def test_records_successful_demos_from_demo_init_states(tmp_path):
    bench = ToyBench(expert_fail_every=3)
    paths = record(bench, tmp_path, num_demos=4)
    assert [p.name for p in paths] == ["reach_0_demo.hdf5", "reach_1_demo.hdf5"]
    demos = read_task_demos(paths[1])
    assert demos.n_demos == 4 and demos.language == "reach target 1"
    assert demos.attrs["scripted"] is True and demos.attrs["image_convention"] == "upright"
    assert demos.attrs["benchmark"] == "toy" and demos.attrs["task_name"] == "reach_1"
    # attempts 0 and 3 fail (the expert gives up on every third demo init state) and are not kept
    assert attempts(paths[1]) == [1, 2, 4, 5]
    for attempt, joints in zip([1, 2, 4, 5], demos.obs["joint_states"]):
        assert joints[0, 1] == pytest.approx(0.05 * (attempt % 7 + 1))  # the demo split's target
    # recording starts after the settle steps, and the episode ends at success
    assert all(joints[0, 0] == 0 for joints in demos.obs["joint_states"])
    assert demos.obs["gripper_states"][0][0, 0] == bench.settle_steps
    assert all(len(s) == len(a) for s, a in zip(demos.states, demos.actions))
    assert demos.obs["agentview_rgb"][0].shape[1:] == (8, 8, 3)


def test_expert_that_keeps_failing_stops_with_a_clear_error(tmp_path):
    with pytest.raises(ExpertFailure, match=r"toy task 0 \(reach_0\).*0 of 20 attempts"):
        record(ToyBench(expert_fail_every=1), tmp_path, tasks=[0])
    assert partial_path(tmp_path / "reach_0_demo.hdf5").exists()
    assert not (tmp_path / "reach_0_demo.hdf5").exists()


def test_resume_continues_an_interrupted_task_and_matches_an_uninterrupted_run(tmp_path):
    bench = ToyBench(expert_fail_every=4)
    (reference,) = record(bench, tmp_path / "ref", num_demos=5, tasks=[0])
    # simulate a kill mid-task: a partial file with 2 complete demos and one half-written demo
    (first,) = record(bench, tmp_path / "run", num_demos=2, tasks=[0])
    partial = partial_path(first)
    first.rename(partial)
    writer = DemoWriter(first, benchmark="toy", task_name="reach_0", language="reach target 0", resume=True)
    writer._data.create_group("demo_2").create_dataset("actions", data=np.zeros((2, 7)))
    writer.close()
    (resumed,) = record(bench, tmp_path / "run", num_demos=5, tasks=[0])
    assert resumed == first and not partial.exists()
    expected, got = read_task_demos(reference), read_task_demos(resumed)
    assert got.n_demos == 5 and attempts(resumed) == attempts(reference)
    for a, b in zip(expected.actions, got.actions):
        np.testing.assert_array_equal(a, b)
    assert got.attrs["num_demos"] == 5 and got.attrs["total"] == sum(got.lengths)


def test_finished_files_are_skipped_and_short_ones_extended(tmp_path, monkeypatch):
    bench = ToyBench()
    (path,) = record(bench, tmp_path, num_demos=3, tasks=[1])
    stamp = path.stat().st_mtime_ns
    monkeypatch.setattr(ToyBench, "expert", lambda self, k: pytest.fail("a finished task was re-recorded"))
    assert record(bench, tmp_path, num_demos=3, tasks=[1]) == [path]
    assert path.stat().st_mtime_ns == stamp
    monkeypatch.undo()
    record(bench, tmp_path, num_demos=5, tasks=[1])
    assert read_task_demos(path).n_demos == 5 and attempts(path) == [0, 1, 2, 3, 4]


def test_corrupt_files_are_discarded_with_a_warning(tmp_path):
    bench = ToyBench()
    final = tmp_path / "reach_0_demo.hdf5"
    partial_path(final).write_bytes(b"not an hdf5 file")
    with pytest.warns(UserWarning, match="discarding unreadable partial"):
        record(bench, tmp_path, num_demos=2, tasks=[0])
    assert read_task_demos(final).n_demos == 2
    final.write_bytes(b"truncated")
    with pytest.warns(UserWarning, match="re-recording"):
        record(bench, tmp_path, num_demos=2, tasks=[0])
    assert read_task_demos(final).n_demos == 2


def test_existing_file_with_other_settings_is_an_error(tmp_path):
    record(ToyBench(), tmp_path, num_demos=2, tasks=[0])
    with pytest.raises(ValueError, match=r"image size.*another output directory"):
        record(ToyBench(), tmp_path, num_demos=2, tasks=[0], image_size=16)


def test_demos_of_another_benchmark_version_are_never_reused(tmp_path, monkeypatch):
    (path,) = record(ToyBench(), tmp_path, num_demos=2, tasks=[0])
    assert read_task_demos(path).attrs["benchmark_version"] == ""
    monkeypatch.setattr(ToyBench, "version", "2", raising=False)
    with pytest.raises(ValueError, match=r"benchmark version\) \(.*''\), not \(.*'2'\)"):
        record(ToyBench(), tmp_path, num_demos=2, tasks=[0])
    assert read_task_demos(path).n_demos == 2  # the old file is left as it was
    # an unfinished recording of the old version is discarded, not extended
    path.rename(partial_path(path))
    with pytest.warns(UserWarning, match="benchmark version ''"):
        (again,) = record(ToyBench(), tmp_path, num_demos=3, tasks=[0])
    assert read_task_demos(again).attrs["benchmark_version"] == "2"
    assert attempts(again) == [0, 1, 2]  # recorded afresh


def test_bad_arguments(tmp_path):
    with pytest.raises(IndexError):
        record(ToyBench(), tmp_path, tasks=[7])
    with pytest.raises(ValueError, match="num_demos"):
        record(ToyBench(), tmp_path, num_demos=0)
    assert _parse_tasks("0,2") == [0, 2] and _parse_tasks("all") is None
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--benchmark", "toy", "--out", "x", "--tasks", "1,3", "--workers", "0"])
    assert args.tasks == [1, 3] and args.num_demos == 50 and args.image_size == 128 and args.workers == 0
    with pytest.raises(SystemExit):
        parser.parse_args(["--benchmark", "toy", "--out", "x", "--tasks", "one"])


def test_an_out_that_is_a_file_is_refused_in_one_line(tmp_path, capsys):
    from spread.cli import main

    file = tmp_path / "file"
    file.write_text("not a folder")
    for out, named in ((file, f"{file} is a file"), (file / "demos", f"lies under {file}, which is a file")):
        argv = ["record", "--benchmark", "tabletop_object", "--out", str(out), "--num-demos", "1"]
        assert main([*argv, "--tasks", "0", "--workers", "0", "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("spread record: error: ") and named in err, err
    assert file.read_text() == "not a folder"


def test_a_complete_dataset_is_read_without_write_access(tmp_path, monkeypatch):
    import errno
    import os

    import spread.data.demos as demos

    bench = ToyBench()
    paths = record(bench, tmp_path, num_demos=2)
    for path in paths:
        demos.lock_path(path).unlink()  # as a dataset is copied or shipped: its files only

    def read_only(path):  # the lock file cannot be made: a read-only file system (chmod does not stop root)
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(demos.lock_path(path)))

    monkeypatch.setattr(demos, "recording_lock", read_only)
    tmp_path.chmod(0o555)
    try:
        assert record(bench, tmp_path, num_demos=2) == paths
        assert record(bench, tmp_path, num_demos=1) == paths  # fewer than the files hold
        with pytest.raises(OSError, match="Read-only file system"):  # more: recording takes the lock
            record(bench, tmp_path, num_demos=3)
    finally:
        tmp_path.chmod(0o755)
    assert not [p for p in tmp_path.iterdir() if p not in paths]


def test_worker_processes_give_the_same_files(tmp_path):
    bench = ToyBench(expert_fail_every=3)
    inline = record(bench, tmp_path / "inline", num_demos=3)
    parallel = record(bench, tmp_path / "parallel", num_demos=3, workers=2)
    for a, b in zip(inline, parallel):
        assert a.name == b.name
        for x, y in zip(read_task_demos(a).actions, read_task_demos(b).actions):
            np.testing.assert_array_equal(x, y)


def test_worker_failure_names_the_task(tmp_path):
    with pytest.raises(ExpertFailure, match=r"reach_1"):
        record(ToyBench(expert_fail_every=1), tmp_path, tasks=[1], workers=1)


def test_tabletop_cli_records_expert_demos(tmp_path):
    pytest.importorskip("spread.benchmarks.tabletop")
    from spread.benchmarks import get_benchmark
    from spread.cli import main

    argv = ["record", "--benchmark", "tabletop_object", "--out", str(tmp_path), "--num-demos", "1"]
    assert main([*argv, "--tasks", "1", "--workers", "0", "--image-size", "32", "--no-progress"]) == 0
    bench = get_benchmark("tabletop_object")
    demos = read_task_demos(tmp_path / f"{bench.task(1).name}_demo.hdf5")
    assert demos.n_demos == 1 and demos.language == bench.task(1).language
    assert demos.obs["agentview_rgb"][0].shape[1:] == (32, 32, 3)
    assert demos.attrs["image_convention"] == bench.image_convention
    # demos start from the demo split, never from an evaluation init state
    eval_states = bench.init_states(1)
    start = demos.states[0][0]
    assert start.shape == eval_states.shape[1:]
    assert not np.any(np.all(np.isclose(eval_states, start), axis=1))


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def _recorded(partial) -> int:
    with h5py.File(partial, "r") as f:
        return sum("num_samples" in f[f"data/{name}"].attrs for name in f["data"])


@pytest.mark.parametrize(
    "workers, signum",
    [(0, signal.SIGTERM), (1, signal.SIGTERM), (1, signal.SIGKILL)],
    ids=["inline-sigterm", "worker-sigterm", "worker-parent-killed"],
)
def test_a_stopped_recording_stops_every_process_and_keeps_its_demos(tmp_path, workers, signum):
    """`spread record` stopped by a signal: its worker stops too, after the demo it is on (before,
    a SIGTERM or a killed parent left the worker recording on unseen, holding the file's lock),
    the partial file keeps every finished demo, and nothing was published as finished."""
    pytest.importorskip("spread.benchmarks.tabletop")
    from spread.benchmarks import get_benchmark

    name = get_benchmark("tabletop_object").task(0).name
    final = tmp_path / f"{name}_demo.hdf5"
    partial, lock = partial_path(final), final.with_name(final.name + ".lock")
    argv = [sys.executable, "-m", "spread.cli", "record", "--benchmark", "tabletop_object", "--tasks", "0",
            "--out", str(tmp_path), "--num-demos", "400", "--image-size", "16", "--workers", str(workers),
            "--no-progress"]  # fmt: skip
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
    deadline = time.monotonic() + 120
    while not (partial.exists() and partial.stat().st_size > 0) and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # a few demos in
    children = Path(f"/proc/{process.pid}/task/{process.pid}/children").read_text().split()
    process.send_signal(signum)
    process.wait(timeout=120)
    if signum == signal.SIGTERM:
        assert process.returncode == 128 + signum, log.read_text()
        assert "stopped by SIGTERM" in log.read_text().strip().splitlines()[-1]
    # every process ends within one demo's time, the lock free
    deadline = time.monotonic() + 20
    while any(_alive(int(pid)) for pid in children):
        assert time.monotonic() < deadline, "a recording process lives on"
        time.sleep(0.2)
    with open(lock) as handle:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises while a process holds it
    assert not final.exists()
    assert 1 <= _recorded(partial) < 400
