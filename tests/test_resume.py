"""Kill-and-resume: SIGKILL a real `spread train` subprocess, restart it, get the same results.json."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from spread.report import read_results
from spread.training.checkpoint import (
    CheckpointError,
    CheckpointStore,
    load_tree,
    save_tree,
    saved_policy_stages,
    stage_policy_dir,
)
from spread.training.seeding import rng_state, set_rng_state

torch.set_num_threads(1)
ALGO = "m2distill"  # replay memory + teacher + policy KL: every kind of algorithm state


def train_command(out, demo_dir):
    return [
        sys.executable, "-m", "spread.cli", "train", "--benchmark", "tabletop_object", "--algo", ALGO,
        "--seed", "0", "--out", str(out), "--preset", "smoke", f"data.demo_dir={demo_dir}",
        "train.deterministic=true", "device.device=cpu", "device.num_threads=1",
        "train.n_epochs=2", "train.max_steps_per_epoch=4",
        # the lr warm-up runs into each stage's epoch 2, so both kills land inside it
        "train.warmup_steps=6", "train.warmup_first_stage=true",
    ]  # fmt: skip


def run_env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def checkpoint_number(out) -> int:
    try:
        return json.loads((out / "checkpoints" / "latest.json").read_text())["number"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return -1


def run_until_killed(cmd, out, at_checkpoint: int, timeout_s: float = 120) -> bool:
    """Start the run, SIGKILL it once checkpoint ``at_checkpoint`` exists; False if it finished first."""
    proc = subprocess.Popen(cmd, env=run_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout_s
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            if checkpoint_number(out) >= at_checkpoint:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return True
            time.sleep(0.02)
        if proc.poll() is None:
            raise TimeoutError("training did not reach the checkpoint in time")
        assert proc.returncode == 0, proc.stderr.read().decode()
        return False
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def comparable(results: dict) -> dict:
    """All but the clock, and the digest, which covers the clock too."""
    return {k: v for k, v in results.items() if k not in ("timings", "content_sha256")}


def test_sigkill_and_resume_gives_the_same_results(tmp_path):
    demo_dir = tmp_path / "demos"
    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    done = subprocess.run(train_command(straight, demo_dir), env=run_env(), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    cmd = train_command(interrupted, demo_dir)
    kills = 0
    for at in (2, 6):  # during stage 0's training, then during stage 1's; each restart resumes
        kills += run_until_killed(cmd, interrupted, at)
    assert kills == 2
    # killed in stage 1: the report reads the run in progress as the trainer left it (1 of 2 rows)
    in_progress = read_results(interrupted / "results.json")
    assert in_progress.status == "running" and in_progress.n_learned == 1
    final = subprocess.run(cmd, env=run_env(), capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    a = json.loads((straight / "results.json").read_text())
    b = json.loads((interrupted / "results.json").read_text())
    assert b["status"] == "complete" and b["timings"]["resumed"] >= 2
    assert comparable(a) == comparable(b)


def test_checkpoint_tree_round_trip_and_corruption(tmp_path):
    tree = {
        "ints": {0: torch.arange(3), 1: [1.5, None, "x"]},
        "tuple": (np.arange(4, dtype=np.uint32), True),
        "rng": rng_state(),
    }
    path = tmp_path / "state.safetensors"
    save_tree(path, tree)
    back = load_tree(path)
    assert torch.equal(back["ints"][0], tree["ints"][0]) and back["ints"][1] == [1.5, None, "x"]
    assert isinstance(back["tuple"], tuple) and np.array_equal(back["tuple"][0], tree["tuple"][0])
    torch.manual_seed(1)
    state = rng_state()
    first = (torch.rand(2), np.random.rand(), __import__("random").random())
    save_tree(path, {"rng": state})
    set_rng_state(load_tree(path)["rng"])
    again = (torch.rand(2), np.random.rand(), __import__("random").random())
    assert torch.equal(first[0], again[0]) and first[1:] == again[1:]
    path.write_bytes(path.read_bytes()[:50])  # truncated
    with pytest.raises(CheckpointError, match="unreadable training state"):
        load_tree(path)
    with pytest.raises(CheckpointError, match="missing"):
        load_tree(tmp_path / "absent.safetensors")


def test_store_ignores_a_folder_whose_pointer_never_moved(tmp_path):
    policy = torch.nn.Linear(2, 2)
    policy.config = type("C", (), {"to_dict": lambda self: {"in": 2}})()
    store = CheckpointStore(tmp_path / "ckpt")
    assert store.load_latest() is None
    store.save(policy, {"step": 1})
    # a kill during the next save leaves a half-written folder and the old pointer
    (tmp_path / "ckpt" / "ckpt_000001").mkdir()
    (tmp_path / "ckpt" / "ckpt_000001" / "training_state.safetensors").write_bytes(b"garbage")
    _, state = store.load_latest()
    assert state == {"step": 1}
    store.save(policy, {"step": 2})  # rewrites the stale folder, then moves the pointer
    assert store.load_latest()[1] == {"step": 2}
    assert (tmp_path / "ckpt" / "ckpt_000000").exists()  # the last two are kept
    store.save(policy, {"step": 3})
    assert not (tmp_path / "ckpt" / "ckpt_000000").exists()
    (tmp_path / "ckpt" / "latest.json").write_text("{not json")
    with pytest.warns(UserWarning, match="corrupt checkpoint pointer"):  # the newest folder that loads
        assert store.load_latest()[1] == {"step": 3}


def test_saved_policy_stages_come_in_training_order(tmp_path):
    assert saved_policy_stages(tmp_path) == []  # no policies/ folder yet
    for stage in (10, 2, 0):
        stage_policy_dir(tmp_path, stage).mkdir(parents=True)
    (tmp_path / "policies" / "stage_notes.txt").write_text("")  # not a stage folder
    (tmp_path / "policies" / "stage_x").mkdir()
    assert saved_policy_stages(tmp_path) == [0, 2, 10]  # by number: a name sort puts 10 before 2


def test_a_run_archived_with_its_checkpoint_resumes_on_a_fresh_machine(tmp_path):
    """archive_runs --running, the runs folder lost, --restore, the same command: the same results."""
    from spread.commands.eval import locate_policy
    from spread.training.config import load_run_config
    from test_experiments import load_script

    archive_runs = load_script("archive_runs")
    runs, dest = tmp_path / "runs", tmp_path / "archive"
    demo_dir, run_dir = runs / "demos", runs / "tabletop_object" / ALGO / "default" / "seed0"
    straight = subprocess.run(train_command(tmp_path / "straight", demo_dir), env=run_env(), text=True,
                              capture_output=True)  # fmt: skip
    assert straight.returncode == 0, straight.stderr
    assert run_until_killed(train_command(run_dir, demo_dir), run_dir, at_checkpoint=6)  # in stage 1
    assert archive_runs.archive(runs, dest) == ([], [run_dir.resolve()])  # running: left out
    archived, _ = archive_runs.archive(runs, dest, running=True)
    assert archived == [run_dir.resolve()]
    kept = dest / run_dir.relative_to(runs)
    assert json.loads((kept / "results.json").read_text())["status"] == "running"
    pointer = json.loads((kept / "checkpoints" / "latest.json").read_text())
    assert [p.name for p in (kept / "checkpoints").iterdir() if p.is_dir()] == [pointer["folder"]]

    shutil.rmtree(runs)  # a fresh machine: the demos are recorded again, the run comes from the archive
    assert archive_runs.restore(dest, runs) == [run_dir]
    assert not (run_dir / "results.json").exists()  # the results so far come from the checkpoint
    assert archive_runs.restore(dest, runs) == []  # never over what is there
    resumed = subprocess.run(train_command(run_dir, demo_dir), env=run_env(), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    a = json.loads((tmp_path / "straight" / "results.json").read_text())
    b = json.loads((run_dir / "results.json").read_text())
    assert b["status"] == "complete" and b["timings"]["resumed"] == 1
    assert comparable(a) == comparable(b)
    archive_runs.archive(runs, dest)  # complete now: archived without its checkpoint
    assert not (kept / "checkpoints").exists()
    # with its last policy, `spread eval` finds what it needs on the next machine too
    archive_runs.archive(runs, dest, policies=True)
    shutil.rmtree(runs)
    assert archive_runs.restore(dest, runs) == [run_dir]
    saved = locate_policy(run_dir)
    assert saved.stage == 1 and (saved.folder / "model.safetensors").is_file()
    assert load_run_config(run_dir).algo.name == ALGO
