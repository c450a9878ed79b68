"""Config: locked keys, typed dotted overrides, presets, validation before any work."""

import json

import pytest

from spread.training.config import (
    ConfigError,
    apply_overrides,
    from_dict,
    make_preset,
    resolve_config,
    validate,
)


def test_unknown_key_lists_valid_keys():
    with pytest.raises(ConfigError, match=r"unknown config key 'algo.rnak'.*algo\.rank"):
        resolve_config("tabletop_object", "spread", overrides=["algo.rnak=3"])
    with pytest.raises(ConfigError, match="unknown config key 'nosection.x'"):
        resolve_config("tabletop_object", "spread", overrides=["nosection.x=3"])
    with pytest.raises(ConfigError, match="key=value"):
        resolve_config("tabletop_object", "spread", overrides=["algo.rank"])


def test_overrides_are_parsed_to_the_field_type():
    cfg = resolve_config(
        "tabletop_object",
        "spread",
        overrides=["algo.rank=32", "train.lr=3e-4", "train.augment=false", "eval.model_selection=heldout"],
    )
    assert cfg.algo.rank == 32 and isinstance(cfg.algo.rank, int)
    assert cfg.train.lr == pytest.approx(3e-4) and isinstance(cfg.train.lr, float)
    assert cfg.train.augment is False
    assert cfg.eval.model_selection == "heldout"
    assert resolve_config("tabletop_object", "spread", overrides=["algo.rank=full"]).algo.rank == 0
    with pytest.raises(ConfigError, match="algo.rank='abc': expected a value of type int"):
        resolve_config("tabletop_object", "spread", overrides=["algo.rank=abc"])
    with pytest.raises(ConfigError, match="train.augment"):
        resolve_config("tabletop_object", "spread", overrides=["train.augment=maybe"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("algo.lambda_image=-0.1", r"algo.lambda_image=-0.1 is out of range; valid range \[0"),
        ("algo.top_fraction=0", r"algo.top_fraction=0.0 is out of range; valid range \(0, 1\]"),
        ("algo.top_fraction=1.5", r"valid range \(0, 1\]"),
        ("algo.name=foo", "algo.name='foo' is not valid; choose from .*spread"),
        ("algo.memory_selection=random", "choose from uniform, first"),
        ("algo.distill_kind=cosine", "choose from subspace, l2"),
        ("eval.model_selection=test", "choose from official, heldout"),
        ("policy.eval_noise=none", "policy.eval_noise='none' is not valid; choose from full, low"),
        ("policy.text_norm=zscore", "policy.text_norm='zscore' is not valid; choose from none, suite"),
        ("train.batch_size=0", r"train.batch_size=0 is out of range; valid range \[1"),
        ("algo.prune_fraction=1.0", r"valid range \(0, 1\)"),
        ("protocol.n_pretrain=3", "pretrain-then-sequential"),
        ("device.device=tpu", "choose from auto, cpu, cuda"),
        ("train.lr=nan", "train.lr=nan is out of range"),
        ("train.warmup_steps=-1", r"train.warmup_steps=-1 is out of range; valid range \[0"),
        ("train.lr_min=0.5", "train.lr_min=0.5 is above train.lr=.*must not exceed lr"),
        ("data.image_size=3", r"data.image_size=3 is out of range; valid range \[8, inf\)"),
        ("data.seq_len=-1", r"data.seq_len=-1 is out of range; valid range \[1, inf\)"),
        ("policy.text_encoder=bogus", "policy.text_encoder='bogus' is not valid; choose from minilm, bert"),
    ],
)
def test_bad_values_are_refused_with_the_key_named(override, message):
    method = "packnet" if override.startswith("algo.prune") else "spread"  # a method that reads it
    with pytest.raises(ConfigError, match=message):
        resolve_config("tabletop_object", method, overrides=[override])


@pytest.mark.parametrize(
    "algo, override, readers",
    [("spread", "algo.ewc_lambda=1", "ewc"), ("er", "algo.rank=16", "m2distill, spread"),
     ("sequential", "algo.n_memories=5", "er, m2distill, spread")],
)  # fmt: skip
def test_another_methods_key_is_refused_naming_who_reads_it(algo, override, readers):
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=f"{key} is read by {readers}, not by {algo}"):
        resolve_config("tabletop_object", algo, overrides=[override])
    config = resolve_config("tabletop_object", algo).to_dict()["algo"]  # config.json: its own keys
    from spread.algos import method_keys

    assert set(config) == method_keys(algo) and key.removeprefix("algo.") not in config


