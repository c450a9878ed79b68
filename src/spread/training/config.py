"""Typed, locked run configuration: dataclass sections, presets and dotted overrides.

A run is fully described by one ``RunConfig`` (saved resolved in ``OUT/config.json``). Keys are
locked: an unknown key is an error that lists the valid ones, and every value is checked before
any work starts (``validate``), so a typo never silently trains the wrong thing.

Presets:
  ``paper``  LIBERO's training defaults and the SPREAD paper's per-suite loss weights.
  ``quick``  a laptop CPU on the tabletop suites: small policy, 32x32 images, 3 tasks, few epochs.
  ``long``   ``quick`` over all 10 tasks of a suite with a LIBERO-proportioned replay memory.
  ``libero-cpu``  the first 3 tasks of a real LIBERO suite at 64 px in about 3 hours on 2 cores.
  ``smoke``  the smallest run that still exercises every stage (seconds).

The ``algo`` section is built from the settings groups the methods declare
(spread/algos/settings.py): one flat dataclass of ``name`` and every group's fields, validated
from their declarations (``Literal`` choices, ``setting`` ranges, a group's own ``check``). A run's
config.json holds its method's keys only, an override of another method's key is refused naming
the methods that read it, and a preset's keys go to the methods that read them.
"""

from __future__ import annotations

import dataclasses
import json
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from spread.algos import settings as algo_settings
from spread.algos.settings import setting
from spread.integrity import CHANGED, DIGEST_KEY, digest_matches


def algo_names() -> tuple[str, ...]:
    """The registered methods' names (every module of spread.algos), read when asked for, because
    the registry imports torch and this module must not; adding a method is one file."""
    from spread.algos.base import method_names

    return method_names()


PROTOCOL_NAMES = ("sequential", "pretrain-then-sequential")
SEED_MAX = 2**32 - 1  # numpy's seeds are 32-bit
# PolicyConfig's own floor: the trunk's three stride-2 stages leave a 1x1 feature map at 8 px
MIN_IMAGE_SIZE = 8


class ConfigError(ValueError):
    """A configuration key or value that cannot be used; the message names it."""


# Every key declares its default, its help text and its valid choices (a Literal) or range, once:
# `validate` checks them all the same way and `spread train --help` prints them.
@dataclass
class DataConfig:
    """demonstrations and windows"""

    demo_dir: str = setting("", "demo folder; '' = a cache next to OUT (trainer.resolve_demo_dir)")
    n_demos: int = setting(50, "demonstrations per task (LIBERO: 50)", min=1)
    seq_len: int = setting(10, "window length in steps (LIBERO: 10)", min=1)
    image_size: int = setting(
        128, "demo and evaluation image size in px (LIBERO: 128; the policy's floor is 8)", min=MIN_IMAGE_SIZE
    )


def _algo_config() -> type:
    """``AlgoConfig``: ``name`` plus the fields of every settings group, flat (``algo.rank``)."""
    fields: list[tuple[str, Any, Any]] = [
        ("name", str, field(default="sequential", metadata={"help": "the method (spread train --algo)"}))
    ]
    owner: dict[str, str] = {}
    for group in algo_settings.SETTINGS_GROUPS:
        types_ = algo_settings.field_types(group)
        for f in dataclasses.fields(group):
            if f.name == "name" or f.name in owner:
                raise TypeError(
                    f"algo.{f.name} of {group.__name__} is already declared by {owner.get(f.name)}"
                )
            owner[f.name] = group.__name__
            fields.append((f.name, types_[f.name], field(default=f.default, metadata=f.metadata)))
    cls = dataclasses.make_dataclass("AlgoConfig", fields)
    cls.__module__, cls.__qualname__ = __name__, "AlgoConfig"  # pickled with the RunConfig
    cls.__doc__ = "The ``algo`` section: the method's name and every settings group's keys, flat."
    return cls


AlgoConfig = _algo_config()


