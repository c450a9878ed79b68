"""A shared first stage: a run that loads it ends exactly where training it would have.

The reference is independent of the sharing code: the golden artifacts (tests/golden/), recorded
by runs that trained every stage themselves.
"""

import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import h5py
import pytest
import torch

import spread
from spread.algos import build_method
from spread.data.hdf5 import read_task_demos
from spread.training import resolve_config, run_training
from spread.training import trainer as trainer_module
from spread.training.first_stage import FirstStageWarning, tree_source_digest
from test_golden import DETERMINISTIC, GOLDEN, QUICK_SHORT, comparable, differing_keys

CPU = torch.backends.cpu.get_cpu_capability()


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


def _run(algo, preset, extra, demo_dir, out, cache):
    overrides = [f"data.demo_dir={demo_dir / preset}", *DETERMINISTIC, *extra]
    return run_training("tabletop_object", algo, 0, out, preset, overrides, first_stage_cache=cache)


def _differs_from_golden(results: dict, case: str, shared: bool = True) -> list[str]:
    got = comparable(results)
    assert got.pop("first_stage_shared", False) is shared, "the first stage was not loaded / trained as meant"
    got.pop("first_stage")  # which snapshot: the golden runs had no cache
    golden = json.loads((GOLDEN / f"{case}.json").read_text())
    # the config is the run's own (the golden one predates keys added since), everything else must match
    return differing_keys(golden, got)


@pytest.mark.parametrize(
    ("trainer", "loader", "preset", "extra"),
    [
        ("sequential", "er", "smoke", []),
        ("sequential", "ewc", "smoke", []),
        ("er", "spread", "quick", QUICK_SHORT),
    ],
)
def test_a_loaded_first_stage_ends_as_a_trained_one(trainer, loader, preset, extra, demo_dir, tmp_path):
    cache = tmp_path / "first_stages"
    first = _run(trainer, preset, extra, demo_dir, tmp_path / trainer, cache)
    assert "first_stage_shared" not in first
    assert len(list(cache.glob("*.safetensors"))) == 1
    second = _run(loader, preset, extra, demo_dir, tmp_path / loader, cache)
    assert _differs_from_golden(second, f"{preset}_{loader}") == []
    (key,) = [p.stem for p in cache.glob("*.safetensors")]
    assert first["first_stage"] == second["first_stage"] == {"key": key, "trained_on_cpu": CPU}


def test_a_damaged_snapshot_is_trained_again_and_rewritten(demo_dir, tmp_path):
    cache = tmp_path / "first_stages"
    _run("sequential", "smoke", [], demo_dir, tmp_path / "seq", cache)
    (snapshot,) = cache.glob("*.safetensors")
    data = bytearray(snapshot.read_bytes())
    data[-10] ^= 0xFF  # a flipped bit in the tensors: only the checksum sees it
    snapshot.write_bytes(bytes(data))
    with pytest.warns(FirstStageWarning, match="does not load"):
        results = _run("er", "smoke", [], demo_dir, tmp_path / "er", cache)
    assert _differs_from_golden(results, "smoke_er", shared=False) == []  # trained it itself
    with warnings.catch_warnings():
        warnings.simplefilter("error", FirstStageWarning)  # rewritten: it loads now
        again = _run("spread", "smoke", [], demo_dir, tmp_path / "spread", cache)
    assert _differs_from_golden(again, "smoke_spread") == []


def test_another_seed_or_setting_does_not_match(demo_dir, tmp_path):
    cache = tmp_path / "first_stages"
    _run("sequential", "smoke", [], demo_dir, tmp_path / "seq", cache)
    other = _run("er", "smoke", ["train.lr=0.002"], demo_dir, tmp_path / "er", cache)
    assert "first_stage_shared" not in other
    assert len(list(cache.glob("*.safetensors"))) == 2


