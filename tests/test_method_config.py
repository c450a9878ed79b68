"""A method owns its settings: declared groups, the keys each method reads, validation, --help (issue 23)."""

import ast
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import pytest

import spread.algos
from spread.algos import build_method, method_keys, method_names, method_settings, register
from spread.algos import settings as S
from spread.cli import main
from spread.training.config import AlgoConfig, ConfigError, resolve_config

ALGOS_DIR = Path(spread.algos.__path__[0])
REPLAY = {"n_memories", "memory_selection", "replay_batch_size"}
DISTILLATION = {
    "rank",
    "lambda_image",
    "lambda_text",
    "lambda_extra",
    "lambda_policy",
    "policy_samples",
    "feature_reduction",
    "policy_reduction",
    "teacher_mode",
    "distill_on",
}
EXPECTED_KEYS = {
    "sequential": set(),
    "multitask": set(),
    "er": REPLAY,
    "ewc": {"ewc_lambda", "ewc_gamma"},
    "packnet": {"prune_fraction", "post_prune_epochs"},
    "m2distill": REPLAY | DISTILLATION,  # M2Distill fixes the distance (L2) and keeps every sample
    "spread": REPLAY | DISTILLATION | {"distill_kind", "top_fraction"},
    "lotus": {f.name for f in dataclasses.fields(S.SkillSettings)},
    "buds": {f.name for f in dataclasses.fields(S.SkillSettings)},
}