@dataclass
class TrainConfig:
    """optimisation and augmentation"""

    n_epochs: int = setting(50, "epochs per task (LIBERO: 50)", min=1)
    first_stage_epochs: int = setting(
        0, "epochs of the first stage (a policy from scratch); 0 = n_epochs", min=0
    )
    batch_size: int = setting(32, "windows per batch, before replay (LIBERO: 32)", min=1)
    lr: float = setting(1e-4, "AdamW learning rate (LIBERO: 1e-4)", min=0, min_open=True)
    weight_decay: float = setting(1e-4, "AdamW weight decay (LIBERO: 1e-4)", min=0)
    lr_min: float = setting(1e-5, "cosine annealing floor, at most lr (LIBERO: 1e-5)", min=0)
    warmup_steps: int = setting(
        0, "linear lr warm-up over the first steps of every stage that starts from a trained policy "
        "(0 = none, LIBERO)", min=0,
    )  # fmt: skip
    warmup_first_stage: bool = setting(False, "warm up the first stage too (its policy is fresh)")
    grad_clip: float = setting(100.0, "gradient norm clip; 0 = none (LIBERO: 100)", min=0)
    zero_shot_pass: bool = setting(
        True, "LIBERO's epoch 0: a no-grad train-mode pass over the new task before its zero-shot "
        "evaluation, which moves BatchNorm's running statistics",
    )  # fmt: skip
    audit_every: int = setting(
        0, "every N steps, each loss term's gradient norm and its cosine with BC's into "
        "results.json['audit']; 0 = off", min=0,
    )  # fmt: skip
    augment: bool = setting(True, "random translation + colour jitter (LIBERO's ResNet-T augmentation)")
    translation: int = setting(8, "translation augmentation in px (LIBERO: 8 of 128)", min=0)
    color_jitter: Literal["sample", "batch", "off"] = setting(
        "sample", "colour jitter: sample = one draw per sample (LIBERO ResNet-T's "
        "BatchWiseImgColorJitterAug), batch = one per batch, off = translation only",
    )  # fmt: skip
    max_steps_per_epoch: int = setting(0, "cap on optimizer steps per epoch; 0 = a full pass", min=0)
    deterministic: bool = setting(False, "torch deterministic algorithms (bit-identical CPU resume)")


@dataclass
class EvalConfig:
    """evaluation and model selection"""

    every: int = setting(
        5, "evaluate the current task every N epochs, at epoch 0 and the last (LIBERO: 5)", min=1
    )
    n_episodes: int = setting(20, "episodes per evaluation (LIBERO: 20)", min=1)
    max_steps: int = setting(600, "steps per episode; 0 = the benchmark's own horizon (LIBERO: 600)", min=0)
    n_envs: int = setting(20, "env worker processes; 0 = step the envs in this process (LIBERO: 20)", min=0)
    model_selection: Literal["official", "heldout"] = setting(
        "official",
        "init states that choose a stage's epoch: official = the test's (LIBERO), heldout = others",
    )
    keep: Literal["best", "last"] = setting(
        "best", "the policy a stage keeps: best evaluated epoch (LIBERO's lifelong methods) or last "
        "(LIBERO's multitask.yaml)",
    )  # fmt: skip
    heldout_episodes: int = setting(10, "episodes on held-out init states for model selection", min=1)


@dataclass
class PolicySection:
    """policy model"""

    size: Literal["paper", "small", "tiny"] = setting(
        "paper", "ResNet-T size (PolicyConfig presets; paper = LIBERO's)"
    )
    text_encoder: str = setting("minilm", "frozen sentence encoder of the task instructions (models.text)")
    eval_noise: Literal["full", "low"] = setting(
        "full", "evaluation actions: full = sample the GMM (LIBERO), low = its modes with a small fixed std "
        "(robomimic's low-noise evaluation)",
    )  # fmt: skip
    text_norm: Literal["none", "suite"] = setting(
        "none", "task embeddings: none = the encoder's (LIBERO), suite = centred on the suite's mean "
        "and scaled to unit RMS",
    )  # fmt: skip


@dataclass
class ProtocolConfig:
    """task stream"""

    name: Literal["sequential", "pretrain-then-sequential"] = setting(
        "sequential",
        "sequential (the SPREAD paper) or pretrain-then-sequential (LOTUS's: n_pretrain jointly)",
    )
    n_pretrain: int = setting(0, "first n tasks learned jointly (pretrain-then-sequential; LOTUS: 6)", min=0)
    task_order: int = setting(0, "index into the benchmark's task orders", min=0)
    n_tasks: int = setting(0, "tasks of the order to learn; 0 = all", min=0)


