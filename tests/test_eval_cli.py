"""`spread eval`: a saved policy re-evaluated as its trainer did, held-out states, refusals, videos."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import spread.evaluation
import spread.evaluation.rollout
from spread.benchmarks import get_benchmark
from spread.cli import main
from spread.commands.eval import heldout_init_ids
from spread.results import new_results, write_results
from spread.training.checkpoint import save_policy, stage_policy_dir
from spread.training.config import load_run_config, resolve_config
from spread.training.seeding import matrix_eval_seed
from spread.training.trainer import run_training

torch.set_num_threads(1)
BENCH = "tabletop_object"
TOP_KEYS = {
    "schema_version", "status", "benchmark", "policy", "run_dir", "run_benchmark", "algo", "run_seed",
    "stage", "init_states", "max_steps", "settle_steps", "image_size", "workers", "device", "text_encoder",
    "text_norm", "policy_config", "run_config", "tasks", "success_rate", "versions", "wall_s",
}  # fmt: skip
TASK_KEYS = {
    "index", "name", "language", "position", "seed", "init_state_ids", "successes", "lengths",
    "success_rate", "matrix_success", "wall_s",
}  # fmt: skip


class EvaluateSpy:
    """Wraps ``spread.evaluation.rollout.evaluate``: records each call's task, init states, seed,
    outcomes and a digest of every action the policy took, so two evaluations compare episode by episode."""

    def __init__(self, real):
        self.real, self.calls = real, []

    def __call__(self, policy_fn, bench, task_index, init_state_ids=None, *args, seed=0, **kwargs):
        digest = hashlib.sha256()

        class Tap:
            def reset(self):
                getattr(policy_fn, "reset", lambda: None)()

            def __call__(self, batch):
                actions = policy_fn(batch)
                digest.update(np.asarray(actions, dtype=np.float32).tobytes())
                return actions

        result = self.real(Tap(), bench, task_index, init_state_ids, *args, seed=seed, **kwargs)
        self.calls.append(
            {"task": task_index, "ids": result.init_state_ids, "seed": seed, "digest": digest.hexdigest(),
             "successes": result.successes, "lengths": result.lengths}
        )  # fmt: skip
        return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """An ER smoke run (suite-standardized embeddings, so the command must standardize as it did)."""
    root = tmp_path_factory.mktemp("eval")
    run_dir = root / "run"
    spy = EvaluateSpy(spread.evaluation.rollout.evaluate)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(spread.evaluation.rollout, "evaluate", spy)
        results = run_training(
            BENCH, "er", 0, run_dir, "smoke", [f"data.demo_dir={root / 'demos'}", "policy.text_norm=suite"]
        )
    return run_dir, results, spy.calls


@pytest.fixture
def spy(monkeypatch):
    spy = EvaluateSpy(spread.evaluation.rollout.evaluate)
    monkeypatch.setattr(spread.evaluation.rollout, "evaluate", spy)
    return spy


def eval_json(out) -> dict:
    return json.loads((out / "eval.json").read_text())


def same_episodes(call: dict, trainer_calls: list[dict]) -> bool:
    matches = [c for c in trainer_calls if (c["task"], c["seed"]) == (call["task"], call["seed"])]
    return len(matches) == 1 and matches[0] == call


def test_run_folder_replays_the_success_matrix_row(trained, spy, tmp_path, capsys):
    run_dir, results, trainer_calls = trained
    out = tmp_path / "eval"
    assert main(["eval", str(run_dir), "--benchmark", BENCH, "--out", str(out)]) == 0
    record = eval_json(out)
    assert TOP_KEYS <= set(record) and record["status"] == "complete"
    last = len(results["stages"]) - 1
    assert record["stage"] == last and record["policy"] == str(stage_policy_dir(run_dir, last).resolve())
    saved_config = json.loads((stage_policy_dir(run_dir, last) / "config.json").read_text())
    assert record["policy_config"] == saved_config and record["run_config"] == results["config"]
    assert record["versions"]["spread"] == spread.__version__ and record["text_norm"] == "suite"
    assert [t["index"] for t in record["tasks"]] == results["task_order"]
    cfg = load_run_config(run_dir)
    for position, (task, call) in enumerate(zip(record["tasks"], spy.calls)):
        assert TASK_KEYS <= set(task) and task["position"] == position
        assert task["language"] == results["tasks"][position]["language"]
        assert task["seed"] == matrix_eval_seed(cfg.seed, position, last)
        assert task["init_state_ids"] == list(range(cfg.eval.n_episodes))  # the official test states
        assert task["successes"] == call["successes"] and task["lengths"] == call["lengths"]
        assert task["success_rate"] == task["matrix_success"] == results["success_matrix"][last][position]
        # the trainer's own evaluation, action for action (same policy, embedding, states and seeds)
        assert same_episodes(call, trainer_calls)
    err = capsys.readouterr().err
    assert "task 0 (" in err  # a line (and a bar) per task


def test_stage_folder_and_a_task_subset(trained, spy, tmp_path):
    run_dir, results, trainer_calls = trained
    for stage, task in ((0, 0), (1, 1)):
        out = tmp_path / f"stage{stage}"
        policy = stage_policy_dir(run_dir, stage)
        assert main(["eval", str(policy), "--tasks", str(task), "--out", str(out), "--no-progress"]) == 0
        (entry,) = eval_json(out)["tasks"]
        assert eval_json(out)["stage"] == stage and entry["index"] == task
        assert entry["success_rate"] == results["success_matrix"][stage][task]
        # one task alone is still embedded over the whole suite (policy.text_norm=suite), as in training
        assert same_episodes(spy.calls[-1], trainer_calls)


def test_heldout_states_are_never_official_nor_selection_ones(trained, tmp_path):
    run_dir, _, _ = trained
    out = tmp_path / "heldout"
    assert main(["eval", str(run_dir), "--init-states", "heldout", "--out", str(out), "--no-progress"]) == 0
    cfg = load_run_config(run_dir)
    n_init = 50
    for task in eval_json(out)["tasks"]:
        ids = task["init_state_ids"]
        assert len(ids) == cfg.eval.n_episodes and not set(ids) & set(range(cfg.eval.n_episodes))
        assert ids == list(range(n_init - len(ids), n_init))  # the same ones on every call
        assert task["matrix_success"] is None
    from spread.benchmarks import get_benchmark

    bench = get_benchmark(BENCH)
    cfg.eval.model_selection = "heldout"  # a run that selected on the last states: those are used too
    assert heldout_init_ids(cfg, bench, 0, 3) == [46, 47, 48]
    assert not set(heldout_init_ids(cfg, bench, 0, 3)) & {49, *range(cfg.eval.n_episodes)}


def test_explicit_ids_and_bad_requests(trained, tmp_path, capsys):
    run_dir, _, _ = trained
    out = tmp_path / "ids"
    assert main(["eval", str(run_dir), "--init-states", "5-7", "--tasks", "1", "--out", str(out),
                 "--no-progress", "--max-steps", "3"]) == 0  # fmt: skip
    (entry,) = eval_json(out)["tasks"]
    assert entry["init_state_ids"] == [5, 6, 7] and entry["lengths"] == [3, 3, 3]
    capsys.readouterr()
    for args, words in (
        (["--init-states", "heldout", "--episodes", "49"], "ask for --episodes 48 or fewer"),
        (["--init-states", "0-1", "--episodes", "2"], "--episodes goes with"),
        (["--init-states", "40-60"], "init states 0..49"),
        (["--tasks", "12"], "tasks 0..9"),
        (["--benchmark", "tabletop_nope"], "unknown benchmark"),
    ):
        assert main(["eval", str(run_dir), "--out", str(tmp_path / "bad"), *args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("spread eval: error: ") and words in err[0], err
    assert not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit) as exit_:
        main(["eval", str(run_dir), "--init-states", "7-5"])
    assert exit_.value.code == 2


def fabricated_run(run_dir, root, **changes):
    """A copy of ``run_dir``'s records with a fresh policy whose PolicyConfig differs by ``changes``."""
    from spread.models import PolicyConfig, ResNetTPolicy

    fake = root / "fake"
    fake.mkdir()
    for name in ("config.json", "results.json"):
        shutil.copy(run_dir / name, fake / name)
    config = json.loads((stage_policy_dir(run_dir, 1) / "config.json").read_text())
    save_policy(stage_policy_dir(fake, 1), ResNetTPolicy(PolicyConfig.from_dict({**config, **changes})))
    return fake


