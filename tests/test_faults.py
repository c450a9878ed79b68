"""What users do to the toolkit: two runs on one OUT, two recorders of one demo file, a truncated
checkpoint, the project's own errors at the command line. Each test reproduces a failure of issue 25.
"""

import contextlib
import importlib.util
import json
import os
import pickle
import random
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from spread.files import RunWriteError, atomic_write_json
from spread.training import run_training
from spread.training.checkpoint import CHECKSUMS, CheckpointError, CheckpointStore

torch.set_num_threads(1)
BENCH = "tabletop_object"
ROOT = Path(__file__).resolve().parents[1]


def load_fault_suite():
    spec = importlib.util.spec_from_file_location("fault_suite", ROOT / "benchmarks" / "fault_suite.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["fault_suite"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


fault_suite = load_fault_suite()  # benchmarks/fault_suite.py: its helpers, and the whole suite (slow)


def run_env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, demo_dir):
    out = tmp_path_factory.mktemp("finished") / "run"
    results = run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])
    return out, results


def copy_run(finished_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished_run[0], out)
    return out


def checkpoint_folders(out):
    return sorted((out / "checkpoints").glob("ckpt_*"))


truncate = fault_suite.truncate  # cuts a file to half its size


def train_argv(out, demo_dir, *extra):
    return [
        "train", "--benchmark", BENCH, "--algo", "er", "--out", str(out), "--preset", "smoke",
        f"data.demo_dir={demo_dir}", *extra,
    ]  # fmt: skip


# ------------------------------------------------------------------ 1. the run folder is held by one process

HOLDER = """
import sys, time
import torch
from spread.training import resolve_config
from spread.training.trainer import Trainer

torch.set_num_threads(1)
out, demo_dir = sys.argv[1], sys.argv[2]

def train_epoch(self, *args, **kwargs):  # a run in the middle of its training
    print("training", flush=True)
    time.sleep(300)

Trainer.train_epoch = train_epoch
Trainer(resolve_config("tabletop_object", "er", 0, "smoke", [f"data.demo_dir={demo_dir}"]), out).run()
"""


def test_a_second_run_on_a_held_out_exits_at_once_naming_the_holder(tmp_path, demo_dir, capsys):
    from spread.cli import main

    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out), str(demo_dir)],
        env=run_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = holder.stdout.readline()
        assert line.strip() == "training", holder.stderr.read() if holder.poll() is not None else line
        pointer = (out / "checkpoints" / "latest.json").read_text()
        started = time.monotonic()
        code = main(train_argv(out, demo_dir))
        elapsed = time.monotonic() - started
        err = capsys.readouterr().err.strip()
        assert code == 2, err
        assert len(err.splitlines()) == 1 and err.startswith("spread train: error: ")
        assert f"pid {holder.pid}" in err and os.uname().nodename in err and "since" in err
        assert elapsed < 15  # at once: no demos, no policy, no training
        assert (out / "checkpoints" / "latest.json").read_text() == pointer  # nothing written into it
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.communicate()
    from spread.training.run_lock import RunLock

    with RunLock(out):  # the holder died: flock released the folder with it
        pass


# ------------------------------------------------------------------ 2. two recorders of one demo file

RECORDER = """
import sys, time
from pathlib import Path
import spread.data.demos as demos
from spread.benchmarks import get_benchmark

out_dir, barrier, name = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
real = demos.run_expert_episode

def slow_episode(*args, **kwargs):  # long enough that the two recordings overlap
    time.sleep(0.3)
    return real(*args, **kwargs)

demos.run_expert_episode = slow_episode
bench = get_benchmark("tabletop_object")
(barrier / f"ready_{name}").touch()
while not (barrier / f"go_{name}").exists():
    time.sleep(0.01)
paths = demos.record_demos(bench, out_dir, tasks=[0], num_demos=2, image_size=32, progress=False)
print(paths[0], flush=True)
"""