@dataclass
class DeviceConfig:
    """where it runs"""

    device: str = setting("auto", "auto | cpu | cuda | cuda:N")
    amp: Literal["auto", "bf16", "off"] = setting("auto", "mixed precision: auto = bf16 on CUDA")
    compile: bool = setting(False, "torch.compile the policy")
    num_threads: int = setting(0, "torch CPU threads; 0 = torch's default", min=0)
    sync_every: int = setting(
        0, "read the loss sums and the NaN guard back from the device every N steps; 0 = every step "
        "on the CPU, every 50 on a GPU", min=0,
    )  # fmt: skip


@dataclass
class LogConfig:
    """logging"""

    tensorboard: bool = setting(True, "TensorBoard event files in OUT/tb")
    wandb: bool = setting(False, "Weights & Biases (the wandb extra)")
    wandb_project: str = setting("spread", "W&B project")
    progress: bool = setting(True, "progress bars")
    videos: bool = setting(
        False, "film one episode of each stage-end evaluation: OUT/videos/*.mp4, and the log"
    )


@dataclass
class RunConfig:
    benchmark: str = "tabletop_object"
    seed: int = 0
    preset: str = "quick"
    data: DataConfig = field(default_factory=DataConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    policy: PolicySection = field(default_factory=PolicySection)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def to_dict(self) -> dict[str, Any]:
        """The config as config.json holds it: the ``algo`` section with its method's keys only."""
        data = dataclasses.asdict(self)
        keys = algo_keys_of(self.algo.name)
        if keys is not None:
            data["algo"] = {k: v for k, v in data["algo"].items() if k in keys}
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


# Per-suite loss weights from the SPREAD paper (Sec. IV-B): (lambda_policy, lambda_image=text=extra).
PAPER_WEIGHTS = {"object": (0.003, 0.005), "spatial": (0.005, 0.03), "goal": (0.01, 0.3)}

# Values accepted in place of numbers, per dotted key.
_ALIASES = {"algo.rank": {"full": 0}}


def suite_of(benchmark: str) -> str | None:
    """'object' | 'spatial' | 'goal' for the suites the paper tunes, else None."""
    for suite in PAPER_WEIGHTS:
        if benchmark.endswith("_" + suite):
            return suite
    return None


def _set_distillation_weights(cfg: RunConfig, lambda_p: float, lambda_feat: float) -> None:
    cfg.algo.lambda_policy = lambda_p
    cfg.algo.lambda_image = cfg.algo.lambda_text = cfg.algo.lambda_extra = lambda_feat


def _apply_paper_weights(cfg: RunConfig) -> None:
    suite = suite_of(cfg.benchmark)
    if suite is not None:
        _set_distillation_weights(cfg, *PAPER_WEIGHTS[suite])


# Presets as data: dotted keys set over the dataclass defaults (LIBERO's and the paper's, which
# are `paper`). Why each value: docs/training.md ("Presets and configuration keys", "How quick was
# sized"), where the measurements behind them are.
_QUICK: dict[str, Any] = {
    "data.image_size": 32,
    "data.seq_len": 4,
    "policy.size": "small",
    "policy.eval_noise": "low",  # robomimic's low-noise evaluation
    "policy.text_norm": "suite",  # left/right-of-the-plate embed 0.997 alike
    "algo.n_memories": 200,
    # one memory for every method, LIBERO's, so that a comparison is of methods, not of memories
    "algo.memory_selection": "first",
    # the paper's OBJECT weights on every suite: its SPATIAL / GOAL ones were tuned on LIBERO's features
    "algo.lambda_policy": PAPER_WEIGHTS["object"][0],
    "algo.lambda_image": PAPER_WEIGHTS["object"][1],
    "algo.lambda_text": PAPER_WEIGHTS["object"][1],
    "algo.lambda_extra": PAPER_WEIGHTS["object"][1],
    "algo.ewc_lambda": 5000.0,  # LIBERO's 50000 learnt nothing new here
    "algo.skill_epochs": 25,  # BUDS / LOTUS: their sub-skills train as many epochs as a task
    "algo.post_prune_epochs": 3,
    "train.n_epochs": 25,
    "train.lr": 3e-3,
    "train.lr_min": 3e-4,
    "train.warmup_steps": 100,  # every task after the first
    "train.translation": 4,  # of 32 px (LIBERO: 8 of 128)
    "eval.every": 5,
    "eval.n_episodes": 20,  # LIBERO's
    "eval.max_steps": 0,
    "eval.heldout_episodes": 5,
    "eval.n_envs": 20,  # one worker per episode
    "protocol.n_tasks": 3,
}
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": _QUICK,
    # the whole 10-task stream, a LIBERO-proportioned memory (1000 of a LIBERO task's ~5,000-15,000
    # windows; a tabletop task has ~3,700), the CPU budget spent on the fresh first task
    "long": {
        **_QUICK,
        "protocol.n_tasks": 0,
        "algo.n_memories": 500,
        # distil on the replayed windows only, the feature terms per element: on the 10-task
        # stream Eq. 2 summed forgot twice as much as ER, and on the whole batch the text term held a
        # new instruction where the one-task teacher put the old one (docs/findings.md)
        "algo.distill_on": "replay",
        "algo.feature_reduction": "mean",
        "train.first_stage_epochs": 25,
        "train.n_epochs": 5,
        # per-task curves at epochs 0, 2, 4, 5 (at eval.every 5 only 0 and 5: FWT near half of
        # c_kk, and model selection a choice between the zero-shot and the final policy)
        "eval.every": 2,
    },
    # real LIBERO on a 2-core laptop CPU: 64 px (rendering costs the same at any size, the policy
    # 2.5x more per step than at 32 px), 3 tasks, evaluation cut to what 3 hours allow
    "libero-cpu": {
        **_QUICK,
        "data.image_size": 64,
        "train.translation": 4,  # of 64 px, LIBERO's 8 of 128
        "algo.n_memories": 1000,  # LIBERO's
        "train.first_stage_epochs": 15,
        "train.n_epochs": 10,
        "eval.n_episodes": 10,
        "eval.max_steps": 300,  # twice a scripted demonstration's ~150 steps (LIBERO: 600)
        "eval.n_envs": 2,
        "protocol.n_tasks": 3,
    },
    # every stage once, in seconds
    "smoke": {
        "data.n_demos": 2,
        "data.image_size": 32,
        "data.seq_len": 4,
        "policy.size": "tiny",
        "algo.rank": 4,
        "algo.n_memories": 8,
        "algo.replay_batch_size": 4,
        "algo.post_prune_epochs": 1,
        "algo.policy_samples": 4,
        "algo.skill_epochs": 1,
        "algo.skill_steps_per_epoch": 2,
        "train.n_epochs": 1,
        "train.batch_size": 4,
        "train.max_steps_per_epoch": 2,
        "eval.every": 1,
        "eval.n_episodes": 2,
        "eval.max_steps": 10,
        "eval.n_envs": 0,
        "eval.heldout_episodes": 1,
        "protocol.n_tasks": 2,
        "log.tensorboard": False,
        "log.progress": False,
    },
}
PRESET_NAMES = tuple(PRESETS)
# per method, under every preset
METHOD_DEFAULTS: dict[str, dict[str, Any]] = {
    "multitask": {"eval.keep": "last"},  # LIBERO's multitask.yaml: no model selection
    # the SPREAD paper's D^k-hat, "memory exemplars uniformly sampled from previously learned
    # tasks"; ER and M2Distill keep LIBERO's first windows (the CPU presets give all one memory)
    "spread": {"algo.memory_selection": "uniform"},
}