def test_a_changed_results_file_is_refused_in_one_line(trained, tmp_path, capsys):
    """eval reads the run's results.json as the report does: its digest vouches for the task stream."""
    fake = tmp_path / "edited"
    shutil.copytree(trained[0], fake)
    results = json.loads((fake / "results.json").read_text())
    results["task_order"] = results["task_order"][::-1]  # a hand edit that keeps the schema
    (fake / "results.json").write_text(json.dumps(results))
    assert main(["eval", str(fake), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not match its digest" in err[0] and "results.json" in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "changes, named",
    [
        ({"joint_dim": 7}, "joint_states is 4, the policy takes 7"),
        ({"image_size": 48}, "agentview_rgb and eye_in_hand_rgb are 32x32x3 at the run's data.image_size=32, "
                             "the policy takes 48x48x3"),
        ({"text_dim": 768}, "the language embedding (minilm) has 384 values, the policy takes 768"),
    ],
)  # fmt: skip
def test_a_policy_that_does_not_fit_is_refused_in_one_line(trained, tmp_path, capsys, changes, named):
    fake = fabricated_run(trained[0], tmp_path, **changes)
    assert main(["eval", str(fake), "--out", str(tmp_path / "out")]) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "Loading weights" not in line]
    assert err == [f"spread eval: error: the policy (trained on {BENCH}) does not fit {BENCH}: {named}"]
    assert not (tmp_path / "out").exists()