def test_two_recorders_of_one_demo_file_both_succeed(tmp_path):
    from spread.data.hdf5 import inspect_demo_file, partial_path

    out_dir, barrier = tmp_path / "demos", tmp_path / "barrier"
    barrier.mkdir()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", RECORDER, str(out_dir), str(barrier), name],
            env=run_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in ("a", "b")
    ]
    deadline = time.monotonic() + 60
    while not all((barrier / f"ready_{n}").exists() for n in "ab") and time.monotonic() < deadline:
        time.sleep(0.05)
    (barrier / "go_a").touch()
    time.sleep(0.2)  # the second one starts while the first records, as two terminals would
    (barrier / "go_b").touch()
    outputs = [proc.communicate(timeout=120) for proc in procs]
    for proc, (_, stderr) in zip(procs, outputs):
        assert proc.returncode == 0, stderr
    paths = {stdout.strip() for stdout, _ in outputs}
    assert len(paths) == 1
    path = out_dir / os.path.basename(paths.pop())
    assert inspect_demo_file(path).n_demos == 2 and not partial_path(path).exists()
    waits = [line for _, stderr in outputs for line in stderr.splitlines() if "wait" in line]
    assert len(waits) == 1 and path.name in waits[0], [stderr for _, stderr in outputs]


# ------------------------------------------------------------------ 3. a truncated latest checkpoint


def test_a_truncated_latest_checkpoint_falls_back_to_the_previous_one(finished_run, demo_dir, tmp_path):
    out = copy_run(finished_run, tmp_path)
    latest = json.loads((out / "checkpoints" / "latest.json").read_text())["folder"]
    truncate(out / "checkpoints" / latest / "training_state.safetensors")
    with pytest.warns(UserWarning, match=rf"{latest}.*previous") as caught:
        results = run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])
    assert len([w for w in caught if "checkpoint" in str(w.message)]) == 1
    assert results["status"] == "complete" and results["metrics"] == finished_run[1]["metrics"]
    assert results["success_matrix"] == finished_run[1]["success_matrix"]
    assert len(checkpoint_folders(out)) == 2  # the last two are kept
    # when none loads, the run stops and says what to delete
    for folder in checkpoint_folders(out):
        truncate(folder / "training_state.safetensors")
    with pytest.raises(CheckpointError, match=r"delete .*checkpoints"):
        run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])


# ------------------------------------------------------------------ 4. the project's errors in one line


def test_project_errors_reach_the_cli_user_as_one_line(finished_run, demo_dir, tmp_path, capsys, monkeypatch):
    from spread.cli import main

    monkeypatch.delenv("SPREAD_DEBUG", raising=False)
    out = copy_run(finished_run, tmp_path)
    for folder in checkpoint_folders(out):
        truncate(folder / "training_state.safetensors")
    assert main(train_argv(out, demo_dir)) == 2
    err = capsys.readouterr().err.splitlines()
    errors = [line for line in err if "error" in line.lower() or "Traceback" in line]
    assert len(errors) == 1 and errors[0].startswith("spread train: error: ") and "delete" in errors[0], err
    with pytest.raises(CheckpointError):  # --debug: the traceback instead
        main(["--debug", *train_argv(out, demo_dir)])
    with pytest.raises(CheckpointError):  # after the command as well
        main([*train_argv(out, demo_dir), "--debug"])
    monkeypatch.setenv("SPREAD_DEBUG", "1")
    with pytest.raises(CheckpointError):
        main(train_argv(out, demo_dir))
    monkeypatch.delenv("SPREAD_DEBUG")
    # an unknown key: the nearest valid one first, then the rest
    assert main(train_argv(tmp_path / "typo", demo_dir, "algo.rnak=3")) == 2
    err = capsys.readouterr().err
    assert "did you mean algo.rank?" in err and err.index("did you mean") < err.index("valid keys")