def algo_keys_of(name: str) -> frozenset[str] | None:
    """The ``algo`` keys method ``name`` reads (``name`` included); None for a method this code does
    not know (an archived run of other code: all its keys are kept)."""
    try:
        from spread.algos import method_keys

        return method_keys(name)
    except (ImportError, ValueError):
        return None


def readers_of(leaf: str) -> list[str]:
    """The methods that read ``algo.<leaf>``."""
    from spread.algos import method_keys

    return [name for name in algo_names() if leaf in method_keys(name)]


def method_reads(algo: str, key: str) -> bool:
    """Whether method ``algo`` reads the dotted ``key``: every key outside ``algo``, and of the
    ``algo`` keys its own (all of them for a method this code does not know)."""
    keys = algo_keys_of(algo)
    return keys is None or not key.startswith("algo.") or key.removeprefix("algo.") in keys


def _check_read_by_method(cfg: RunConfig, key: str) -> None:
    """An ``algo`` key the run's method does not read is refused: it would be silently ignored."""
    if not method_reads(cfg.algo.name, key):
        readers = readers_of(key.removeprefix("algo."))
        who = f"read by {', '.join(readers)}" if readers else "read by no method"
        raise ConfigError(f"{key} is {who}, not by {cfg.algo.name}, which would ignore it")


