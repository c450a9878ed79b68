"""BUDS' and LOTUS's hierarchical policy as a saved policy: its folders, and what a run saves of it.

A BUDS or LOTUS run acts through its skills and meta-controller, never through the trainer's flat
ResNet-T: that hierarchical policy is what policies/stage_<k> and RUN/policy hold, what `spread
eval` and the report's videos act with, and `spread eval` repeats the trainer's episodes with it.
"""

from __future__ import annotations

import copy
import json
import shutil

import numpy as np
import pytest
import torch

import spread.evaluation.rollout
from spread.benchmarks import get_benchmark
from spread.cli import main
from spread.evaluation.policy_runner import PolicyRunner, evaluate_seeded
from spread.models import PolicyConfig, PretrainedPolicy, PretrainedPolicyError, ResNetTPolicy
from spread.skills.policies import HierarchicalPolicy, MetaController
from spread.training import run_training
from spread.training.checkpoint import CheckpointError, load_policy, save_policy, stage_policy_dir
from spread.training.seeding import matrix_eval_seed
from spread.training.trainer import Trainer
from test_eval_cli import EvaluateSpy, eval_json, same_episodes
from test_pretrained import BAD

torch.set_num_threads(1)
BENCH = "tabletop_object"
FAST_SKILLS = ["algo.skill_epochs=1", "algo.skill_steps_per_epoch=1", "device.num_threads=1"]


