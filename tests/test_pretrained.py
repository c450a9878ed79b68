"""Policy folders that stand alone: what a run writes, the round trip, bad folders, the doc's example."""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from spread.benchmarks import get_benchmark
from spread.models import PolicyConfig, PretrainedPolicy, PretrainedPolicyError, ResNetTPolicy
from spread.models.text import task_embeddings
from spread.training import resolve_config, run_training
from spread.training.checkpoint import load_policy, stage_policy_dir
from spread.training.config import load_run_config

torch.set_num_threads(1)
BENCH = "tabletop_object"
DOC = Path(__file__).parents[1] / "docs" / "data_and_evaluation.md"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "er"
    demos = tmp_path_factory.mktemp("demos")
    run_training(BENCH, "er", 0, out, "smoke", [f"data.demo_dir={demos}", "policy.text_norm=suite"])
    return out


@pytest.fixture
def saved(tmp_path):
    """A freshly initialised tiny policy saved for tabletop_object, with made-up embeddings."""
    bench = get_benchmark(BENCH)
    policy = ResNetTPolicy(PolicyConfig.tiny(joint_dim=4, gripper_dim=2, text_dim=8, image_size=16))
    embeddings = torch.randn(bench.n_tasks, 8)
    folder = policy.save_pretrained(
        tmp_path / "policy",
        benchmark=BENCH,
        tasks=bench.tasks,
        task_embeddings=embeddings,
        text_encoder="minilm",
        text_norm="none",
    )
    return folder, policy, embeddings


