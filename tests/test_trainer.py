"""The smoke preset end-to-end for every method on tabletop; results.json schema; faults."""

import json

import pytest
import torch

from spread.algos.parts import OnlineEWC
from spread.integrity import signed
from spread.training import ConfigError, RunFolderError, resolve_config, run_training
from spread.training.guards import NonFiniteLossError
from spread.training.trainer import Trainer

torch.set_num_threads(1)
BENCH = "tabletop_object"
TOP_KEYS = {
    "schema_version", "status", "benchmark", "algo", "seed", "preset", "protocol", "model_selection",
    "official", "eval_action_draws", "config", "task_order", "tasks", "success_matrix", "curves",
    "curve_epochs", "metrics", "losses", "drift", "timings", "versions",
}  # fmt: skip
ALGO_TERMS = {
    "sequential": set(),
    "er": set(),
    "ewc": {"ewc"},
    "packnet": set(),
    "multitask": set(),
    "m2distill": {"distill/image", "distill/text", "distill/extra", "distill/policy"},
    "spread": {"distill/image", "distill/text", "distill/extra", "distill/policy"},
}


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


def smoke(algo, out, demo_dir, *overrides, **kwargs):
    return run_training(BENCH, algo, 0, out, "smoke", [f"data.demo_dir={demo_dir}", *overrides], **kwargs)


def check_schema(results: dict, n_tasks: int) -> None:
    assert TOP_KEYS <= set(results)
    assert results["schema_version"] == 1 and results["status"] == "complete"
    matrix = results["success_matrix"]
    assert len(matrix) == n_tasks and all(len(row) == n_tasks for row in matrix)
    for tau, row in enumerate(matrix):
        for k, value in enumerate(row):
            if k > tau:
                assert value is None
            else:
                assert 0.0 <= value <= 1.0
    assert len(results["curves"]) == n_tasks
    for curve, epochs in zip(results["curves"], results["curve_epochs"]):
        assert len(curve) == len(epochs) >= 1 and epochs[0] == 0
        assert all(0.0 <= c <= 1.0 for c in curve)
    assert set(results["metrics"]) == {"fwt", "nbt", "auc", "per_task"}
    assert len(results["metrics"]["per_task"]["auc"]) == n_tasks
    assert [t["index"] for t in results["tasks"]] == results["task_order"]
    assert all(t["language"] for t in results["tasks"])
    assert {"torch", "spread", "mujoco", "cpu"} <= set(results["versions"])
    assert {"train_s", "eval_s", "data_wait_s", "steps"} <= set(results["timings"])


@pytest.mark.parametrize("algo", sorted(ALGO_TERMS))
def test_smoke_every_method_end_to_end(algo, tmp_path, demo_dir):
    out = tmp_path / algo
    results = smoke(algo, out, demo_dir)
    check_schema(results, 2)
    assert json.loads((out / "results.json").read_text()) == signed(results)
    assert json.loads((out / "config.json").read_text()) == signed(results["config"])
    assert results["config"]["algo"]["name"] == algo
    if algo == "multitask":
        assert results["stages"] == [[0, 1]]
        assert results["success_matrix"][0][0] == results["success_matrix"][1][0]
        assert set(results["losses"]) == {"0"}
    else:
        assert results["stages"] == [[0], [1]]
        assert set(results["losses"]["1"]) == {"bc", "total"} | ALGO_TERMS[algo]
        assert all(len(v) == 1 for v in results["losses"]["1"].values())  # one epoch
        assert all(len(v) == 1 for v in results["drift"].values())  # between the two policies
    assert set(results["losses"]["0"]) == {"bc", "total"}
    for stage in range(len(results["stages"])):
        assert (out / "policies" / f"stage_{stage}" / "model.safetensors").is_file()
    assert (out / "checkpoints" / "latest.json").is_file()
    # the same command again finds the run complete and returns it without training
    again = smoke(algo, out, demo_dir)
    assert again["success_matrix"] == results["success_matrix"]