@pytest.mark.parametrize(
    "seed, message",
    [
        (-5, r"seed=-5 is out of range; valid range \[0, 4294967295\]"),
        (2**32, r"seed=4294967296 is out of range; valid range \[0, 4294967295\]"),
        ("paper", "seed='paper': expected a value of type int"),  # a preset where the seed goes
        (True, "seed=True: expected a value of type int"),
        (1.5, "seed=1.5: expected a value of type int"),
    ],
)
def test_a_seed_numpy_cannot_take_is_refused(seed, message):
    with pytest.raises(ConfigError, match=message):
        resolve_config("tabletop_object", "er", seed)
    assert resolve_config("tabletop_object", "er", 2**32 - 1).seed == 2**32 - 1


def test_the_smallest_image_size_is_the_smallest_the_policy_takes():
    import torch

    from spread.models import PolicyConfig
    from spread.models.resnet import FiLMResNetEncoder
    from spread.training.config import MIN_IMAGE_SIZE

    size = MIN_IMAGE_SIZE
    validate(resolve_config("tabletop_object", "er", overrides=[f"data.image_size={size}"]))
    PolicyConfig.tiny(4, 2, 8, image_size=size)
    trunk = FiLMResNetEncoder(size, 16, 0, (4, 8))  # its three stride-2 stages leave one pixel
    assert trunk.feature_shape == (8, 1, 1) and trunk(torch.zeros(2, 3, size, size)).shape == (2, 16)
    with pytest.raises(ValueError, match="image_size must be >= 8"):
        PolicyConfig.tiny(4, 2, 8, image_size=size - 1)
    with pytest.raises(ConfigError, match=f"data.image_size={size - 1} is out of range"):
        resolve_config("tabletop_object", "er", overrides=[f"data.image_size={size - 1}"])


def test_a_hand_edited_value_of_another_type_is_refused():
    cfg = resolve_config("tabletop_object", "er")
    cfg.eval.n_episodes = "five"
    with pytest.raises(ConfigError, match="eval.n_episodes='five': expected a value of type int"):
        validate(cfg)
    cfg.eval.n_episodes, cfg.train.lr = 5, 1  # an int is a float
    validate(cfg)


def test_rank_above_feature_size_and_task_counts():
    cfg = resolve_config("tabletop_object", "spread", preset="paper", overrides=["algo.rank=65"])
    with pytest.raises(
        ConfigError, match=r"algo.rank=65 is above the policy's feature size 64; valid range \[0, 64\]"
    ):
        validate(cfg, feature_dim=64)
    validate(resolve_config("tabletop_object", "spread", preset="paper"), feature_dim=64)
    cfg = resolve_config("tabletop_object", "er", overrides=["protocol.n_tasks=12"])
    with pytest.raises(ConfigError, match="protocol.n_tasks=12 exceeds"):
        validate(cfg, n_benchmark_tasks=10)
    cfg = resolve_config(
        "tabletop_object", "er", overrides=["protocol.name=pretrain-then-sequential", "protocol.n_pretrain=3"]
    )
    with pytest.raises(ConfigError, match="leaves no task to learn sequentially"):
        validate(cfg, n_benchmark_tasks=3)
    with pytest.raises(ConfigError, match="keeps no sample"):
        resolve_config(
            "tabletop_object", "spread", overrides=["algo.policy_samples=1", "algo.top_fraction=0.5"]
        )


def test_quick_preset_uses_one_set_of_distillation_weights_on_every_suite():
    for suite in ("object", "spatial", "goal"):
        cfg = make_preset("quick", f"tabletop_{suite}", "spread")
        assert cfg.algo.lambda_policy == 0.003
        assert cfg.algo.lambda_image == cfg.algo.lambda_text == cfg.algo.lambda_extra == 0.005