def test_a_finished_run_writes_its_policy_folder(run_dir):
    loaded = PretrainedPolicy.from_pretrained(run_dir / "policy")
    final = load_policy(stage_policy_dir(run_dir, 1))
    assert all(
        torch.equal(a, b) for a, b in zip(loaded.policy.state_dict().values(), final.state_dict().values())
    )
    # every task's embedding, those of the learnt tasks the very vectors training fed
    cfg = load_run_config(run_dir)
    bench = get_benchmark(BENCH)
    assert torch.equal(loaded.task_embeddings, task_embeddings(cfg, bench, range(bench.n_tasks)))
    assert [t.language for t in loaded.tasks] == [t.language for t in bench.tasks]
    training = loaded.meta["training"]
    results = json.loads((run_dir / "results.json").read_text())
    assert (
        training["success_matrix"] == results["success_matrix"]
        and training["auc"] == results["metrics"]["auc"]
    )
    # the command makes this very run
    words = shlex.split(training["command"])
    args = dict(zip(words[2:12:2], words[3:12:2]))
    again = resolve_config(
        args["--benchmark"], args["--algo"], int(args["--seed"]), args["--preset"], words[12:]
    )
    assert again.to_dict() == cfg.to_dict() and args["--out"] == str(run_dir)
    card = (run_dir / "policy" / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: spread") and "## Success matrix (%)" in card
    assert "| FWT | NBT | AUC |" in card and training["command"] in card


def test_the_doc_example_runs_on_a_runs_folder(run_dir, capsys):
    code = re.search(
        r"## Use a saved policy from Python\n.*?```python\n(.*?)```", DOC.read_text(), re.S
    ).group(1)
    assert '"runs/er0/policy"' in code
    exec(compile(code.replace('"runs/er0/policy"', repr(str(run_dir / "policy"))), str(DOC), "exec"), {})
    assert re.fullmatch(r"success: (True|False)\n", capsys.readouterr().out)


def test_save_then_load_gives_the_same_policy_and_embeddings(saved, tmp_path):
    folder, policy, embeddings = saved
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    loaded = PretrainedPolicy.from_pretrained(str(folder))
    assert loaded.config == policy.config and not loaded.policy.training
    assert all(
        torch.equal(a, b) for a, b in zip(loaded.policy.state_dict().values(), policy.state_dict().values())
    )
    assert torch.equal(loaded.task_embeddings, embeddings)  # float32 through JSON, exactly
    assert torch.equal(loaded.embedding(3), embeddings[3]) and loaded.benchmark == BENCH
    meta = json.loads((folder / "config.json").read_text())
    assert meta["observation"]["joint_states"] == {"shape": [4], "dtype": "float32"}
    assert meta["action"]["shape"] == [7] and "training" not in meta
    assert isinstance(ResNetTPolicy.from_pretrained(folder), ResNetTPolicy)
    # saved again from what was loaded: the same folder
    again = loaded.save_pretrained(tmp_path / "again")
    assert all(
        (again / name).read_bytes() == (folder / name).read_bytes() for name in ("config.json", "README.md")
    )


def _rewrite_config(folder: Path, change) -> None:
    meta = json.loads((folder / "config.json").read_text())
    change(meta)
    (folder / "config.json").write_text(json.dumps(meta))


def _other_weights(folder: Path) -> None:
    other = ResNetTPolicy(PolicyConfig.tiny(joint_dim=7, gripper_dim=2, text_dim=8, image_size=16))
    save_file(other.state_dict(), folder / "model.safetensors")


BAD = {
    "no config": (lambda f: (f / "config.json").unlink(), "no config.json"),
    "no weights": (lambda f: (f / "model.safetensors").unlink(), "no model.safetensors"),
    "garbage config": (lambda f: (f / "config.json").write_text("{not json"), "unreadable"),
    "config of another shape": (lambda f: (f / "config.json").write_text("[1, 2]"), "not a spread policy"),
    "unknown policy key": (
        lambda f: _rewrite_config(f, lambda m: m["policy"].update(width=3)),
        "unknown PolicyConfig keys",
    ),
    "short embedding": (
        lambda f: _rewrite_config(f, lambda m: m["tasks"][2].update(embedding=[0.0])),
        r"tasks\[2\].*8 finite numbers",
    ),
    "no tasks": (lambda f: _rewrite_config(f, lambda m: m.pop("tasks")), "'tasks' must be of type list"),
    "weights of another policy": (
        _other_weights,
        r"does not fit .*joint_encoder.*\(16, 7\), expected \(16, 4\)",
    ),
    "truncated weights": (
        lambda f: (f / "model.safetensors").write_bytes((f / "model.safetensors").read_bytes()[:100]),
        "unreadable weights",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_folder_is_one_clear_line(saved, case):
    folder = saved[0]
    spoil, message = BAD[case]
    spoil(folder)
    with pytest.raises(PretrainedPolicyError, match=message) as error:
        PretrainedPolicy.from_pretrained(folder)
    assert "\n" not in str(error.value)


def test_a_hub_id_that_cannot_be_fetched_or_a_missing_folder_is_one_clear_line(tmp_path):
    with pytest.raises(PretrainedPolicyError, match="cannot be fetched from the Hugging Face Hub") as error:
        ResNetTPolicy.from_pretrained("spread-lil/no-such-policy")  # no hub is reachable from the tests
    assert "\n" not in str(error.value)
    with pytest.raises(
        PretrainedPolicyError, match=r"/gone/policy: no such policy folder \(nor a Hugging Face"
    ):
        ResNetTPolicy.from_pretrained(tmp_path / "gone" / "policy")


def test_spread_eval_takes_the_policy_folder_copied_anywhere(run_dir, tmp_path, capsys):
    """The folder alone evaluates as the run folder does (same states, seeds, embeddings, weights)."""
    from spread.cli import main

    copy = tmp_path / "elsewhere" / "policy"
    shutil.copytree(run_dir / "policy", copy)
    args = ["--episodes", "2", "--workers", "0", "--no-progress"]
    assert main(["eval", str(copy), "--out", str(tmp_path / "a"), *args]) == 0
    assert main(["eval", str(run_dir), "--out", str(tmp_path / "b"), *args]) == 0
    a, b = (json.loads((tmp_path / name / "eval.json").read_text()) for name in "ab")
    assert [t["successes"] for t in a["tasks"]] == [t["successes"] for t in b["tasks"]]
    assert a["policy_sha256"] == b["policy_sha256"] and len(a["tasks"]) == 2
    meta = json.loads((copy / "config.json").read_text())
    del meta["training"]
    (copy / "config.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["eval", str(copy), "--out", str(tmp_path / "c"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert "names no training run" in err and "\n" not in err


def test_a_changed_eval_json_is_named_and_left_out(run_dir, tmp_path, capsys):
    """eval.json carries the digest of its content: a resume into it and the report refuse a changed one."""
    from spread.cli import main
    from spread.integrity import digest_matches
    from spread.report.evaluations import run_evaluations

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    args = ["--episodes", "1", "--workers", "0", "--no-progress", "--tasks", "0"]
    assert main(["eval", str(run), "--out", str(run / "eval" / "one"), *args]) == 0
    path = run / "eval" / "one" / "eval.json"
    record = json.loads(path.read_text())
    assert digest_matches(record) and len(run_evaluations(run)[0]) == 1
    record["tasks"][0]["successes"] = [True]  # a plausible edit
    path.write_text(json.dumps(record))
    found, notes = run_evaluations(run)
    assert found == [] and "changed after it was written" in notes[0]
    capsys.readouterr()
    assert main(["eval", str(run), "--out", str(run / "eval" / "one"), *args]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after the text encoder's load bar
    assert last.startswith("spread eval: error: ") and "changed after it was written" in last