def same_state(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    x, y = a.state_dict(), b.state_dict()
    return x.keys() == y.keys() and all(torch.equal(x[k].cpu(), y[k].cpu()) for k in x)


# ----------------------------------------------------------------------------------- the folder


def hierarchical(n_skills: int = 2, meta_every: int = 3) -> HierarchicalPolicy:
    from spread.skills.policies import HierarchicalConfig

    base = PolicyConfig.tiny(joint_dim=4, gripper_dim=2, text_dim=8, image_size=16, seq_len=3)
    policy = HierarchicalPolicy(HierarchicalConfig(base, n_skills=n_skills, meta_every=meta_every))
    policy.meta.set_skills(n_skills)
    return policy.eval()


def save_both(policy, folder):
    """The policy as a folder that stands alone (folder/policy) and as a stage folder (folder/stage)."""
    bench = get_benchmark(BENCH)
    embeddings = torch.randn(bench.n_tasks, policy.config.text_dim)
    policy.save_pretrained(
        folder / "policy", benchmark=BENCH, tasks=bench.tasks, task_embeddings=embeddings,
        text_encoder="minilm", text_norm="none",
    )  # fmt: skip
    save_policy(folder / "stage", policy)
    return folder / "policy", folder / "stage"


def observations(n: int, config, rng) -> dict:
    size = config.image_size
    return {
        "agentview_rgb": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        "eye_in_hand_rgb": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        "joint_states": rng.normal(size=(n, config.joint_dim)).astype(np.float32),
        "gripper_states": rng.normal(size=(n, config.gripper_dim)).astype(np.float32),
    }


def rollout_actions(policy, embedding, steps: int = 7) -> np.ndarray:
    """Two episodes side by side, as an evaluation drives a policy (per-episode draws)."""
    runner = PolicyRunner(policy, embedding, policy.config.seq_len, seed=5)
    runner.reset()
    rng = np.random.default_rng(0)
    actions = []
    for step in range(steps):
        batch = observations(2, policy.config, rng)
        actions.append(runner({**batch, "episode": [0, 1], "init_state": [0, 1], "step": [step, step]}))
    return np.stack(actions)


def test_a_hierarchical_policy_folder_rebuilds_it_exactly(tmp_path):
    policy = hierarchical()
    folder, stage = save_both(policy, tmp_path)
    loaded = PretrainedPolicy.from_pretrained(folder)
    meta = json.loads((folder / "config.json").read_text())
    assert meta["policy_class"] == "HierarchicalPolicy" and meta["policy"]["n_skills"] == 2
    assert "hierarchical policy" in (folder / "README.md").read_text()
    stage_config = json.loads((stage / "config.json").read_text())
    assert stage_config == {"policy_class": "HierarchicalPolicy", **policy.config.to_dict()}
    again = [loaded.policy, HierarchicalPolicy.from_pretrained(folder), load_policy(stage)]
    embedding = loaded.embedding(0)
    expected = rollout_actions(policy, embedding)
    for other in again:
        assert isinstance(other, HierarchicalPolicy) and not other.training
        assert other.config == policy.config and same_state(other, policy)
        assert other.meta.skill_count == 2 and other.meta_every == 3
        np.testing.assert_array_equal(rollout_actions(other, embedding), expected)
    with pytest.raises(
        PretrainedPolicyError, match="holds a HierarchicalPolicy, not a ResNetTPolicy"
    ) as error:
        ResNetTPolicy.from_pretrained(folder)
    assert "\n" not in str(error.value)


def test_without_a_seed_an_actor_keeps_the_skill_through_its_episode(tmp_path, monkeypatch):
    """The meta-controller decides every meta_every steps of an episode, as in an evaluation, also
    for a caller stepping one env without per-episode seeds (``PretrainedPolicy.actor``)."""
    folder, _ = save_both(hierarchical(meta_every=3), tmp_path)
    loaded = PretrainedPolicy.from_pretrained(folder)
    predict, decided = MetaController.predict, []

    def counted(self, batch, generator=None):
        decided.append(len(batch["joint_states"][0]))  # the window the meta-controller saw
        return predict(self, batch, generator)

    monkeypatch.setattr(MetaController, "predict", counted)
    act = loaded.actor(task=0)
    rng = np.random.default_rng(1)
    for _ in range(7):
        obs = {key: value[0] for key, value in observations(1, loaded.config, rng).items()}
        assert act(obs).shape == (7,)
    assert decided == [1, 3, 3]  # steps 0, 3 and 6, over the episode's last seq_len steps
    act.reset()
    act(obs)
    assert decided[-1] == 1  # a new episode starts afresh


# bad folders the flat policy's tests make, but for the two that name a flat policy's keys
GENERIC_BAD = sorted(set(BAD) - {"unknown policy key", "weights of another policy"})


@pytest.mark.parametrize("case", GENERIC_BAD)
def test_a_bad_hierarchical_policy_folder_is_the_flat_ones_one_line(tmp_path, case):
    spoil, message = BAD[case]
    folder, _ = save_both(hierarchical(), tmp_path)
    spoil(folder)
    with pytest.raises(PretrainedPolicyError, match=message) as error:
        PretrainedPolicy.from_pretrained(folder)
    assert "\n" not in str(error.value)


STAGE_DAMAGE = {
    "no weights": lambda f: (f / "model.safetensors").unlink(),
    "no config": lambda f: (f / "config.json").unlink(),
    "truncated weights": lambda f: (f / "model.safetensors").write_bytes(
        (f / "model.safetensors").read_bytes()[:100]
    ),
    "garbage config": lambda f: (f / "config.json").write_text("{not json"),
}


@pytest.mark.parametrize("case", sorted(STAGE_DAMAGE))
def test_a_damaged_hierarchical_stage_folder_says_what_a_flat_one_says(tmp_path, case):
    lines = []
    for name, policy in (
        ("flat", ResNetTPolicy(hierarchical().config.base)),
        ("hierarchical", hierarchical()),
    ):
        folder = tmp_path / name / "policies" / "stage_0"
        save_policy(folder, policy)
        STAGE_DAMAGE[case](folder)
        with pytest.raises(CheckpointError) as error:
            load_policy(folder)
        lines.append(str(error.value).replace(str(tmp_path / name), "RUN"))
    assert lines[0] == lines[1] and "\n" not in lines[0]


def test_weights_of_another_skill_count_do_not_fit_in_one_line(tmp_path):
    folder, stage = save_both(hierarchical(n_skills=2), tmp_path)
    other, _ = save_both(hierarchical(n_skills=3), tmp_path / "other")
    misfit = r"does not fit the policy of config.json: tensors \d+ unexpected \(e.g. skills\.2\."
    for target, load, error_class in (
        (folder, PretrainedPolicy.from_pretrained, PretrainedPolicyError),
        (stage, load_policy, CheckpointError),
    ):
        shutil.copy(other / "model.safetensors", target / "model.safetensors")
        with pytest.raises(error_class, match=misfit) as error:
            load(target)
        assert "\n" not in str(error.value)


# ----------------------------------------------------------------------------------- a LOTUS run


@pytest.fixture(scope="module")
def lotus(tmp_path_factory):
    """A LOTUS smoke run, with the trainer's evaluations (EvaluateSpy) and the hierarchical policy
    its part held at the end of each stage (what that stage's evaluation acted with)."""
    root = tmp_path_factory.mktemp("lotus")
    spy, held = EvaluateSpy(spread.evaluation.rollout.evaluate), {}
    end_stage = Trainer._end_stage

    def ended(self, stage, best_state, best_epoch):
        end_stage(self, stage, best_state, best_epoch)
        held[stage] = copy.deepcopy(self.method.parts[0].policy)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(spread.evaluation.rollout, "evaluate", spy)
        patch.setattr(Trainer, "_end_stage", ended)
        results = run_training(
            BENCH, "lotus", 0, root / "run", "smoke", [*FAST_SKILLS, f"data.demo_dir={root / 'demos'}"]
        )
    return root / "run", results, spy.calls, held


@pytest.fixture
def spy(monkeypatch):
    spy = EvaluateSpy(spread.evaluation.rollout.evaluate)
    monkeypatch.setattr(spread.evaluation.rollout, "evaluate", spy)
    return spy


def test_the_run_saves_the_hierarchical_policy_it_evaluated(lotus):
    run_dir, results, _, held = lotus
    last = len(results["stages"]) - 1
    for stage, policy in held.items():
        saved = load_policy(stage_policy_dir(run_dir, stage))
        assert isinstance(saved, HierarchicalPolicy), type(saved).__name__
        assert saved.config == policy.config and same_state(saved, policy)
    assert held[last].config.n_skills >= held[0].config.n_skills >= 1
    final = PretrainedPolicy.from_pretrained(run_dir / "policy")
    assert isinstance(final.policy, HierarchicalPolicy) and same_state(final.policy, held[last])
    assert final.meta["training"]["success_matrix"] == results["success_matrix"]


def test_spread_eval_of_the_run_replays_its_success_matrix_row(lotus, spy, tmp_path):
    run_dir, results, trainer_calls, _ = lotus
    out = tmp_path / "eval"
    assert main(["eval", str(run_dir), "--out", str(out), "--no-progress"]) == 0
    record = eval_json(out)
    last = len(results["stages"]) - 1
    assert record["stage"] == last and record["policy_config"]["n_skills"] >= 1
    assert [t["index"] for t in record["tasks"]] == results["task_order"]
    for position, (task, call) in enumerate(zip(record["tasks"], spy.calls)):
        assert task["seed"] == matrix_eval_seed(0, position, last)
        assert task["success_rate"] == task["matrix_success"] == results["success_matrix"][last][position]
        assert same_episodes(call, trainer_calls)  # the trainer's episodes, action for action


def test_spread_eval_of_a_stage_folder_and_of_the_policy_folder_copied_elsewhere(lotus, spy, tmp_path):
    run_dir, results, trainer_calls, _ = lotus
    stage = stage_policy_dir(run_dir, 0)
    assert main(["eval", str(stage), "--out", str(tmp_path / "s0"), "--no-progress"]) == 0
    (entry,) = eval_json(tmp_path / "s0")["tasks"]  # the one task stage 0 had learnt
    assert entry["success_rate"] == entry["matrix_success"] == results["success_matrix"][0][0]
    assert same_episodes(spy.calls[-1], trainer_calls)
    copied = tmp_path / "elsewhere" / "policy"
    shutil.copytree(run_dir / "policy", copied)
    spy.calls.clear()
    assert main(["eval", str(copied), "--out", str(tmp_path / "copy"), "--no-progress"]) == 0
    record = eval_json(tmp_path / "copy")
    assert len(record["tasks"]) == len(results["task_order"]) == len(spy.calls)
    for task, call in zip(record["tasks"], spy.calls):
        assert task["success_rate"] == task["matrix_success"] and same_episodes(call, trainer_calls)


def test_report_videos_film_the_hierarchical_policy(lotus, spy, tmp_path):
    from spread.report.aggregate import Variant
    from spread.report.videos import write_videos
    from spread.results import read_results

    run_dir, results, _, held = lotus
    variant = Variant(BENCH, "lotus", {}, [read_results(run_dir / "results.json")])
    notes = write_videos([variant], tmp_path)
    folder = tmp_path / BENCH / "lotus"
    assert notes == [f"2 rollout videos of {variant.label} (seed 0) on {BENCH} in {folder}"]
    films = list(spy.calls)
    # each film is the first episode of the matrix's last row, acted by the policy the run held
    last, cfg = len(results["stages"]) - 1, json.loads((run_dir / "config.json").read_text())
    embeddings = PretrainedPolicy.from_pretrained(run_dir / "policy")
    for position, (task, film) in enumerate(zip(results["task_order"], films)):
        seed = matrix_eval_seed(0, position, last)
        runner = PolicyRunner(held[last], embeddings.embedding(task), cfg["data"]["seq_len"], seed=seed)
        evaluate_seeded(runner, get_benchmark(BENCH), task, [0], seed, n_workers=0,
                        image_size=cfg["data"]["image_size"], max_steps=cfg["eval"]["max_steps"])  # fmt: skip
        assert spy.calls[-1]["digest"] == film["digest"] and film["ids"] == [0]


def test_a_complete_run_rewrites_a_missing_or_flat_saved_policy(lotus, tmp_path, capsys):
    """RUN/policy deleted and the last stage's folder holding the flat policy (as runs saved before):
    the run's own command writes both again from its checkpoint; `spread eval` refuses a flat policy
    left in an earlier stage's folder, in one line, rather than evaluate a policy LOTUS never trains."""
    run_dir, results, _, held = lotus
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    shutil.rmtree(run / "policy", ignore_errors=True)  # (an older run wrote none)
    flat = ResNetTPolicy(held[0].meta.config)  # the run's ResNet-T sizes
    for stage in range(len(results["stages"])):
        shutil.rmtree(stage_policy_dir(run, stage))
        save_policy(stage_policy_dir(run, stage), flat)
    config = json.loads((run / "config.json").read_text())
    demos = config["data"]["demo_dir"]
    again = run_training(BENCH, "lotus", 0, run, "smoke", [*FAST_SKILLS, f"data.demo_dir={demos}"])
    assert again["success_matrix"] == results["success_matrix"]
    last = len(results["stages"]) - 1
    assert same_state(load_policy(stage_policy_dir(run, last)), held[last])
    assert same_state(PretrainedPolicy.from_pretrained(run / "policy").policy, held[last])
    capsys.readouterr()
    assert main(["eval", str(stage_policy_dir(run, 0)), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("spread eval: error: ") and "which lotus never trains" in err