def test_a_snapshot_from_another_kind_of_cpu_is_loaded(demo_dir, tmp_path, monkeypatch):
    """One snapshot serves every machine of a sweep: a run on another CPU kind loads it (it would
    train other last digits itself), and results.json says which CPU the run itself had."""
    cache = tmp_path / "first_stages"
    _run("sequential", "smoke", [], demo_dir, tmp_path / "seq", cache)
    other_cpu = {**trainer_module.versions(), "cpu": "ANOTHER_KIND"}
    monkeypatch.setattr(trainer_module, "versions", lambda: other_cpu)
    results = _run("er", "smoke", [], demo_dir, tmp_path / "er", cache)
    assert results["first_stage_shared"] is True
    assert results["versions"]["cpu"] == "ANOTHER_KIND" and results["first_stage"]["trained_on_cpu"] == CPU
    monkeypatch.setattr(trainer_module, "versions", lambda: {**other_cpu, "torch": "0.0"})
    assert "first_stage_shared" not in _run("er", "smoke", [], demo_dir, tmp_path / "er2", cache)


def test_other_demonstrations_do_not_match(tmp_path):
    """The same config and code on re-recorded (or replaced) demo files is another first stage."""
    cache, demos = tmp_path / "first_stages", tmp_path / "demos"
    _run("sequential", "smoke", [], demos, tmp_path / "seq", cache)
    for path in (demos / "smoke").glob("*.hdf5"):  # in place: the config (data.demo_dir) is the same
        with h5py.File(path, "r+") as handle:
            handle["data"].attrs["note"] = "re-recorded"  # other bytes, the same attributes checked
        assert read_task_demos(path, load_states=False).actions  # still a valid demo file
    other = _run("er", "smoke", [], demos, tmp_path / "er", cache)
    assert "first_stage_shared" not in other
    assert len(list(cache.glob("*.safetensors"))) == 2


@pytest.mark.parametrize(("algo", "shares"), [("packnet", False), ("multitask", False), ("m2distill", True)])
def test_only_methods_whose_first_stage_is_plain_bc_share_it(algo, shares):
    assert build_method(resolve_config("tabletop_object", algo, 0, "smoke").algo).shares_first_stage is shares