def test_quick_preset_scales_ewc_lambda_and_paper_keeps_liberos():
    assert make_preset("quick", "tabletop_object", "ewc").algo.ewc_lambda == 5000
    assert make_preset("paper", "libero_object", "ewc").algo.ewc_lambda == 50000


def test_paper_preset_per_suite_weights_and_libero_defaults():
    expected = {"object": (0.003, 0.005), "spatial": (0.005, 0.03), "goal": (0.01, 0.3)}
    for suite, (lambda_p, lambda_feat) in expected.items():
        for prefix in ("libero", "tabletop"):
            cfg = make_preset("paper", f"{prefix}_{suite}", "spread")
            assert cfg.algo.lambda_policy == lambda_p
            assert cfg.algo.lambda_image == cfg.algo.lambda_text == cfg.algo.lambda_extra == lambda_feat
    cfg = make_preset("paper", "libero_object", "spread")
    assert (cfg.algo.rank, cfg.train.n_epochs, cfg.train.batch_size) == (48, 50, 32)
    assert (cfg.train.lr, cfg.train.weight_decay, cfg.train.lr_min, cfg.train.grad_clip) == (
        1e-4,
        1e-4,
        1e-5,
        100,
    )
    assert (cfg.eval.every, cfg.eval.n_episodes, cfg.eval.max_steps, cfg.data.seq_len) == (5, 20, 600, 10)
    assert (cfg.algo.ewc_lambda, cfg.algo.ewc_gamma, cfg.algo.prune_fraction) == (50000, 0.9, 0.75)
    assert cfg.algo.n_memories == 1000 and cfg.algo.replay_batch_size == 32
    smoke = make_preset("smoke", "tabletop_object", "er")
    assert smoke.protocol.n_tasks == 2 and smoke.train.n_epochs == 1
    names = "paper, quick, long, libero-cpu, smoke"
    with pytest.raises(ConfigError, match=f"unknown preset 'fast'; choose from {names}"):
        make_preset("fast", "tabletop_object", "er")


def test_round_trip_through_json_and_locked_sections():
    cfg = apply_overrides(make_preset("quick", "tabletop_goal", "spread", seed=3), ["algo.rank=16"])
    again = from_dict(json.loads(cfg.to_json()))
    assert again == cfg
    with pytest.raises(ConfigError, match="unknown config key algo.bogus"):
        from_dict({"algo": {"bogus": 1}})


def test_memory_follows_each_methods_source_under_paper_and_is_one_on_the_cpu_presets():
    # paper: ER and M2Distill as LIBERO's ER (the first windows), SPREAD as its paper ("uniformly
    # sampled"); the CPU presets give every method LIBERO's memory, so runs differ by method only
    memory = lambda preset, algo: resolve_config("tabletop_object", algo, preset=preset).algo.memory_selection  # noqa: E731
    assert [memory("paper", a) for a in ("er", "m2distill", "spread")] == ["first", "first", "uniform"]
    for preset in ("quick", "long", "libero-cpu"):
        assert {memory(preset, a) for a in ("er", "m2distill", "spread")} == {"first"}, preset
        assert resolve_config("tabletop_object", "spread", preset=preset).algo.rank == 48, preset
    override = ["algo.memory_selection=uniform"]
    uniform = resolve_config("tabletop_object", "spread", preset="long", overrides=override)
    assert uniform.algo.memory_selection == "uniform"


def test_long_preset_curves_have_at_least_three_evaluated_epochs_after_the_zero_shot():
    from spread.training.schedule import is_eval_epoch

    cfg = resolve_config("tabletop_object", "spread", preset="long")
    n_epochs = cfg.train.n_epochs
    epochs = [e for e in range(n_epochs + 1) if is_eval_epoch(e, n_epochs, cfg.eval.every)]
    assert epochs[0] == 0 and len(epochs) >= 4, epochs