def _imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at any depth (under TYPE_CHECKING or in a function too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_the_algos_package_imports_nothing_from_training():
    files = sorted(ALGOS_DIR.glob("*.py"))
    assert len(files) > 5
    for path in files:
        bad = {
            m for m in _imported_modules(path) if m == "spread.training" or m.startswith("spread.training.")
        }
        assert not bad, f"spread/algos/{path.name} imports {sorted(bad)}"
    code = (
        "import importlib, pkgutil, sys, spread.algos\n"
        "for info in pkgutil.iter_modules(spread.algos.__path__):\n"
        "    importlib.import_module('spread.algos.' + info.name)\n"
        "print(sorted(m for m in sys.modules if m.startswith('spread.training')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_config_reads_the_settings_without_loading_the_methods():
    """`spread.training.config` stays light: the settings module imports no torch."""
    code = (
        "import sys, spread.training.config\n"
        "print('torch' in sys.modules, 'spread.algos.base' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_method_keys_of_every_method():
    assert set(method_names()) == set(EXPECTED_KEYS)
    for name, keys in EXPECTED_KEYS.items():
        assert method_keys(name) == frozenset(keys | {"name"}), name
    assert method_settings("spread") == (S.ReplaySettings, S.DistillationSettings, S.SpreadSettings)
    assert method_settings("sequential") == ()
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        method_keys("nope")


def _recording(name: str) -> tuple[AlgoConfig, set[str]]:
    read: set[str] = set()

    class Recording(AlgoConfig):
        def __getattribute__(self, key: str):
            if not key.startswith("_"):
                read.add(key)
            return super().__getattribute__(key)

    return Recording(name=name), read


def test_a_builder_reads_exactly_its_registered_keys():
    """What a builder reads of a flat config (recorded) is what its method registered."""
    for name in method_names():
        cfg, read = _recording(name)
        build_method(cfg)
        assert read == method_keys(name), name


def test_a_builder_reading_an_unregistered_key_and_an_undeclared_group_are_refused():
    @register("_reads_rank")  # registers no group
    def build(cfg):
        return cfg.rank

    try:
        with pytest.raises(AttributeError, match="reads algo.rank, which none of its registered"):
            build_method(AlgoConfig(name="_reads_rank"))
    finally:
        from spread.algos import base

        del base._REGISTRY["_reads_rank"], base._SETTINGS["_reads_rank"]

    @dataclasses.dataclass
    class Elsewhere:
        knob: int = 1

    with pytest.raises(ValueError, match="Elsewhere is not a settings group"):
        register("_elsewhere", settings=(Elsewhere,))


def test_algo_config_is_every_group_flat_with_the_previous_defaults():
    defaults = {
        "name": "sequential",
        "n_memories": 1000,
        "memory_selection": "first",
        "replay_batch_size": 32,
        "ewc_lambda": 50000.0,
        "ewc_gamma": 0.9,
        "prune_fraction": 0.75,
        "post_prune_epochs": 50,
        "distill_kind": "subspace",
        "rank": 48,
        "lambda_image": 0.005,
        "lambda_text": 0.005,
        "lambda_extra": 0.005,
        "lambda_policy": 0.003,
        "policy_samples": 10,
        "top_fraction": 0.9,
        "feature_reduction": "sum",
        "policy_reduction": "mean",
        "teacher_mode": "eval",
        "distill_on": "batch",
        # SkillSettings (BUDS, LOTUS): LOTUS's code and README values
        "skill_features": "pixels",
        "agglomeration_step": 10,
        "skill_k": 2,
        "skill_min_length": 30,
        "skill_footprint_scale": 0.01,
        "subgoal_horizon": 30,
        "skill_epochs": 50,
        "skill_steps_per_epoch": 0,
        "skill_batch_size": 32,
        "skill_lr": 1e-4,
        "meta_lr": 1e-4,
        "meta_every": 5,
        "replay_demos": 1,
    }
    got = dataclasses.asdict(AlgoConfig())
    assert got == defaults
    assert all(type(got[k]) is type(v) for k, v in defaults.items())
    grouped = {f.name for group in S.SETTINGS_GROUPS for f in dataclasses.fields(group)}
    assert grouped | {"name"} == set(defaults)
    for group in S.SETTINGS_GROUPS:
        for f in dataclasses.fields(group):
            assert f.metadata.get("help"), f"{group.__name__}.{f.name} has no help text"


def test_a_literal_choice_and_a_range_are_refused_with_the_key_named():
    with pytest.raises(ConfigError, match=r"^algo.distill_on='x' is not valid; choose from batch, replay$"):
        resolve_config("tabletop_object", "spread", overrides=["algo.distill_on=x"])
    with pytest.raises(ConfigError, match=r"^algo.rank=-1 is out of range; valid range \[0, inf\)$"):
        resolve_config("tabletop_object", "spread", overrides=["algo.rank=-1"])


FIELDS = [(g, f) for g in S.SETTINGS_GROUPS for f in dataclasses.fields(g)]


@pytest.mark.parametrize("group, field", FIELDS, ids=[f"{g.__name__}.{f.name}" for g, f in FIELDS])
def test_every_declared_choice_and_range_is_enforced(group, field):
    """From the declarations alone: a value outside is refused, the edges inside are accepted."""
    key = f"algo.{field.name}"
    method = next(name for name in method_names() if group in method_settings(name))  # one that reads it
    options = S.choices(S.field_types(group)[field.name])
    if options is not None:
        for option in options:
            resolve_config("tabletop_object", method, overrides=[f"{key}={option}"])
        listed = ", ".join(options)
        with pytest.raises(ConfigError, match=f"{key}='bogus' is not valid; choose from {listed}$"):
            resolve_config("tabletop_object", method, overrides=[f"{key}=bogus"])
        return
    low, high, low_open, high_open = S.value_range(field)
    is_int = S.field_types(group)[field.name] is int
    step = 1 if is_int else 1e-3
    outside = [low - step if not low_open else low, math.nan]
    if high is not None:
        outside.append(high + step if not high_open else high)
    for value in outside:
        if is_int and value != value:
            continue
        text = str(int(value) if is_int else float(value))
        with pytest.raises(ConfigError, match=rf"{key}=.* is out of range; valid range [\[(]"):
            resolve_config("tabletop_object", method, overrides=[f"{key}={text}"])


def test_train_help_lists_each_methods_algo_keys_with_their_help(capsys):
    with pytest.raises(SystemExit) as done:
        main(["train", "--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    epilog = out[out.index("algo.* keys") :]
    sections = epilog.split("\n\n")
    listed: dict[str, set[str]] = {name: set() for name in method_names()}
    for section in sections[1:]:
        header, *rows = section.strip("\n").splitlines()
        names = header.strip().split(" -- ")[0].split(", ")
        keys = {row.split()[0].split("=")[0][len("algo.") :] for row in rows if row.startswith("    algo.")}
        for name in names:
            listed[name] |= keys
    for name in method_names():
        assert listed[name] == method_keys(name) - {"name"}, name
    assert f"{', '.join(n for n in method_names() if not method_settings(n))}: none" in sections[0]
    flat = " ".join(epilog.split())
    for group in S.SETTINGS_GROUPS:
        for f in dataclasses.fields(group):
            assert " ".join(S.describe(group, f).split()) in flat, f.name
    assert "algo.distill_on=batch" in epilog and "batch | replay:" in flat
    assert "algo.rank=48" in epilog and "int in [0, inf):" in flat
