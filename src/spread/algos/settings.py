"""The ``algo.*`` settings, one small dataclass per group, each declared once with its parts' choices.

A method registers the groups its builder reads (``register("er", settings=(ReplaySettings,))`` in
base.py). The run's flat ``algo`` section (``spread.training.config.AlgoConfig``) is built from every
group here, and ``config.validate`` checks each value against its declaration:

  a choice      is a ``Literal[...]`` type: the valid values, in the order error messages list them
  a range       is ``setting(default, help, min=..., max=..., min_open=..., max_open=...)``
  the help text is ``setting``'s ``help``, which `spread train --help` lists per method

This module imports neither torch nor the rest of the package, so the config (and `spread --help`)
can read it without loading the methods. A new group is a dataclass added to ``SETTINGS_GROUPS``;
its field names must be new (the ``algo`` section is flat).
"""

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Literal

# Choices shared by the settings and the parts that take them (spread.algos.parts)
MemorySelection = Literal["uniform", "first"]
FeatureReduction = Literal["sum", "mean"]
PolicyReduction = Literal["mean", "sum"]
TeacherMode = Literal["eval", "train_stats"]
DistillOn = Literal["batch", "replay"]
DistillKind = Literal["subspace", "l2"]
StepFeatureName = Literal["pixels", "dinov2"]


def setting(
    default: Any,
    help: str,
    *,
    min: float | None = None,
    max: float | None = None,
    min_open: bool = False,
    max_open: bool = False,
) -> Any:
    """A settings field: its default, its help text and (for a number) its valid range."""
    metadata: dict[str, Any] = {"help": help}
    if min is not None or max is not None:
        metadata["range"] = (min, max, min_open, max_open)
    return dataclasses.field(default=default, metadata=metadata)


@dataclass
class ReplaySettings:
    """replay memory"""

    n_memories: int = setting(1000, "sequences remembered per old task (paper ER: 1000)", min=0)
    memory_selection: MemorySelection = setting(
        "first",
        "which windows of a task are remembered: first = the first n in demo order (LIBERO's ER, "
        "TruncatedSequenceDataset; paper preset's ER and M2Distill) or uniform = n drawn at random, "
        "seeded (the SPREAD paper's 'uniformly sampled' exemplars; paper preset's SPREAD)",
    )
    replay_batch_size: int = setting(
        32, "remembered windows concatenated to every batch, as LIBERO does", min=1
    )


@dataclass
class EWCSettings:
    """online EWC (LIBERO: lambda 50000, gamma 0.9)"""

    ewc_lambda: float = setting(50000.0, "weight of the EWC penalty lambda * sum F (theta - theta*)^2", min=0)
    ewc_gamma: float = setting(0.9, "online Fisher decay: F <- gamma F + F_new", min=0, max=1)


@dataclass
class PackNetSettings:
    """PackNet (LIBERO: prune 75 %, 50 post-prune epochs)"""

    prune_fraction: float = setting(
        0.75,
        "fraction of a task's weights freed (zeroed) at its end",
        min=0,
        max=1,
        min_open=True,
        max_open=True,
    )
    post_prune_epochs: int = setting(50, "epochs of finetuning after each pruning", min=0)


@dataclass
class DistillationSettings:
    """distillation from the previous stage's frozen policy (the teacher)"""

    rank: int = setting(
        48, "subspace rank of the feature terms; 0 (or 'full') = full rank (the feature size)", min=0
    )
    lambda_image: float = setting(0.005, "weight of distill/image (agentview + eye-in-hand latents)", min=0)
    lambda_text: float = setting(0.005, "weight of distill/text (the language latent)", min=0)
    lambda_extra: float = setting(0.005, "weight of distill/extra (joint + gripper latents)", min=0)
    lambda_policy: float = setting(0.003, "weight of distill/policy (the Monte Carlo policy KL)", min=0)
    policy_samples: int = setting(10, "B: actions sampled from the teacher per (sequence, step)", min=1)
    # docs/losses_and_metrics.md, "Distillation scale"
    feature_reduction: FeatureReduction = setting(
        "sum",
        "scale of the feature terms: sum = Eq. 2's squared Frobenius norm as printed, growing with "
        "D * N * L; mean = per element",
    )
    policy_reduction: PolicyReduction = setting(
        "mean",
        "scale of the policy KL: mean = Eq. 5's average over kept samples and states; sum = summed "
        "over the batch's states",
    )
    teacher_mode: TeacherMode = setting(
        "eval",
        "the teacher's forward: eval (BatchNorm running statistics, no dropout) or train_stats "
        "(BatchNorm on the batch's own statistics, as the student sees it; no dropout)",
    )
    distill_on: DistillOn = setting(
        "batch",
        "the windows the distillation terms see: batch = current + replayed (the paper's D^k u D^k-hat), "
        "replay = the replayed windows only (the teacher's forward then runs on those alone)",
    )

    @staticmethod
    def check(algo: Any) -> None:
        """What the ranges cannot say (``algo``: the flat section): ValueError names the keys."""
        if algo.distill_on == "replay" and algo.n_memories == 0:
            raise ValueError("algo.distill_on=replay needs a replay memory; algo.n_memories is 0")