def test_pretrain_then_sequential_and_heldout_selection(tmp_path, demo_dir):
    results = smoke(
        "er",
        tmp_path / "pre",
        demo_dir,
        "protocol.name=pretrain-then-sequential",
        "protocol.n_pretrain=2",
        "protocol.n_tasks=3",
        "eval.model_selection=heldout",
    )
    check_schema(results, 3)
    assert results["stages"] == [[0, 1], [2]]
    assert results["protocol"] == {"name": "pretrain-then-sequential", "n_pretrain": 2}
    assert results["model_selection"] == "heldout" and results["official"] is False
    assert results["success_matrix"][0][0] == results["success_matrix"][1][0]


def test_suite_text_norm_standardizes_over_every_task_of_the_suite(tmp_path, demo_dir):
    from spread.benchmarks import get_benchmark
    from spread.models.text import get_text_encoder, standardize_over_suite, task_embeddings

    bench = get_benchmark(BENCH)
    cfg = resolve_config(BENCH, "er", 0, "smoke", ["policy.text_norm=suite"])
    every = get_text_encoder("minilm").encode([bench.task(k).language for k in range(bench.n_tasks)])
    # a stream's embeddings are the suite's rows: they do not depend on which tasks it holds
    torch.testing.assert_close(task_embeddings(cfg, bench, [2, 0]), standardize_over_suite(every)[[2, 0]])
    cfg.policy.text_norm = "none"
    torch.testing.assert_close(task_embeddings(cfg, bench, [2, 0]), every[[2, 0]])
    results = smoke("er", tmp_path / "suite", demo_dir, "policy.text_norm=suite")
    assert results["config"]["policy"]["text_norm"] == "suite" and results["status"] == "complete"


def test_foreign_out_is_refused_with_how_to_force(tmp_path, demo_dir):
    out = tmp_path / "run"
    smoke("sequential", out, demo_dir)
    other = resolve_config(BENCH, "sequential", 0, "smoke", [f"data.demo_dir={demo_dir}", "train.lr=0.01"])
    with pytest.raises(RunFolderError, match=r"another configuration \(train.lr: 0.0001 -> 0.01\).*--force"):
        Trainer(other, out)
    Trainer(other, out, force=True)  # wipes the old run's files and claims the folder
    assert not (out / "results.json").exists() and not (out / "checkpoints").exists()
    assert json.loads((out / "config.json").read_text())["train"]["lr"] == 0.01


def test_a_run_started_before_a_config_key_was_added_resumes(tmp_path, demo_dir):
    """An older version's config.json lacks keys added since; their defaults are what it ran with."""
    out = tmp_path / "run"
    done = smoke("er", out, demo_dir)
    saved = json.loads((out / "config.json").read_text())
    del saved["content_sha256"]  # written before the digest, too: a hand edit of a signed one is refused
    del saved["device"]["sync_every"], saved["algo"]["memory_selection"]  # as written before those keys
    (out / "config.json").write_text(json.dumps(saved))
    again = smoke("er", out, demo_dir)  # resumes (here: finds it complete) instead of refusing
    assert again["success_matrix"] == done["success_matrix"]
    assert json.loads((out / "config.json").read_text())["device"]["sync_every"] == 0  # made complete
    saved["algo"]["memory_selection"] = "uniform"  # a value that is not the default is another run
    (out / "config.json").write_text(json.dumps(saved))
    with pytest.raises(RunFolderError, match=r"algo.memory_selection: 'uniform' -> 'first'"):
        smoke("er", out, demo_dir)
    saved["algo"]["retired_key"] = 1  # a key this code does not have: another run, said so
    (out / "config.json").write_text(json.dumps(saved))
    with pytest.raises(RunFolderError, match=r"another configuration"):
        smoke("er", out, demo_dir)