def test_without_its_run_config_a_policy_is_refused(trained, tmp_path, capsys):
    run_dir, _, _ = trained
    bare = tmp_path / "bare"
    shutil.copytree(stage_policy_dir(run_dir, 1), bare)
    no_config = tmp_path / "run_copy"
    shutil.copytree(run_dir / "policies", no_config / "policies")
    for path in (bare, no_config, stage_policy_dir(no_config, 1)):
        assert main(["eval", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "config.json" in err[0] and "policy.text_norm" in err[0], err
    packnet = tmp_path / "packnet"
    shutil.copytree(run_dir, packnet, ignore=shutil.ignore_patterns("checkpoints"))
    config = json.loads((packnet / "config.json").read_text())
    del config["content_sha256"]  # edited by hand: as a file without a digest, not refused as changed
    config["algo"]["name"] = "packnet"
    (packnet / "config.json").write_text(json.dumps(config))
    assert main(["eval", str(packnet)]) == 2
    assert "PackNet: a weight mask" in capsys.readouterr().err


def test_videos_of_a_success_and_a_failure(trained, tmp_path, monkeypatch):
    """The env is made to succeed from init state 0 at its 3rd step only, so both outcomes occur."""
    from spread.benchmarks.tabletop.env import TabletopEnv

    reset = TabletopEnv.reset

    def remember_init(self, *, seed=None, options=None):
        self.test_init = (options or {}).get("init_state")
        return reset(self, seed=seed, options=options)

    monkeypatch.setattr(TabletopEnv, "reset", remember_init)
    monkeypatch.setattr(
        TabletopEnv, "success", lambda self: getattr(self, "test_init", None) == 0 and self._steps >= 3
    )
    out = tmp_path / "videos"
    args = ["--init-states", "0-1", "--tasks", "0", "--max-steps", "5", "--videos", "--no-progress"]
    assert main(["eval", str(trained[0]), "--out", str(out), "--workers", "0", *args]) == 0
    (entry,) = eval_json(out)["tasks"]
    assert entry["successes"] == [True, False] and entry["lengths"] == [3, 5]  # ends at the first success
    assert entry["videos"] == [
        {"outcome": "success", "init_state": 0, "file": "videos/task0_success_init0.mp4"},
        {"outcome": "failure", "init_state": 1, "file": "videos/task0_failure_init1.mp4"},
    ]
    import imageio.v2 as imageio

    for film in entry["videos"]:
        with imageio.get_reader(out / film["file"]) as reader:
            assert reader.get_data(0).shape == (128, 128, 3)  # films are watchable whatever the policy saw


def test_worker_processes_give_the_in_process_episodes(trained, spy, tmp_path):
    run_dir, _, trainer_calls = trained
    out = tmp_path / "workers"
    assert main(["eval", str(run_dir), "--workers", "2", "--out", str(out), "--no-progress"]) == 0
    record = eval_json(out)
    assert record["workers"] == 2
    for task, call in zip(record["tasks"], spy.calls):
        trainer = next(c for c in trainer_calls if (c["task"], c["seed"]) == (call["task"], call["seed"]))
        assert task["successes"] == trainer["successes"] and task["lengths"] == trainer["lengths"]


def test_the_policy_runs_at_one_torch_thread_unless_told(trained, tmp_path, monkeypatch):
    # torch's default (a thread per core) took 122 s instead of 15 beside two training runs
    run_dir = trained[0]
    seen = []
    real = spread.evaluation.rollout.evaluate

    def evaluate(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(spread.evaluation.rollout, "evaluate", evaluate)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        for out, threads in (("a", []), ("b", ["--threads", "2"])):
            args = ["--tasks", "0", *threads, "--out", str(tmp_path / out), "--no-progress"]
            assert main(["eval", str(run_dir), *args]) == 0
        assert seen == [1, 2]  # the default, then --threads 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.libero
@pytest.mark.slow
def test_a_tabletop_policy_is_refused_on_libero(trained, tmp_path, capsys):
    pytest.importorskip("libero")
    assert main(["eval", str(trained[0]), "--benchmark", "libero_object", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (
        "spread eval: error: the policy (trained on tabletop_object) does not fit libero_object: "
        "joint_states is 7, the policy takes 4"
    )


@pytest.mark.libero
@pytest.mark.slow
def test_a_libero_policy_runs_on_libero(tmp_path):
    """An untrained policy of LIBERO's shapes in a fabricated smoke run: the LIBERO path end to end."""
    pytest.importorskip("libero")
    from spread.models import ResNetTPolicy
    from spread.training import resolve_config
    from spread.training.trainer import build_policy_config

    cfg = resolve_config("libero_object", "er", 0, "smoke", [])
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    bench = get_benchmark("libero_object")
    tasks = [{"index": k, "name": bench.task(k).name, "language": bench.task(k).language} for k in (0, 1)]
    results = new_results(benchmark="libero_object", algo="er", seed=0, preset="smoke",
                          protocol={"name": "sequential"}, model_selection="official", config=cfg.to_dict(),
                          tasks=tasks, task_order=[0, 1], stages=[[0], [1]], versions={})  # fmt: skip
    write_results(run_dir / "results.json", results)
    save_policy(stage_policy_dir(run_dir, 0), ResNetTPolicy(build_policy_config(cfg, 7, 2, 384)))
    out = tmp_path / "eval"
    args = ["--init-states", "3", "--max-steps", "3", "--videos", "--no-progress", "--out", str(out)]
    assert main(["eval", str(run_dir), *args]) == 0
    record = eval_json(out)
    assert record["benchmark"] == "libero_object" and record["settle_steps"] == 5 and record["max_steps"] == 3
    (entry,) = record["tasks"]
    assert entry["index"] == 0 and entry["init_state_ids"] == [3] and entry["lengths"] == [3]
    assert (out / entry["videos"][0]["file"]).stat().st_size > 0


class Interrupt(Exception):
    pass


def run_with_config(root: Path, config) -> Path:
    """A run folder whose config.json is ``config`` (text as it is, a dict as JSON); its policy file
    is never read, the config is refused first."""
    run_dir = root / "run"
    stage_policy_dir(run_dir, 0).mkdir(parents=True)
    (stage_policy_dir(run_dir, 0) / "model.safetensors").touch()
    (run_dir / "config.json").write_text(config if isinstance(config, str) else json.dumps(config))
    return run_dir


def edited_config(**sections) -> dict:
    config = resolve_config(BENCH, "er", 0, "smoke").to_dict()
    for name, value in sections.items():
        config[name] = {**config[name], **value} if isinstance(value, dict) else value
    return config


@pytest.mark.parametrize(
    "config, named",
    [
        ('{"seed": 0,', "not a readable JSON file (Expecting property name"),
        ("[1, 2]", "expected a mapping of config sections, got list"),
        (edited_config(eval={"n_episodes": -5}), "eval.n_episodes=-5 is out of range; valid range [1"),
        (edited_config(data={"seq_len": -1}), "data.seq_len=-1 is out of range; valid range [1"),
        (edited_config(benchmark="tabletop_nope"), "benchmark='tabletop_nope' is not valid; choose from"),
        (edited_config(policy={"text_encoder": "bogus"}), "policy.text_encoder='bogus' is not valid; choose"),
        (edited_config(eval={"n_envs": "2"}), "eval.n_envs='2': expected a value of type int"),
    ],
)  # fmt: skip
def test_a_run_config_that_cannot_be_used_is_one_line_naming_it(tmp_path, capsys, config, named):
    run_dir = run_with_config(tmp_path, config)
    assert main(["eval", str(run_dir), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    (err,) = error_lines(capsys)
    assert err.startswith(f"spread eval: error: {run_dir / 'config.json'}: ") and named in err, err
    assert not (tmp_path / "out").exists()


def test_negative_workers_are_refused(tmp_path, capsys):
    run_dir = run_with_config(tmp_path, edited_config())
    with pytest.raises(SystemExit) as exit_:
        main(["eval", str(run_dir), "--workers", "-1"])
    assert exit_.value.code == 2 and "argument --workers: must be >= 0; got -1" in capsys.readouterr().err


@pytest.mark.parametrize(
    "value, message", [("0", "must be >= 1; got 0"), ("two", "'two' is not a whole number")]
)
def test_threads_below_one_or_not_a_number_are_refused(tmp_path, capsys, value, message):
    run_dir = run_with_config(tmp_path, edited_config())
    with pytest.raises(SystemExit) as exit_:
        main(["eval", str(run_dir), "--threads", value])
    assert exit_.value.code == 2 and f"argument --threads: {message}" in capsys.readouterr().err


def test_an_out_that_is_a_file_is_refused_in_one_line(trained, tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("not a folder")
    for out, named in ((file, f"{file} is a file"), (file / "eval", f"lies under {file}, which is a file")):
        assert main(["eval", str(trained[0]), "--out", str(out), "--no-progress"]) == 2
        (err,) = error_lines(capsys)
        assert err.startswith("spread eval: error: ") and named in err, err
    assert file.read_text() == "not a folder"


@pytest.mark.parametrize("finished", [0, 1])
def test_a_stop_by_a_signal_says_what_was_kept(trained, tmp_path, monkeypatch, capsys, finished):
    import os
    import signal

    real, calls = spread.evaluation.rollout.evaluate, []

    def signalled_after_tasks(*a, **k):
        if len(calls) == finished:
            os.kill(os.getpid(), signal.SIGTERM)  # raises here, as in the middle of an episode
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(spread.evaluation.rollout, "evaluate", signalled_after_tasks)
    out = tmp_path / "out"
    argv = ["eval", str(trained[0]), "--workers", "0", "--max-steps", "3", "--no-progress", "--out", str(out)]
    assert main(argv) == 128 + signal.SIGTERM
    (err,) = error_lines(capsys)
    if finished:
        assert err == (
            f"spread eval: stopped by SIGTERM; the 1 finished task(s) are in {out / 'eval.json'}; the same "
            "command resumes with the next task"
        )
        assert len(eval_json(out)["tasks"]) == 1
    else:
        assert err == (
            "spread eval: stopped by SIGTERM; no task had finished, so nothing was kept; the same command "
            "starts the evaluation again"
        )
        assert not (out / "eval.json").exists()


def episodes(record: dict) -> list[dict]:
    return [{k: v for k, v in task.items() if k != "wall_s"} for task in record["tasks"]]


def error_lines(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.strip().splitlines() if "Loading weights" not in line]


def test_an_interrupted_evaluation_resumes_after_its_last_finished_task(trained, spy, tmp_path, monkeypatch):
    run_dir, _, _ = trained
    args = ["eval", str(run_dir), "--workers", "0", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "straight")]) == 0
    straight = eval_json(tmp_path / "straight")
    assert straight["tasks_resumed"] == 0 and len(straight["tasks"]) == 2

    out, calls = tmp_path / "cut", len(spy.calls)

    def cut_after_one_task(*a, **k):
        if len(spy.calls) > calls:
            raise Interrupt("the machine went")
        return spy(*a, **k)

    monkeypatch.setattr(spread.evaluation.rollout, "evaluate", cut_after_one_task)
    with pytest.raises(Interrupt):
        main([*args, "--out", str(out)])
    kept = eval_json(out)
    assert kept["status"] == "running" and episodes(kept) == episodes(straight)[:1]

    monkeypatch.setattr(spread.evaluation.rollout, "evaluate", spy)
    calls = len(spy.calls)
    assert main([*args, "--out", str(out)]) == 0
    resumed = eval_json(out)
    assert [c["task"] for c in spy.calls[calls:]] == [straight["tasks"][1]["index"]]  # only what was left
    assert resumed["status"] == "complete" and resumed["tasks_resumed"] == 1
    assert resumed["tasks"][0] == kept["tasks"][0]  # kept as written
    assert episodes(resumed) == episodes(straight) and resumed["success_rate"] == straight["success_rate"]
    calls = len(spy.calls)
    assert main([*args, "--out", str(out)]) == 0  # complete: nothing to evaluate again
    assert len(spy.calls) == calls and eval_json(out)["tasks"] == resumed["tasks"]


def test_another_evaluation_or_a_damaged_one_in_the_folder_is_refused_and_kept(trained, tmp_path, capsys):
    run_dir, _, _ = trained
    out = tmp_path / "out"
    base = ["eval", str(run_dir), "--workers", "0", "--no-progress", "--tasks", "0", "--out", str(out)]
    assert main([*base, "--max-steps", "3"]) == 0
    before = (out / "eval.json").read_bytes()
    capsys.readouterr()
    assert main([*base, "--max-steps", "4", "--init-states", "heldout"]) == 2
    (err,) = error_lines(capsys)
    assert "holds another evaluation (it differs in init_states, max_steps)" in err
    assert (out / "eval.json").read_bytes() == before
    (out / "eval.json").write_text('{"tasks": [')  # cut off mid-write by something else
    assert main([*base, "--max-steps", "3"]) == 2
    (err,) = error_lines(capsys)
    assert "eval.json is not a readable eval.json" in err and (out / "eval.json").read_text() == '{"tasks": ['


def test_a_second_evaluation_into_the_same_folder_stops_at_once(trained, tmp_path, capsys):
    from spread.training.run_lock import RunLock

    out = tmp_path / "out"
    with RunLock(out):  # another `spread eval` (or run) holds the folder
        assert main(["eval", str(trained[0]), "--workers", "0", "--no-progress", "--out", str(out)]) == 2
    (err,) = error_lines(capsys)
    assert "is in use by another run" in err and not (out / "eval.json").exists()


def _running(pid: int) -> bool:
    """Alive and not a zombie (this container's init may leave exited children unreaped a while)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigterm_stops_at_once_keeps_the_finished_tasks_and_leaves_no_worker(trained, tmp_path):
    """What the end of a session does to a LIBERO evaluation: one line, exit 143, workers gone."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "stopped"
    what = ["--init-states", "0-19", "--max-steps", "100", "--no-progress"]
    command = [sys.executable, "-m", "spread.cli", "eval", str(trained[0]), "--out", str(out), "--workers=2"]
    child = subprocess.Popen(
        [*command, *what], stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    deadline = time.monotonic() + 300
    while not ((out / "eval.json").exists() and eval_json(out)["tasks"]):
        assert child.poll() is None and time.monotonic() < deadline, "no task was ever finished"
        time.sleep(0.2)
    workers = [int(p) for p in subprocess.run(["pgrep", "-P", str(child.pid)], capture_output=True,
                                              text=True).stdout.split()]  # fmt: skip
    child.send_signal(signal.SIGTERM)
    err = child.communicate(timeout=60)[1]
    lines = [line for line in err.strip().splitlines() if "Loading weights" not in line]
    assert child.returncode == 128 + signal.SIGTERM
    assert lines[-1].startswith(f"spread eval: stopped by SIGTERM; the 1 finished task(s) are in {out}")
    kept = eval_json(out)
    assert kept["status"] == "running" and len(kept["tasks"]) == 1
    time.sleep(1)
    assert workers and not [pid for pid in workers if _running(pid)], "a worker outlived it"
    assert main(["eval", str(trained[0]), "--out", str(out), "--workers", "0", *what]) == 0
    resumed = eval_json(out)
    assert resumed["status"] == "complete" and resumed["tasks_resumed"] == 1 and len(resumed["tasks"]) == 2