def set_key(cfg: RunConfig, key: str, value: Any) -> None:
    """Set dotted ``key`` (a typed value, not text) on ``cfg``; an unknown key is a ConfigError."""
    *sections, leaf = key.split(".")
    target: Any = cfg
    for part in sections:
        if not dataclasses.is_dataclass(target) or part not in _sections_of(target):
            raise _unknown_key(key, cfg)
        target = getattr(target, part)
    if not dataclasses.is_dataclass(target) or leaf not in _sections_of(target):
        raise _unknown_key(key, cfg)
    setattr(target, leaf, value)


def make_preset(preset: str, benchmark: str, algo: str, seed: int = 0) -> RunConfig:
    """The preset's config for (benchmark, algo, seed), before user overrides."""
    if preset not in PRESET_NAMES:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESET_NAMES)}")
    cfg = RunConfig(benchmark=benchmark, seed=seed, preset=preset)
    cfg.algo.name = algo
    _apply_paper_weights(cfg)
    for key, value in {**METHOD_DEFAULTS.get(algo, {}), **PRESETS[preset]}.items():
        if method_reads(algo, key):
            set_key(cfg, key, value)  # a preset is shared by the methods: each takes its own keys
    return cfg


def _sections(cfg: RunConfig) -> dict[str, Any]:
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def _valid_keys(cfg: RunConfig) -> list[str]:
    keys = []
    for name, value in _sections(cfg).items():
        if dataclasses.is_dataclass(value):
            keys += [f"{name}.{f.name}" for f in dataclasses.fields(value)]
        else:
            keys.append(name)
    return keys


def _did_you_mean(key: str, valid: typing.Sequence[str]) -> str:
    """ "did you mean algo.rank? " for the valid key nearest to ``key`` (difflib), or ""."""
    import difflib

    leaf = key.rsplit(".", 1)[-1]
    same_leaf = [v for v in valid if v.rsplit(".", 1)[-1] == leaf]  # rank=4 -> algo.rank
    nearest = same_leaf[:1] or difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
    if not nearest:  # a typo in the leaf only under another section: compare the leaves
        leaves = {v.rsplit(".", 1)[-1]: v for v in valid}
        nearest = [leaves[m] for m in difflib.get_close_matches(leaf, list(leaves), n=1, cutoff=0.75)]
    return f"did you mean {nearest[0]}? " if nearest else ""


def _unknown_key(key: str, cfg: RunConfig, quote: bool = True) -> ConfigError:
    valid = _valid_keys(cfg)
    name = repr(key) if quote else key
    return ConfigError(
        f"unknown config key {name}; {_did_you_mean(key, valid)}valid keys: {', '.join(valid)}"
    )


def _parse_value(key: str, text: str, field_type: Any) -> Any:
    aliases = _ALIASES.get(key, {})
    if text in aliases:
        return aliases[text]
    if isinstance(field_type, types.UnionType | typing._UnionGenericAlias):  # type: ignore[attr-defined]
        field_type = next(t for t in typing.get_args(field_type) if t is not type(None))
    try:
        if field_type is bool:
            lowered = text.lower()
            if lowered in ("1", "true", "yes", "on"):
                return True
            if lowered in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if field_type is int:
            return int(text)
        if field_type is float:
            return float(text)
    except ValueError:
        extra = f" or one of {sorted(aliases)}" if aliases else ""
        raise ConfigError(f"{key}={text!r}: expected a value of type {field_type.__name__}{extra}") from None
    return text


def apply_overrides(cfg: RunConfig, overrides: typing.Iterable[str]) -> RunConfig:
    """Apply ``section.key=value`` strings in place, each parsed to the field's declared type."""
    hints_cache: dict[type, dict[str, Any]] = {}
    for item in overrides:
        key, text = split_override(item)
        parts = key.split(".")
        target: Any = cfg
        for part in parts[:-1]:
            if not dataclasses.is_dataclass(target) or part not in _sections_of(target):
                raise _unknown_key(key, cfg)
            target = getattr(target, part)
        leaf = parts[-1]
        names = _sections_of(target) if dataclasses.is_dataclass(target) else {}
        if leaf not in names or dataclasses.is_dataclass(getattr(target, leaf)):
            raise _unknown_key(key, cfg)
        _check_read_by_method(cfg, key)
        cls = type(target)
        if cls not in hints_cache:
            hints_cache[cls] = typing.get_type_hints(cls)
        setattr(target, leaf, _parse_value(key, text, hints_cache[cls][leaf]))
    return cfg