@dataclass
class SpreadSettings:
    """SPREAD's own distillation choices"""

    distill_kind: DistillKind = setting(
        "subspace", "feature distance: subspace (SPREAD's Eq. 2) or l2 (M2Distill's; the paper's ablation)"
    )
    top_fraction: float = setting(
        0.9, "M = floor(top_fraction * B) most confident teacher samples kept", min=0, max=1, min_open=True
    )

    @staticmethod
    def check(algo: Any) -> None:
        if int(algo.top_fraction * algo.policy_samples) < 1:
            raise ValueError(
                f"algo.top_fraction={algo.top_fraction} x algo.policy_samples={algo.policy_samples} keeps "
                "no sample; raise either so that floor(top_fraction * policy_samples) >= 1"
            )


@dataclass
class SkillSettings:
    """skill discovery and hierarchical policy (BUDS, LOTUS; defaults from LOTUS's code and README)"""

    skill_features: StepFeatureName = setting(
        "pixels",
        "per-step features of skill discovery: pixels = pooled pixels + proprioception (offline), "
        "dinov2 = LOTUS's DINOv2 ViT-B/14 features (needs transformers and its weights)",
    )
    agglomeration_step: int = setting(10, "frames per leaf of the agglomeration tree", min=1)
    skill_k: int = setting(2, "K of the spectral clustering of segments into skills", min=1, max=20)
    skill_min_length: int = setting(
        30, "a skill whose segments average fewer frames is dissolved into its neighbours", min=0
    )
    skill_footprint_scale: float = setting(0.01, "scale of the segment footprints (rbf affinity)", min=0)
    subgoal_horizon: int = setting(30, "frames from a window's last step to its subgoal", min=0)
    skill_epochs: int = setting(50, "epochs of each sub-skill policy a stage trains", min=0)
    skill_steps_per_epoch: int = setting(0, "batches per sub-skill epoch; 0 = a full pass", min=0)
    skill_batch_size: int = setting(32, "windows per sub-skill batch", min=1)
    skill_lr: float = setting(1e-4, "AdamW learning rate of the sub-skill policies", min=0, min_open=True)
    meta_lr: float = setting(1e-4, "AdamW learning rate of the meta-controller", min=0, min_open=True)
    meta_every: int = setting(5, "steps between the meta-controller's decisions when acting", min=1)
    replay_demos: int = setting(1, "demonstrations of every old task replayed (LOTUS: 1)", min=0)


# Every group, in the order of the ``algo`` section's keys
SETTINGS_GROUPS: tuple[type, ...] = (
    ReplaySettings,
    EWCSettings,
    PackNetSettings,
    DistillationSettings,
    SpreadSettings,
    SkillSettings,
)


def group_title(group: type) -> str:
    """The group's one-line description (its docstring)."""
    return (group.__doc__ or group.__name__).strip().splitlines()[0]


def choices(field_type: Any) -> tuple[Any, ...] | None:
    """The values of a ``Literal[...]`` type, in declaration order; None for any other type."""
    return typing.get_args(field_type) if typing.get_origin(field_type) is Literal else None


def check_choice(what: str, value: Any, choice_type: Any) -> None:
    """ValueError unless ``value`` is one of the ``Literal`` ``choice_type``'s values (for a part
    built by hand, outside a validated config)."""
    options = choices(choice_type)
    if value not in options:
        raise ValueError(f"unknown {what} {value!r}; choose from {', '.join(map(str, options))}")


def value_range(field: dataclasses.Field) -> tuple[float | None, float | None, bool, bool] | None:
    """(min, max, min_open, max_open) declared by ``setting``, or None."""
    return field.metadata.get("range")


def format_range(
    low: float | None, high: float | None, low_open: bool = False, high_open: bool = False
) -> str:
    """``[0, inf)``, ``(0, 1]``, ...: the notation of the config's range errors."""
    left = "(" if low_open or low is None else "["
    right = ")" if high_open or high is None else "]"
    return f"{left}{'-inf' if low is None else low}, {'inf' if high is None else high}{right}"


def out_of_range(
    value: float, low: float | None, high: float | None, low_open=False, high_open=False
) -> bool:
    """Whether ``value`` lies outside the range (NaN always does)."""
    if value != value:
        return True
    if low is not None and (value <= low if low_open else value < low):
        return True
    return high is not None and (value >= high if high_open else value > high)


def field_types(group: type) -> dict[str, Any]:
    """Field name -> its resolved type (``Literal[...]`` for a choice)."""
    return typing.get_type_hints(group)


def describe(group: type, field: dataclasses.Field) -> str:
    """One line for `spread train --help`: type, choices or range, and the help text."""
    field_type = field_types(group)[field.name]
    options = choices(field_type)
    if options is not None:
        kind = " | ".join(map(str, options))
    else:
        kind = field_type.__name__
        bounds = value_range(field)
        if bounds is not None:
            kind += " in " + format_range(*bounds)
    return f"{kind}: {field.metadata.get('help', '')}"