def test_a_bad_seed_value_or_out_is_one_line_before_anything_is_written(demo_dir, tmp_path, capsys):
    from spread.cli import main

    file = tmp_path / "file"
    file.write_text("not a folder")
    run = tmp_path / "run"
    for argv, named in (
        (train_argv(run, demo_dir, "--seed", "-5"), "seed=-5 is out of range; valid range [0, 4294967295]"),
        (train_argv(run, demo_dir, "--seed", str(2**32)), "seed=4294967296 is out of range"),
        (train_argv(run, demo_dir, "data.image_size=3"), "data.image_size=3 is out of range; valid range [8"),
        (train_argv(run, demo_dir, "policy.text_encoder=bogus"), "choose from minilm, bert, clip"),
        (train_argv(file, demo_dir), f"{file} is a file, not a folder"),
        (train_argv(file / "run", demo_dir), f"{file}/run lies under {file}, which is a file, not a folder"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("spread train: error: ") and named in err, err
    assert not run.exists() and file.read_text() == "not a folder"


# ------------------------------------------------------------------ 5. SIGINT / SIGTERM: stop, resume

DETERMINISTIC = fault_suite.DETERMINISTIC  # 2 epochs of 4 steps, on the CPU, deterministic


def stop_after_steps(monkeypatch, n_steps: int, signum=signal.SIGTERM):
    """Make the trainer see a stop request (as its signal handler sets it) after ``n_steps`` steps."""
    from spread.training.trainer import Trainer

    build = Trainer.build

    def build_then_count(self):
        build(self)
        policy, calls = self.forward, []

        def forward(batch):
            calls.append(1)
            if len(calls) == n_steps + 1:  # the zero-shot pass and evaluation run under no_grad
                self.stop.signum = signum
            return policy(batch)

        self.forward = lambda batch: forward(batch) if torch.is_grad_enabled() else policy(batch)

    monkeypatch.setattr(Trainer, "build", build_then_count)


def test_a_signal_stops_at_a_step_boundary_and_the_same_command_resumes(demo_dir, tmp_path, monkeypatch):
    from spread.training.guards import TrainingInterrupted

    args = ["m2distill", 0]
    straight = run_training(
        BENCH, *args, tmp_path / "straight", "smoke", [f"data.demo_dir={demo_dir}", *DETERMINISTIC]
    )
    out = tmp_path / "stopped"
    with monkeypatch.context() as patch:
        stop_after_steps(patch, 5)  # inside stage 0's epoch 2 (4 steps per epoch)
        with pytest.raises(TrainingInterrupted, match=r"stopped by SIGTERM in epoch 2 of stage 0 \(step 6\)"):
            run_training(BENCH, *args, out, "smoke", [f"data.demo_dir={demo_dir}", *DETERMINISTIC])
    from spread.training.checkpoint import CheckpointStore

    _, state = CheckpointStore(out / "checkpoints").load_latest()
    assert state["progress"]["epoch"] == 1 and state["progress"]["partial"]["steps"] == 2
    assert state["step"] == 6
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers are put back
    resumed = run_training(BENCH, *args, out, "smoke", [f"data.demo_dir={demo_dir}", *DETERMINISTIC])
    assert resumed["timings"]["resumed"] == 1 and resumed["timings"]["steps"] == straight["timings"]["steps"]
    drop = ("timings",)
    assert {k: v for k, v in resumed.items() if k not in drop} == {
        k: v for k, v in straight.items() if k not in drop
    }


def test_ctrl_c_on_the_command_line_exits_130_in_one_line_and_resumes(demo_dir, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "spread.cli", *train_argv(out, demo_dir, *DETERMINISTIC)]
    proc = subprocess.Popen(cmd, env=run_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    latest = out / "checkpoints" / "latest.json"
    while not latest.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = [line for line in err.splitlines() if line.startswith("spread train:")]
    assert len(lines) == 1 and "stopped by SIGINT" in lines[0] and "Traceback" not in err, err
    done = subprocess.run(cmd, env=run_env(), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads((out / "results.json").read_text())["status"] == "complete"


# ------------------------------------------------------------------ 6. a non-finite gradient


def test_a_nan_gradient_stops_before_the_step_and_keeps_the_checkpoint_finite(
    demo_dir, tmp_path, monkeypatch
):
    from spread.training.checkpoint import CheckpointStore
    from spread.training.guards import NonFiniteLossError
    from spread.training.trainer import Trainer

    build = Trainer.build

    def build_with_nan_gradient(self):
        build(self)
        policy = self.forward

        def forward(batch):
            output = policy(batch)
            if torch.is_grad_enabled():  # the loss stays finite; only the backward pass breaks
                output.latents["agentview"].register_hook(lambda grad: grad * float("nan"))
            return output

        self.forward = forward

    monkeypatch.setattr(Trainer, "build", build_with_nan_gradient)
    out = tmp_path / "nan"
    with pytest.raises(NonFiniteLossError, match=r"gradient norm is nan at step 0 \(stage 0.*loss terms bc "):
        run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])
    policy_state, _ = CheckpointStore(out / "checkpoints").load_latest()
    assert all(torch.isfinite(v).all() for v in policy_state.values() if v.is_floating_point())


# ------------------------------------------------------------------ 7. the fault suite's cases, fast


class TinyPolicy(torch.nn.Linear):
    def __init__(self):
        super().__init__(2, 2)
        self.config = type("C", (), {"to_dict": lambda self: {"in": 2}})()


@contextlib.contextmanager
def file_size_limit(n_bytes: int):
    """A full disk's emulation in this process: a write past ``n_bytes`` fails with EFBIG."""
    limits, handler = resource.getrlimit(resource.RLIMIT_FSIZE), signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, limits[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
        signal.signal(signal.SIGXFSZ, handler)


def test_a_full_disk_is_one_error_naming_the_file_and_keeps_the_previous_checkpoint(tmp_path):
    store, policy = CheckpointStore(tmp_path / "checkpoints"), TinyPolicy()
    store.save(policy, {"step": 1})
    with file_size_limit(50_000):
        with pytest.raises(RunWriteError, match=r"cannot write .*training_state.safetensors: File too large"):
            store.save(policy, {"step": 2, "replay": torch.zeros(100_000)})
        with pytest.raises(RunWriteError, match=r"results.json: File too large; what was written before"):
            atomic_write_json(tmp_path / "results.json", {"curve": [0.5] * 20_000})
    assert not list(tmp_path.rglob(".*.tmp*"))  # no half-written file holds the space
    assert store.load_latest()[1] == {"step": 1} and not (tmp_path / "results.json").exists()
    store.save(policy, {"step": 2})  # with room, the next save goes on from the intact one
    assert store.load_latest()[1] == {"step": 2}


def test_a_full_disk_at_the_command_line_is_one_line(demo_dir, tmp_path, capsys):
    from spread.cli import main

    with file_size_limit(1000):  # config.json is the first file `spread train` writes
        assert main(train_argv(tmp_path / "run", demo_dir)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("spread train: error: cannot write "), err
    assert "config.json: File too large" in err


def test_a_read_only_out_is_one_line_and_changes_nothing(finished_run, demo_dir, tmp_path, capsys):
    from spread.cli import main

    out = tmp_path / "run"
    with fault_suite.read_only_copy(finished_run[0], out) as how:
        if how is None:
            pytest.skip("not testable as root without mount: chmod does not stop root")
        before = fault_suite.tree(out)
        assert main(train_argv(out, demo_dir)) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("spread train: error: cannot write "), err
        assert ("Read-only file system" in err or "Permission denied" in err) and "intact" in err
        assert fault_suite.tree(out) == before


def flip(path, offset: int, bit: int = 3) -> None:
    fault_suite.flip_bit(path, random.Random(0), [(offset, 1)], bit)  # that byte, that bit


@pytest.mark.parametrize("name", ["model.safetensors", "training_state.safetensors"])
def test_a_bit_flipped_checkpoint_is_caught_by_its_checksum_and_passed_over(tmp_path, name):
    store, policy = CheckpointStore(tmp_path / "checkpoints"), TinyPolicy()
    store.save(policy, {"step": 1, "weights": torch.ones(8)})
    latest = store.save(policy, {"step": 2, "weights": torch.ones(8)})
    offset = fault_suite.safetensors_data_start(latest / name) + 4
    flip(latest / name, offset)  # loads as a wrong number without the checksum
    with pytest.warns(UserWarning, match=rf"{latest.name}/{name}: contents do not match their checksum"):
        _, state = store.load_latest()
    assert state["step"] == 1
    flip(latest / name, offset)  # flipped back
    (latest / CHECKSUMS).unlink()  # as a checkpoint written before checksums were kept: it loads
    assert store.load_latest()[1]["step"] == 2


@pytest.mark.parametrize("damage", ["truncated", "bit-flipped"])
def test_a_corrupt_results_json_is_one_line_from_spread_report(finished_run, tmp_path, capsys, damage):
    from spread.cli import main

    out = copy_run(finished_run, tmp_path)
    if damage == "truncated":
        truncate(out / "results.json")
    else:  # a high bit: no longer UTF-8 text
        flip(out / "results.json", 40, bit=7)
    assert main(["report", str(out), "--out", str(tmp_path / "report"), "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("spread report: error: "), err
    assert "results.json: not valid JSON" in err


def task0_demos(demo_dir) -> Path:
    from spread.benchmarks import get_benchmark
    from spread.data.hdf5 import demo_file_name

    return demo_dir / demo_file_name(get_benchmark(BENCH).task(0).name)


def demo_copy(demo_dir, tmp_path) -> Path:
    (tmp_path / "demos").mkdir()
    return Path(shutil.copy(task0_demos(demo_dir), tmp_path / "demos"))


def test_a_bit_flipped_demo_file_is_refused_in_one_error_naming_the_key(finished_run, demo_dir, tmp_path):
    from spread.data.hdf5 import DemoFileError, read_task_demos

    path = demo_copy(demo_dir, tmp_path)
    spans = [(key, start) for key, start, _ in fault_suite.hdf5_spans(path) if key.endswith("/actions")]
    key, start = spans[0]  # raw float32 actions: only their checksum tells a flipped bit
    flip(path, start + 5)
    with pytest.raises(DemoFileError, match=rf"\[{key}\]: unreadable .*; delete it and the same command"):
        read_task_demos(path)


def test_a_truncated_demo_file_is_recorded_again_with_one_warning(finished_run, demo_dir, tmp_path):
    from spread.benchmarks import get_benchmark
    from spread.cli import _one_line_warning
    from spread.data.demos import record_demos
    from spread.data.hdf5 import read_task_demos

    path = demo_copy(demo_dir, tmp_path)
    truncate(path)
    with pytest.warns(UserWarning, match=r"re-recording .*hdf5: not a readable HDF5 file") as caught:
        record_demos(get_benchmark(BENCH), path.parent, tasks=[0], num_demos=2, image_size=32, progress=False)
    original = read_task_demos(task0_demos(demo_dir))
    assert all(np.array_equal(a, b) for a, b in zip(read_task_demos(path).actions, original.actions))
    warning = next(w for w in caught if "re-recording" in str(w.message))  # as `spread` prints it: one line
    assert _one_line_warning(warning.message, warning.category, warning.filename, warning.lineno) == (
        f"warning: {warning.message}\n"
    )


def test_a_failure_inside_a_recording_worker_is_one_line(tmp_path, capsys):
    from spread.benchmarks import get_benchmark
    from spread.cli import main
    from spread.data.hdf5 import demo_file_name

    out = tmp_path / "demos"
    # a folder where the demo file goes: re-recording it fails to delete it (a lock file that is a
    # folder is a write error naming it since issue 38, not a failure inside the worker)
    (out / demo_file_name(get_benchmark(BENCH).task(0).name)).mkdir(parents=True)
    argv = ["record", "--benchmark", BENCH, "--out", str(out), "--num-demos", "1", "--image-size", "32"]
    assert main([*argv, "--tasks", "0", "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(
        "spread record: error: recording tabletop_object task 0 "
    )
    assert "IsADirectoryError" in err


# ------------------------------------------------------------------ 7b. full disk: recording, eval (issue 38)
# A real full disk (a small tmpfs, as the fault suite mounts it): HDF5 segfaulted on one (exit 139) before
# the writer allocated a demo's room ahead of h5py, so these run `spread` in a child process.

RECORD = ["record", "--benchmark", BENCH, "--tasks", "0", "--num-demos", "10", "--image-size", "32",
          "--workers", "0", "--no-progress"]  # fmt: skip


def spread_child(args, cwd=None, timeout=900) -> subprocess.CompletedProcess:
    env = {k: v for k, v in run_env().items() if k != "SPREAD_DEBUG"}
    command = [sys.executable, "-m", "spread.cli", *map(str, args)]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def error_line(done: subprocess.CompletedProcess, command: str) -> str:
    """The child's one stderr line (progress bars aside), asserted to be ``command``'s error, exit 2."""
    lines = [line.split("\r")[-1].strip() for line in done.stderr.splitlines()]
    lines = [line for line in lines if line and not line.startswith("Loading weights")]
    assert done.returncode == 2 and "Traceback" not in done.stderr, (done.returncode, done.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith(f"spread {command}: error: cannot write "), lines
    return lines[0]


@contextlib.contextmanager
def small_disk(folder: Path, size_kb: int):
    with fault_suite.small_tmpfs(folder, size_kb) as mounted:
        if not mounted:
            pytest.skip("mounting a tmpfs is not allowed here (not root, or no CAP_SYS_ADMIN)")
        yield folder


def test_a_full_disk_while_recording_is_one_line_and_the_same_command_resumes(tmp_path):
    reference = tmp_path / "reference"
    assert spread_child([*RECORD, "--out", reference]).returncode == 0  # uninterrupted, with room
    with small_disk(tmp_path / "disk", 1500) as disk:  # room for a few of the ten 32-px demos
        done = spread_child([*RECORD, "--out", disk / "demos"])
        line = error_line(done, "record")
        (partial,) = (disk / "demos").glob("*.partial")
        assert f"{partial}: the disk is full (No space left on device); its " in line, line
        kept = fault_suite.partial_demos(disk / "demos")[partial.name]
        assert (
            f"its {kept} finished demo(s) are kept in it, and the same command resumes" in line and kept >= 1
        )
        fault_suite.resize(disk, "64m")
        assert spread_child([*RECORD, "--out", disk / "demos"]).returncode == 0
        assert fault_suite.same_demos(disk / "demos", reference)  # every demo kept, the rest recorded


def test_a_full_disk_while_spread_train_records_is_one_line(tmp_path):
    with small_disk(tmp_path / "disk", 900) as disk:  # room for one task's demos of the smoke preset
        done = spread_child(train_argv(disk / "run", disk / "demos"))
        line = error_line(done, "train")
        assert ".partial: the disk is full (No space left on device); " in line and "same command" in line
        assert fault_suite.demos_valid(disk / "demos") is None  # the finished file as it was


def test_spread_eval_on_a_disk_that_fills_names_the_file_and_keeps_the_finished_tasks(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path)
    with small_disk(tmp_path / "disk", 1024) as disk:
        out = disk / "eval"
        args = ["eval", run, "--out", out, "--no-progress"]
        env = {k: v for k, v in run_env().items() if k != "SPREAD_DEBUG"}
        child = subprocess.Popen([sys.executable, "-m", "spread.cli", *map(str, args)], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        while child.poll() is None and not (out / "eval.json").exists():  # its first task is written
            time.sleep(0.005)
        filler = fault_suite.fill_disk(disk)
        stdout, stderr = child.communicate(timeout=900)
        line = error_line(subprocess.CompletedProcess(args, child.returncode, stdout, stderr), "eval")
        assert line.startswith(f"spread eval: error: cannot write {out / 'eval.json'}: the disk is full"), (
            line
        )
        assert "the same command resumes once there is room" in line
        kept = json.loads((out / "eval.json").read_text())
        assert kept["status"] == "running" and len(kept["tasks"]) == 1
        assert not list(out.glob(".eval.json.tmp*"))  # no half-written file holds the space
        filler.unlink()
        assert spread_child(args).returncode == 0
        final = json.loads((out / "eval.json").read_text())
        assert final["status"] == "complete" and final["tasks_resumed"] == 1


def test_spread_eval_on_a_full_disk_names_its_lock_file(finished_run, tmp_path, capsys, monkeypatch):
    from spread.cli import main

    monkeypatch.delenv("SPREAD_DEBUG", raising=False)
    with small_disk(tmp_path / "disk", 64) as disk:
        fault_suite.fill_disk(disk)
        assert main(["eval", str(finished_run[0]), "--out", str(disk / "eval"), "--no-progress"]) == 2
    err = [line.split("\r")[-1] for line in capsys.readouterr().err.strip().splitlines()]
    (line,) = [line for line in err if not line.startswith("Loading weights")]  # the text encoder's bar
    lock = disk / "eval" / ".lock"
    assert line.startswith(f"spread eval: error: cannot write {lock}: the disk is full"), line


def test_an_atomic_write_on_a_full_disk_names_the_file_and_what_was_kept(tmp_path):
    import errno

    from spread.files import DiskFullError, write_atomic

    def full(tmp):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # a bare errno, as os.write raises it

    path = tmp_path / "eval.json"
    with pytest.raises(DiskFullError) as err:
        write_atomic(path, full, kept="the 2 finished task(s) are in eval.json")
    full_disk = "the disk is full (No space left on device)"
    assert str(err.value) == f"cannot write {path}: {full_disk}; the 2 finished task(s) are in eval.json"
    assert isinstance(err.value, RunWriteError) and not list(tmp_path.iterdir())
    assert str(pickle.loads(pickle.dumps(err.value))) == str(err.value)  # from a worker process, intact


def test_an_edited_config_json_is_one_line_from_eval_and_the_same_command_restores_it(
    finished_run, demo_dir, tmp_path, capsys, monkeypatch
):
    from spread.cli import main

    monkeypatch.delenv("SPREAD_DEBUG", raising=False)
    out = copy_run(finished_run, tmp_path)
    path, original = out / "config.json", (out / "config.json").read_text()
    config = json.loads(original)
    config["eval"]["n_episodes"] += 1  # a valid value the run did not use, its digest kept
    path.write_text(json.dumps(config, indent=2))
    assert main(["eval", str(out), "--out", str(tmp_path / "eval"), "--no-progress"]) == 2
    err = [line.split("\r")[-1] for line in capsys.readouterr().err.strip().splitlines()]
    (line,) = [line for line in err if not line.startswith("Loading weights")]  # the text encoder's bar
    assert line.startswith(f"spread eval: error: {path}: its content does not match its digest"), line
    assert not (tmp_path / "eval").exists()
    with pytest.warns(UserWarning, match=r"config.json: its content does not match its digest.*rewritten"):
        results = run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])
    assert results["status"] == "complete" and json.loads(path.read_text()) == json.loads(original)


# ------------------------------------------------------------------ 8. the whole suite, on real subprocesses


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_the_fault_suite_survives_every_case(tmp_path):
    rows = fault_suite.run_suite(tmp_path, seed=0, kills=4)
    failed = {row.case for row in rows if row.survived is False}
    assert failed == set(fault_suite.KNOWN_OPEN), fault_suite.markdown(rows)
    kills = [row for row in rows if row.case.startswith("SIGKILL ")]
    assert len(kills) == 4 and all(row.survived for row in kills), fault_suite.markdown(rows)


def test_the_same_command_restores_a_finished_runs_damaged_results(finished_run, demo_dir, tmp_path):
    out = copy_run(finished_run, tmp_path)
    before = (out / "results.json").read_text()
    truncate(out / "results.json")
    results = run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])
    assert results["status"] == "complete"
    assert (out / "results.json").read_text() == before  # as the checkpoint holds it, resumed not bumped


def test_the_same_command_repairs_a_complete_runs_damaged_policies(finished_run, demo_dir, tmp_path):
    """The last stage's policy and RUN/policy come back from the checkpoint, truncated or bit-flipped."""
    out = copy_run(finished_run, tmp_path)
    last, final = out / "policies" / "stage_1" / "model.safetensors", out / "policy" / "model.safetensors"
    before = last.read_bytes(), final.read_bytes()
    truncate(last)
    flipped = bytearray(final.read_bytes())
    flipped[-5] ^= 1  # a weight, not the header: safetensors would read it as another number
    final.write_bytes(bytes(flipped))
    run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demo_dir}"])
    assert (last.read_bytes(), final.read_bytes()) == before