def split_override(item: Any) -> tuple[str, str]:
    """``"algo.rank=32"`` -> ``("algo.rank", "32")``; anything else is a ConfigError naming it."""
    if not isinstance(item, str) or "=" not in item:
        raise ConfigError(f"override {item!r} is not of the form key=value (e.g. algo.rank=32)")
    key, text = item.split("=", 1)
    key = key.strip()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.]*", key):
        raise ConfigError(f"override {item!r}: {key!r} is not a dotted config key")
    return key, text.strip()


def _sections_of(obj: Any) -> dict[str, Any]:
    return {f.name: f for f in dataclasses.fields(obj)}


def from_dict(data: dict[str, Any]) -> RunConfig:
    """Rebuild a RunConfig from ``to_dict`` output; unknown keys are refused."""
    cfg = RunConfig()
    for name, value in data.items():
        if name not in _sections_of(cfg):
            sections = list(_sections_of(cfg))
            hint = _did_you_mean(name, sections)
            raise ConfigError(f"unknown config section {name!r}; {hint}valid: {', '.join(sections)}")
        current = getattr(cfg, name)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config section {name!r} must be a mapping, got {type(value).__name__}")
            for key in value:
                if key not in _sections_of(current):
                    raise _unknown_key(f"{name}.{key}", cfg, quote=False)
            setattr(cfg, name, type(current)(**value))
        else:
            setattr(cfg, name, value)
    return cfg


# the values a declared type takes (bool is an int to Python, never to a config)
_PLAIN_TYPES: dict[Any, tuple[type, ...]] = {int: (int,), float: (int, float), str: (str,), bool: (bool,)}


def _leaves(obj: Any, prefix: str = "") -> typing.Iterator[tuple[str, Any, Any]]:
    """(dotted key, value, declared type) of every field of ``obj`` and its sections."""
    declared = algo_settings.field_types(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value, declared[f.name]


def _check_types(cfg: RunConfig) -> None:
    """Every value of its declared type: a seed passed positionally, a config.json edited by hand."""
    for key, value, declared in _leaves(cfg):
        allowed = _PLAIN_TYPES.get(declared)  # a Literal's values are checked as choices
        if allowed and (not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed)):
            raise ConfigError(f"{key}={value!r}: expected a value of type {declared.__name__}")


def _check_choice(key: str, value: Any, choices: typing.Sequence[Any]) -> None:
    if value not in choices:
        raise ConfigError(f"{key}={value!r} is not valid; choose from {', '.join(map(str, choices))}")


def _check_range(
    key: str, value: float, low: float | None, high: float | None = None, low_open=False, high_open=False
) -> None:
    if algo_settings.out_of_range(value, low, high, low_open, high_open):
        valid = algo_settings.format_range(low, high, low_open, high_open)
        raise ConfigError(f"{key}={value!r} is out of range; valid range {valid}")


def _check_declared(prefix: str, section: Any) -> None:
    """Every field's declared choices (a ``Literal`` type) and range (``setting(min=, max=)``)."""
    declared = algo_settings.field_types(type(section))
    for f in dataclasses.fields(section):
        key, value = f"{prefix}.{f.name}", getattr(section, f.name)
        options = algo_settings.choices(declared[f.name])
        if options is not None:
            _check_choice(key, value, options)
        bounds = algo_settings.value_range(f)
        if bounds is not None:
            _check_range(key, value, *bounds)