def test_impossible_settings_fail_before_any_work(tmp_path):
    demo_dir = tmp_path / "never"
    with pytest.raises(ConfigError, match=r"algo.rank=17 is above the policy's feature size 16"):
        run_training(
            BENCH, "spread", 0, tmp_path / "r", "smoke", [f"data.demo_dir={demo_dir}", "algo.rank=17"]
        )
    with pytest.raises(ConfigError, match="protocol.n_tasks=99 exceeds"):
        run_training(BENCH, "er", 0, tmp_path / "r", "smoke", ["protocol.n_tasks=99"])
    assert not demo_dir.exists() and not (tmp_path / "r").exists()


def test_nan_loss_stops_with_step_task_and_term_named(tmp_path, demo_dir, monkeypatch):
    monkeypatch.setattr(
        OnlineEWC, "loss_terms", lambda self, batch, output, ctx: {"ewc": torch.tensor(float("nan"))}
    )
    out = tmp_path / "nan"
    with pytest.raises(
        NonFiniteLossError, match=r"loss term 'ewc' is nan at step 0 \(stage 0, task\(s\) \[0\], epoch 1\)"
    ):
        smoke("ewc", out, demo_dir)
    saved = json.loads((out / "results.json").read_text())
    assert saved["status"] == "running" and saved["curves"][0] == [saved["curves"][0][0]]  # epoch-0 eval kept
    assert (out / "checkpoints" / "latest.json").is_file()