def test_an_old_run_folder_with_every_methods_keys_still_resumes(tmp_path):
    """config.json before issue 41 held all 19 algo keys for every method: reading one keeps its
    method's, and the same run resumes in that folder."""
    from pathlib import Path

    from spread.algos import method_keys
    from spread.training.config import from_dict
    from spread.training.run_folder import prepare_run_folder

    archived = Path(__file__).parent.parent / "docs" / "results" / "grid22"
    old = json.loads(next(archived.rglob("er/*/seed0/results.json")).read_text())["config"]
    assert "rank" in old["algo"]  # the old shape: SPREAD's keys in an ER run
    migrated = from_dict(old).to_dict()
    assert set(migrated["algo"]) == method_keys("er")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text(json.dumps(old))
    prepare_run_folder(tmp_path / "run", migrated, force=False)  # the same run: no RunFolderError
    assert set(json.loads((tmp_path / "run" / "config.json").read_text())["algo"]) == method_keys("er")


# ------------------------------------------------------------------ config.json's digest (issue 38)


def edited(path, section: str, key: str, value) -> None:
    """``section.key`` of a saved config.json changed by hand; its digest kept, as an editor keeps it."""
    config = json.loads(path.read_text())
    config[section][key] = value
    path.write_text(json.dumps(config, indent=2))


def test_config_json_carries_a_digest_and_an_edited_one_is_refused_naming_it(tmp_path):
    from spread.integrity import DIGEST_KEY, digest_matches
    from spread.training.config import load_run_config
    from spread.training.run_folder import RunFolderError, prepare_run_folder

    run, resolved = tmp_path / "run", resolve_config("tabletop_object", "er", 0, "smoke").to_dict()
    prepare_run_folder(run, resolved, force=False)
    saved = json.loads((run / "config.json").read_text())
    assert digest_matches(saved) is True and {k: v for k, v in saved.items() if k != DIGEST_KEY} == resolved
    assert load_run_config(run).to_dict() == resolved
    prepare_run_folder(run, resolved, force=False)  # the same run: resumes there
    edited(run / "config.json", "eval", "n_episodes", 3)  # valid, and not what the run used
    path = run / "config.json"
    with pytest.raises(ConfigError, match=rf"^{path}: its content does not match its digest.*results.json"):
        load_run_config(run)
    before = path.read_bytes()
    with pytest.raises(RunFolderError, match=rf"^{path}: its content does not match its digest.*--force"):
        prepare_run_folder(run, resolved, force=False)  # no results.json says which run it is
    assert path.read_bytes() == before
    prepare_run_folder(run, resolved, force=True)  # force: that run deleted, this one started
    assert digest_matches(json.loads(path.read_text())) is True


def test_the_same_command_rewrites_an_edited_config_json_that_results_json_vouches_for(tmp_path):
    from spread.integrity import signed
    from spread.training.config import load_run_config
    from spread.training.run_folder import RunFolderError, prepare_run_folder

    run, resolved = tmp_path / "run", resolve_config("tabletop_object", "er", 0, "smoke").to_dict()
    prepare_run_folder(run, resolved, force=False)
    (run / "results.json").write_text(json.dumps(signed({"status": "running", "config": resolved})))
    edited(run / "config.json", "train", "lr", 0.5)
    with pytest.warns(UserWarning, match=r"config.json: its content does not match its digest.*rewritten"):
        prepare_run_folder(run, resolved, force=False)
    assert load_run_config(run).to_dict() == resolved and (run / "results.json").exists()
    other = resolve_config("tabletop_object", "er", 0, "smoke", ["train.lr=0.5"]).to_dict()
    edited(run / "config.json", "train", "lr", 0.5)  # the edit and a command that asks for it: another run
    with pytest.raises(RunFolderError, match="does not match its digest"):
        prepare_run_folder(run, other, force=False)


def test_a_config_json_from_before_digests_still_loads_and_resumes(tmp_path):
    import shutil
    from pathlib import Path

    from spread.training.config import load_run_config
    from spread.training.run_folder import prepare_run_folder

    archived = Path(__file__).parent.parent / "docs" / "results" / "libero24" / "libero_object"
    source = next(archived.glob("*/default/seed0/config.json"))
    assert "content_sha256" not in json.loads(source.read_text())  # an archive's: written before digests
    cfg = load_run_config(source.parent)
    (tmp_path / "run").mkdir()
    shutil.copyfile(source, tmp_path / "run" / "config.json")
    prepare_run_folder(tmp_path / "run", cfg.to_dict(), force=False)  # the same run: no refusal
    assert "content_sha256" in json.loads((tmp_path / "run" / "config.json").read_text())  # signed now