def validate(cfg: RunConfig, feature_dim: int | None = None, n_benchmark_tasks: int | None = None) -> None:
    """Refuse impossible settings before any work, naming the key and the valid range or choices.

    ``feature_dim`` (the policy's latent size) bounds ``algo.rank``; ``n_benchmark_tasks`` bounds
    the protocol's task counts. Either may be None when not yet known.
    """
    from spread.benchmarks import BENCHMARK_NAMES
    from spread.models.text import TEXT_ENCODERS

    _check_types(cfg)
    _check_range("seed", cfg.seed, 0, SEED_MAX)
    _check_choice("benchmark", cfg.benchmark, BENCHMARK_NAMES)
    _check_choice("preset", cfg.preset, PRESET_NAMES)
    _check_choice("algo.name", cfg.algo.name, algo_names())
    _check_declared("algo", cfg.algo)  # every group's, whether or not this method reads it
    from spread.algos.base import method_settings

    for group in method_settings(cfg.algo.name):  # the checks a method's settings declare
        if hasattr(group, "check"):
            try:
                group.check(cfg.algo)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
    for name, section in _sections(cfg).items():
        if name != "algo" and dataclasses.is_dataclass(section):
            _check_declared(name, section)
    _check_choice("policy.text_encoder", cfg.policy.text_encoder, TEXT_ENCODERS)
    if not (cfg.device.device in ("auto", "cpu", "cuda") or cfg.device.device.startswith("cuda:")):
        raise ConfigError(
            f"device.device={cfg.device.device!r} is not valid; choose from auto, cpu, cuda, cuda:N"
        )
    if cfg.train.lr_min > cfg.train.lr:
        raise ConfigError(
            f"train.lr_min={cfg.train.lr_min} is above train.lr={cfg.train.lr}; the cosine schedule "
            "anneals from lr down to lr_min, so lr_min must not exceed lr"
        )
    reads_rank = "rank" in (algo_keys_of(cfg.algo.name) or {"rank"})
    if feature_dim is not None and reads_rank and cfg.algo.rank > feature_dim:
        raise ConfigError(
            f"algo.rank={cfg.algo.rank} is above the policy's feature size {feature_dim}; "
            f"valid range [0, {feature_dim}] (0 = full rank)"
        )
    if cfg.protocol.name == "sequential" and cfg.protocol.n_pretrain:
        raise ConfigError(
            "protocol.n_pretrain is only used with protocol.name=pretrain-then-sequential; set it to 0"
        )
    if cfg.protocol.name == "pretrain-then-sequential" and cfg.protocol.n_pretrain < 1:
        raise ConfigError("protocol.name=pretrain-then-sequential needs protocol.n_pretrain >= 1 (LOTUS: 6)")
    if n_benchmark_tasks is not None:
        n_tasks = cfg.protocol.n_tasks or n_benchmark_tasks
        if n_tasks > n_benchmark_tasks:
            raise ConfigError(
                f"protocol.n_tasks={cfg.protocol.n_tasks} exceeds the benchmark's {n_benchmark_tasks} tasks; "
                f"valid range [0, {n_benchmark_tasks}] (0 = all)"
            )
        if cfg.protocol.n_pretrain >= n_tasks and cfg.protocol.n_pretrain:
            raise ConfigError(
                f"protocol.n_pretrain={cfg.protocol.n_pretrain} leaves no task to learn sequentially; "
                f"valid range [1, {n_tasks - 1}]"
            )


def resolve_config(
    benchmark: str, algo: str, seed: int = 0, preset: str = "quick", overrides: typing.Iterable[str] = ()
) -> RunConfig:
    """Preset + overrides, validated (the parts that need no policy or benchmark object)."""
    cfg = make_preset(preset, benchmark, algo, seed)
    apply_overrides(cfg, overrides)
    validate(cfg)
    return cfg


def load_run_config(run_dir: str | Path) -> RunConfig:
    """A run folder's config.json, validated and its digest checked; one that cannot be used is a
    ConfigError naming it."""
    path = Path(run_dir) / "config.json"
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError) as exc:  # missing, unreadable, not UTF-8, not JSON
        raise ConfigError(f"{path}: not a readable JSON file ({exc})") from None
    if digest_matches(data) is False:  # an edit or a flipped bit would pass for the run's own value
        again = "rerunning the run's `spread train` command rewrites it from its results.json"
        raise ConfigError(f"{path}: {CHANGED} ({again})")
    try:
        if not isinstance(data, dict):
            raise ConfigError(f"expected a mapping of config sections, got {type(data).__name__}")
        cfg = from_dict({k: v for k, v in data.items() if k != DIGEST_KEY})  # a file before digests: none
        validate(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return cfg