@pytest.mark.parametrize("first_stage", [False, True])
def test_every_trained_policy_restarts_the_lr_warmup(tmp_path, demo_dir, first_stage):
    from torch.optim.optimizer import register_optimizer_step_pre_hook

    from test_schedule import reference_rate

    seen = []
    hook = register_optimizer_step_pre_hook(
        lambda optimizer, args, kwargs: seen.append(optimizer.param_groups[0]["lr"])
    )
    try:
        overrides = ["train.n_epochs=2", "train.max_steps_per_epoch=3", "train.warmup_steps=4",
                     "protocol.n_tasks=2", "train.lr=0.002", "train.lr_min=0.0002",
                     f"train.warmup_first_stage={first_stage}"]  # fmt: skip
        smoke("sequential", tmp_path / "run", demo_dir, *overrides)
    finally:
        hook.remove()
    warmed = [reference_rate(k, k // 3, 2, 0.002, 0.0002, 4) for k in range(6)]
    fresh = warmed if first_stage else [reference_rate(k, k // 3, 2, 0.002, 0.0002, 0) for k in range(6)]
    assert seen == pytest.approx(fresh + warmed, rel=1e-12)


def test_cli_reports_config_errors_without_a_traceback(tmp_path, capsys):
    from spread.cli import main

    code = main(
        [
            "train",
            "--benchmark",
            BENCH,
            "--algo",
            "er",
            "--out",
            str(tmp_path / "x"),
            "--preset",
            "smoke",
            "algo.rnak=3",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "spread train: error: unknown config key 'algo.rnak'" in err and "algo.rank" in err
    assert not (tmp_path / "x").exists()


def test_trainer_evaluates_with_the_seeds_and_init_states_a_replay_uses(tmp_path, demo_dir, monkeypatch):
    """experiments/probe_policy.py --reproduce replays evaluations from these helpers: they must agree."""
    import spread.evaluation.rollout as evaluation
    from spread.benchmarks import get_benchmark
    from spread.training.seeding import eval_init_ids, matrix_eval_seed, selection_eval_seed

    calls, real = [], evaluation.evaluate

    def recording(runner, bench, task, init_ids, **kwargs):
        calls.append((task, list(init_ids), kwargs["seed"]))
        return real(runner, bench, task, init_ids, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate", recording)
    results = smoke("sequential", tmp_path / "run", demo_dir, "eval.model_selection=heldout")
    cfg = resolve_config(BENCH, "sequential", 0, "smoke", ["eval.model_selection=heldout"])
    bench, order = get_benchmark(BENCH), results["task_order"]
    expected = []
    for position, task in enumerate(order):
        stage = position  # sequential protocol: one task per stage
        for epoch in results["curve_epochs"][position]:
            expected.append(
                (task, eval_init_ids(cfg, bench, task, True), selection_eval_seed(0, position, stage, epoch))
            )
        for seen in range(stage + 1):
            ids = eval_init_ids(cfg, bench, order[seen], False)
            expected.append((order[seen], ids, matrix_eval_seed(0, seen, stage)))
    assert calls == expected
    assert expected[0][1] != expected[len(results["curve_epochs"][0])][1]  # held-out selection ids differ
    # runs already written replay only while these conventions hold: changing them is a format change
    assert (matrix_eval_seed(0, 1, 1), selection_eval_seed(0, 1, 1, 10)) == (462622800, 2296718886)


def test_gradient_audit_lands_in_results_and_changes_nothing_learnt(tmp_path, demo_dir):
    settings = ["algo.feature_reduction=mean", "algo.policy_reduction=sum", "algo.teacher_mode=train_stats"]
    plain = smoke("spread", tmp_path / "plain", demo_dir, *settings)
    audited = smoke("spread", tmp_path / "audited", demo_dir, *settings, "train.audit_every=1")
    assert "audit" not in plain
    assert audited["losses"] == plain["losses"] and audited["success_matrix"] == plain["success_matrix"]
    config = json.loads((tmp_path / "audited" / "results.json").read_text())["config"]
    assert config["algo"]["feature_reduction"] == "mean" and config["algo"]["teacher_mode"] == "train_stats"
    assert config["algo"]["policy_reduction"] == "sum" and config["train"]["audit_every"] == 1
    assert set(audited["audit"]) == {"0", "1"}
    entry = audited["audit"]["1"][0]
    assert entry["epoch"] == 1 and entry["phase"] == 0 and entry["audited_steps"] == entry["steps"] == 2
    assert 0.0 <= entry["clip_fraction"] <= 1.0
    assert set(entry["terms"]) == {"bc", "total"} | ALGO_TERMS["spread"]
    for term, stats in entry["terms"].items():
        assert {"value", "trunk_norm", "transformer_norm", "all_norm", "all_cos_bc"} <= set(stats), term
    assert entry["terms"]["bc"]["all_cos_bc"] == pytest.approx(1.0, abs=1e-4)
    assert entry["terms"]["distill/image"]["transformer_norm"] == 0.0  # the image tokens precede it
    # at a stage's first step the student is the teacher: with train_stats the feature terms vanish
    start = entry["stage_start"]
    assert start["distill/image"]["value"] == pytest.approx(0.0, abs=1e-6)


def test_audit_settings_are_refused_in_one_line(tmp_path):
    for override, key in (("train.audit_every=-1", "train.audit_every"),
                          ("algo.feature_reduction=avg", "algo.feature_reduction"),
                          ("algo.policy_reduction=max", "algo.policy_reduction"),
                          ("algo.teacher_mode=train", "algo.teacher_mode"),
                          ("eval.keep=first", "eval.keep"),
                          ("train.first_stage_epochs=-1", "train.first_stage_epochs"),
                          ("algo.distill_on=current", "algo.distill_on"),
                          ("device.sync_every=-1", "device.sync_every")):  # fmt: skip
        with pytest.raises(ConfigError, match=key):
            resolve_config(BENCH, "spread", 0, "smoke", [override])
    with pytest.raises(ConfigError, match="needs a replay memory"):
        resolve_config(BENCH, "spread", 0, "smoke", ["algo.distill_on=replay", "algo.n_memories=0"])


def test_packnet_keeps_its_finetuned_policy_and_schedules_the_finetuning(tmp_path, demo_dir, monkeypatch):
    """Every phase evaluates its last epoch; the pruned, not finetuned policy is never kept (LIBERO)."""
    calls, schedules, kept = [], [], []

    def tied_scores(self, stage, epoch, record, phase=0):
        calls.append((stage, epoch, phase))
        for position in self.stages[stage] if record else ():
            self.results["curves"][position].append(0.0)
            self.results["curve_epochs"][position].append(epoch)
        return 0.0

    monkeypatch.setattr(Trainer, "_selection_eval", tied_scores)
    real_finetune, real_optimizer = Trainer._post_task_phase, Trainer.make_optimizer

    def finetune(self, stage, n_epochs):
        pruned = {k: v.clone() for k, v in self.policy.state_dict().items()}
        real_finetune(self, stage, n_epochs)
        kept.append(any(not torch.equal(v, pruned[k]) for k, v in self.policy.state_dict().items()))

    def make_optimizer(self, n_epochs, fresh_policy=False):
        schedules.append(n_epochs)
        return real_optimizer(self, n_epochs, fresh_policy)

    monkeypatch.setattr(Trainer, "_post_task_phase", finetune)
    monkeypatch.setattr(Trainer, "make_optimizer", make_optimizer)
    overrides = ["train.n_epochs=3", "algo.post_prune_epochs=2", "eval.every=5", "protocol.n_tasks=1"]
    smoke("packnet", tmp_path / "run", demo_dir, *overrides)
    assert calls == [(0, 0, 0), (0, 3, 0), (0, 2, 1)]  # each phase's last epoch is evaluated
    assert schedules == [3, 2]  # the finetuning's cosine spans its own epochs
    assert kept == [True]  # every score ties, and still the finetuned policy is what the stage keeps


@pytest.mark.parametrize("algo, zero_shot_pass, moved", [
    ("sequential", True, True), ("sequential", False, False), ("packnet", True, False),
])  # fmt: skip
def test_zero_shot_pass_moves_batchnorm_statistics_as_libero_epoch_0(
    algo, zero_shot_pass, moved, tmp_path, demo_dir, monkeypatch
):
    """LIBERO evaluates epoch 0 after a train-mode no-grad pass; PackNet's frozen norms stay put."""
    from spread.training.checkpoint import load_policy, stage_policy_dir

    seen, real = {}, Trainer._selection_eval

    def spy(self, stage, epoch, record, phase=0):
        if (stage, epoch, phase) == (1, 0, 0):
            seen["stats"] = {k: v.clone() for k, v in self.policy.state_dict().items() if "running" in k}
        return real(self, stage, epoch, record, phase)

    monkeypatch.setattr(Trainer, "_selection_eval", spy)
    out = tmp_path / "run"
    smoke(algo, out, demo_dir, f"train.zero_shot_pass={zero_shot_pass}")
    before = {k: v for k, v in load_policy(stage_policy_dir(out, 0)).state_dict().items() if "running" in k}
    assert seen["stats"].keys() == before.keys() and before
    assert any(not torch.equal(seen["stats"][k], before[k]) for k in before) == moved


@pytest.mark.parametrize("algo, kept", [("multitask", 2), ("sequential", 0)])
def test_multitask_keeps_its_last_epoch_as_libero(algo, kept, tmp_path, demo_dir, monkeypatch):
    """LIBERO's multitask.yaml evaluates nothing in training and keeps the last epoch."""

    def falling_scores(self, stage, epoch, record, phase=0):
        for position in self.stages[stage] if record else ():
            self.results["curves"][position].append(1.0 - epoch / 4)
            self.results["curve_epochs"][position].append(epoch)
        return 1.0 - epoch / 4

    monkeypatch.setattr(Trainer, "_selection_eval", falling_scores)
    results = smoke(algo, tmp_path / "run", demo_dir, "train.n_epochs=2")
    assert results["config"]["eval"]["keep"] == ("last" if algo == "multitask" else "best")
    assert set(results["best_epochs"]) == {kept}


def test_first_stage_epochs_train_the_fresh_policy_longer(tmp_path, demo_dir):
    results = smoke("er", tmp_path / "run", demo_dir, "train.first_stage_epochs=2", "eval.every=5")
    assert len(results["losses"]["0"]["bc"]) == 2 and len(results["losses"]["1"]["bc"]) == 1
    assert results["curve_epochs"] == [[0, 2], [0, 1]]  # each stage evaluates its own last epoch


def test_long_preset_is_quick_over_the_whole_stream():
    quick, long = (resolve_config("tabletop_spatial", "spread", 0, preset) for preset in ("quick", "long"))
    assert long.protocol.n_tasks == 0 and quick.protocol.n_tasks == 3
    assert (long.algo.n_memories, long.train.first_stage_epochs, long.train.n_epochs) == (500, 25, 5)
    assert (long.policy.size, long.data.image_size, long.train.lr) == (quick.policy.size, 32, quick.train.lr)
    # the scale the 10-task calibration chose (docs/findings.md); quick keeps Eq. 2 as printed
    assert (long.algo.distill_on, long.algo.feature_reduction) == ("replay", "mean")
    assert (quick.algo.distill_on, quick.algo.feature_reduction) == ("batch", "sum")


def test_libero_cpu_preset_is_quick_at_64_px_on_three_tasks():
    quick, cpu = (resolve_config("libero_object", "spread", 0, preset) for preset in ("quick", "libero-cpu"))
    assert (cpu.data.image_size, cpu.train.translation, cpu.protocol.n_tasks) == (64, 4, 3)
    assert (cpu.eval.n_episodes, cpu.eval.max_steps, cpu.algo.n_memories) == (10, 300, 1000)
    assert (cpu.train.first_stage_epochs, cpu.train.n_epochs) == (15, 10)
    shared = ("policy", "size"), ("train", "lr"), ("algo", "rank")
    assert all(getattr(getattr(cpu, a), b) == getattr(getattr(quick, a), b) for a, b in shared)


def test_the_trainers_step_learns_a_batch(tmp_path, demo_dir):
    """Trainer.train_step (clipping, schedule, guard, the method's hooks) lowers the BC loss of a batch."""
    from spread.training.guards import FiniteGuard

    cfg = resolve_config(BENCH, "sequential", 0, "smoke", [f"data.demo_dir={demo_dir}", "train.lr=3e-3"])
    trainer = Trainer(cfg, tmp_path / "run")
    trainer.build()
    batch = next(iter(trainer.stage_batches()))
    optimizer, schedule = trainer.make_optimizer(1, fresh_policy=True)
    guard = FiniteGuard(trainer.device)

    def bc_loss() -> float:
        trainer.policy.eval()  # no dropout: a clean before/after comparison on the same batch
        with torch.no_grad():
            loss = -trainer.policy(batch).dist.log_prob(batch["actions"]).mean()
        trainer.policy.train()
        return float(loss)

    before = bc_loss()
    for epoch in range(1, 31):
        terms, total = trainer.train_step(batch, optimizer, schedule, guard, check=True, epoch=epoch)
    assert set(terms) == {"bc"} and torch.equal(total, terms["bc"])
    assert bc_loss() < before - 1.0


def test_first_stage_threads_hold_while_the_first_stage_trains_only(tmp_path, demo_dir, monkeypatch):
    """spread quickstart trains its shared first stage on every free core, the rest at one thread."""
    seen = []
    learn = Trainer._learn_stage

    def recording(self, stage, *args):
        best = learn(self, stage, *args)
        seen.append((stage, torch.get_num_threads()))
        return best

    monkeypatch.setattr(Trainer, "_learn_stage", recording)
    smoke("er", tmp_path / "r", demo_dir, "device.num_threads=1", first_stage_threads=2)
    assert seen == [(0, 2), (1, 1)]
    assert torch.get_num_threads() == 1