def _held(lock_file) -> bool:
    import fcntl
    import os

    if not lock_file.exists():
        return False
    fd = os.open(lock_file, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def test_a_run_waits_for_the_first_stage_another_process_is_training(demo_dir, tmp_path, capfd):
    import subprocess
    import sys
    import time

    cache = tmp_path / "first_stages"
    longer = ["train.first_stage_epochs=15"]  # a first stage of some seconds, to be caught training
    reference = _run("er", "smoke", longer, demo_dir, tmp_path / "reference", None)  # (records the demos)
    trainer = subprocess.Popen(
        [sys.executable, "-m", "spread.cli", "train", "--benchmark", "tabletop_object", "--algo",
         "sequential", "--out", str(tmp_path / "seq"), "--preset", "smoke", "--first-stage-cache",
         str(cache), f"data.demo_dir={demo_dir / 'smoke'}", *DETERMINISTIC, *longer],
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not any(_held(lock) for lock in cache.glob("*.lock")):
        assert trainer.poll() is None and time.monotonic() < deadline, "the first run never took the lock"
        time.sleep(0.05)
    results = _run("er", "smoke", longer, demo_dir, tmp_path / "er", cache)
    assert trainer.wait(timeout=120) == 0
    assert "waiting for another run to finish the first stage" in capfd.readouterr().err
    assert results["first_stage_shared"] is True
    got, want = comparable(results), comparable(reference)
    got.pop("first_stage_shared"), got.pop("first_stage")
    assert sorted(k for k in set(got) | set(want) if k != "config" and got.get(k) != want.get(k)) == []


def test_a_resumed_first_stage_holds_its_key_and_takes_a_finished_one(demo_dir, tmp_path, monkeypatch):
    """A run stopped inside its first stage and resumed must hold the stage's key like a fresh one
    (else a parallel worker trains the same stage beside it), and take the stage another run has
    finished meanwhile instead of training on."""
    from spread.training.guards import TrainingInterrupted
    from test_faults import stop_after_steps

    cache, longer = tmp_path / "first_stages", ["train.first_stage_epochs=8"]  # one step an epoch
    for algo in ("er", "spread"):  # both stopped inside the stage, nobody has finished it
        with monkeypatch.context() as patch:
            stop_after_steps(patch, 5)  # inside the first stage
            with pytest.raises(TrainingInterrupted):
                _run(algo, "smoke", longer, demo_dir, tmp_path / algo, cache)
    held, hold = [], trainer_module.FirstStageCache.hold
    monkeypatch.setattr(
        trainer_module.FirstStageCache, "hold", lambda cache, key: held.append(key) or hold(cache, key)
    )
    trained = _run(
        "er", "smoke", longer, demo_dir, tmp_path / "er", cache
    )  # trains the stage on, then shares it
    assert trained["timings"]["resumed"] == 1 and len(held) == 1 and "first_stage_shared" not in trained
    loaded = _run("spread", "smoke", longer, demo_dir, tmp_path / "spread", cache)
    assert loaded["first_stage_shared"] is True and len(held) == 2
    assert loaded["success_matrix"][0] == trained["success_matrix"][0]


def test_the_key_ignores_report_code_comments_and_docstrings_and_nothing_else(tmp_path):
    """Editing a report table or a comment keeps every cached first stage; editing code retires them."""
    package = tmp_path / "spread"
    shutil.copytree(Path(spread.__file__).parent, package, ignore=shutil.ignore_patterns("__pycache__"))
    before = tree_source_digest(package)
    (package / "report" / "tables.py").write_text("# another table\n", "utf-8")
    assert tree_source_digest(package) == before
    step = package / "training" / "step.py"
    source = step.read_text("utf-8")
    edited = source.replace('"""', '"""Another docstring. ', 1)
    step.write_text("# a comment\n" + edited + "\n# another step\n")
    assert tree_source_digest(package) == before  # comments and docstrings change nothing learnt
    step.write_text(source + "\nLIMIT = 1\n")
    one = tree_source_digest(package)
    step.write_text(source + "\nLIMIT = 2\n")
    assert len({before, one, tree_source_digest(package)}) == 3  # a changed constant retires them


def test_training_never_imports_the_report_or_the_commands():
    """What the key leaves out (NOT_TRAINING_CODE) must be code a training run cannot execute: the
    engine imports neither the report nor a command (a command only parses what it passes on)."""
    modules = "spread.training.trainer, spread.sweep, spread.algos, spread.evaluation, spread.models"
    imports = f"import {modules}"
    left_out = "('spread.report', 'spread.commands')"
    check = f"{imports}; import sys; print(sorted(m for m in sys.modules if m.startswith({left_out})))"
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_an_archived_first_stage_is_loaded_on_a_fresh_machine(tmp_path):
    """archive_runs --first-stages, the runs folder lost, --restore into another folder (another
    checkout, its demos recorded there again): the next method loads it."""
    from test_experiments import load_script

    archive_runs = load_script("archive_runs")
    runs, dest = tmp_path / "runs", tmp_path / "archive"
    cache, demos, grid = runs / "first_stages", runs / "demos", runs / "tabletop_object"
    _run("sequential", "smoke", [], demos, grid / "sequential" / "default" / "seed0", cache)
    archive_runs.archive(runs, dest)
    assert not (dest / "first_stages").exists()  # only when asked: a paper-preset snapshot is large
    archive_runs.archive(runs, dest, first_stages=True)
    (snapshot,) = (dest / "first_stages").glob("*.safetensors")
    checksum = json.loads(snapshot.with_suffix(".json").read_text())
    assert checksum["source_run"] == "tabletop_object/sequential/default/seed0"  # no path of this machine
    assert not list((dest / "first_stages").glob("*.lock"))

    shutil.rmtree(runs)
    runs = tmp_path / "another_checkout" / "runs"
    cache, demos, grid = runs / "first_stages", runs / "demos", runs / "tabletop_object"
    archive_runs.restore(dest, runs)
    assert (cache / snapshot.name).read_bytes() == snapshot.read_bytes()
    results = _run("er", "smoke", [], demos, grid / "er" / "default" / "seed0", cache)
    assert results["first_stage_shared"] is True
    assert _differs_from_golden(results, "smoke_er") == []
