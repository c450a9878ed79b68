"""Grouping runs into comparable sets, and the per-step quantities the figures plot.

Runs are only ever averaged with runs of the same benchmark, protocol, model-selection mode
and preset, and of the same method *variant*: a run whose config differs from its method's
default (an ablation, a hyper-parameter change) is its own variant, labelled by the keys in
which it differs. Different seeds of one variant are what the mean ± s.e. is taken over.
"""

from __future__ import annotations

import functools
import json
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spread.metrics import aggregate_metrics, mean_stderr
from spread.results import METRIC_NAMES, Protocol, RunResult

# Config keys that never make two runs different methods: the seed is what we average over;
# paths, devices, parallelism and logging do not change the learning problem.
IGNORED_CONFIG_KEYS = frozenset(
    {"seed", "data.demo_dir", "eval.n_envs", "out", "out_dir", "output_dir", "run_dir", "force", "resume",
     "train.audit_every"}  # the audit measures gradients, it changes nothing the run learns
)  # fmt: skip
IGNORED_CONFIG_SECTIONS = ("device.", "log.")


# The paper's ablations, recognised by the last component of the differing config keys.
ABLATION_FAMILIES: dict[str, Callable[[str], bool]] = {
    "rank": lambda key: key == "rank" or key.endswith("_rank"),
    "top fraction": lambda key: "top_fraction" in key or "top_frac" in key,
    "loss components": lambda key: key.startswith("lambda") or key.endswith("_weight") or key == "weight",
    # how the terms are scaled: their reduction, with or without new weights (checked after "loss
    # components", so a change of weights alone stays there)
    "distillation scale": lambda key: key.endswith("_reduction") or key.startswith("lambda"),
}


@dataclass(frozen=True)
class GroupKey:
    """What must be equal for numbers to share one table."""

    protocol: Protocol
    model_selection: str
    preset: str

    @property
    def label(self) -> str:
        return f"protocol {self.protocol.label}, model selection {self.model_selection}, preset {self.preset}"

    @property
    def slug(self) -> str:
        protocol = self.protocol.name + (f"{self.protocol.n_pretrain}" if self.protocol.n_pretrain else "")
        return "_".join(_safe(part) for part in (protocol, self.model_selection, self.preset))


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-." else "-" for c in text)


def flatten_config(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists stay values."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten_config(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


@functools.cache
def algo_keys_read(algo: str) -> frozenset[str] | None:
    """The ``algo.*`` settings method ``algo``'s builder reads, or None when that cannot be told.

    Those of the settings groups the method registered (``spread.algos.method_keys``; a builder
    is given no other key); None for a method this installation does not know (an older run).
    """
    try:
        from spread.algos import method_keys
    except ImportError:
        return None
    try:
        return method_keys(algo)
    except ValueError:  # an unknown method: compare every setting
        return None


def comparable_config(config: dict[str, Any]) -> dict[str, Any]:
    """The flattened config keys that can make two runs of a method differ.

    Beside the ignored keys, an ``algo.*`` setting the method never reads (SPREAD's loss weights in
    a Sequential run) is dropped: a preset that changes it leaves such a run's learning unchanged.
    """
    flat = flatten_config(config)
    algo = flat.get("algo.name")
    read = algo_keys_read(algo) if isinstance(algo, str) else None
    return {
        k: v
        for k, v in flat.items()
        if k not in IGNORED_CONFIG_KEYS
        and k.rsplit(".", 1)[-1] not in IGNORED_CONFIG_KEYS
        and not k.startswith(IGNORED_CONFIG_SECTIONS)
        and (read is None or not k.startswith("algo.") or k[len("algo.") :] in read)
    }


def config_diff(config: dict[str, Any], reference: dict[str, Any]) -> dict[str, Any]:
    """Keys of ``config`` (flattened, comparable) whose values differ from ``reference``."""
    ours, theirs = comparable_config(config), comparable_config(reference)
    missing = object()
    keys = sorted(set(ours) | set(theirs))
    return {k: ours.get(k) for k in keys if ours.get(k, missing) != theirs.get(k, missing)}


def _signature(config: dict[str, Any]) -> str:
    return json.dumps(comparable_config(config), sort_keys=True, default=str)


def ablation_family(diff: dict[str, Any]) -> str:
    """The ablation family all differing keys belong to, or "other"."""
    leaves = [k.rsplit(".", 1)[-1] for k in diff]
    for family, matches in ABLATION_FAMILIES.items():
        if leaves and all(matches(leaf) for leaf in leaves):
            return family
    return "other"


# The names the paper's tables print; a method a user adds shows its registry key.
PAPER_METHOD_NAMES = {
    "sequential": "Sequential",
    "ewc": "EWC",
    "er": "ER",
    "buds": "BUDS",
    "lotus": "LOTUS",
    "packnet": "PackNet",
    "multitask": "Multitask",
    "m2distill": "M2Distill",
    "spread": "SPREAD",
}


def method_name(algo: str) -> str:
    return PAPER_METHOD_NAMES.get(algo, algo)


def variant_label(algo: str, diff: dict[str, Any], paper_name: bool = True) -> str:
    """E.g. "SPREAD (rank=16)"; with ``paper_name=False`` "spread (rank=16)" (for folder names)."""
    name = method_name(algo) if paper_name else algo
    if not diff:
        return name
    parts = []
    for key, value in diff.items():
        leaf = key.rsplit(".", 1)[-1]
        if ABLATION_FAMILIES["loss components"](leaf) and value in (0, 0.0):
            parts.append(f"no {leaf}")
        else:
            parts.append(f"{leaf}={value}")
    return f"{name} ({', '.join(parts)})"


# Table rows and figure legends list methods in the paper's order, baselines first.
PAPER_METHOD_ORDER = ("sequential", "ewc", "er", "buds", "lotus", "packnet", "m2distill", "spread")


# The paper's Table I column order; other suites follow alphabetically, each family together.
PAPER_SUITE_ORDER = ("object", "goal", "spatial")


def benchmark_sort_key(benchmark: str) -> tuple[str, int, str]:
    family, _, suite = benchmark.rpartition("_")
    position = PAPER_SUITE_ORDER.index(suite) if suite in PAPER_SUITE_ORDER else len(PAPER_SUITE_ORDER)
    return (family, position, benchmark)


def method_sort_key(label: str) -> tuple[int, str]:
    algo = label.split(" ", 1)[0].lower()
    position = PAPER_METHOD_ORDER.index(algo) if algo in PAPER_METHOD_ORDER else len(PAPER_METHOD_ORDER)
    return (position, label)


def in_paper_order(variants: list[Variant]) -> list[Variant]:
    return sorted(variants, key=lambda v: method_sort_key(v.label))


@dataclass
class Variant:
    """One method variant on one benchmark: the seeds that are averaged together."""

    benchmark: str
    algo: str
    diff: dict[str, Any]  # config keys differing from the method's default ({} = the default)
    runs: list[RunResult] = field(default_factory=list)  # complete runs, one per seed
    incomplete: list[RunResult] = field(default_factory=list)
    is_default: bool = True

    @property
    def label(self) -> str:
        return variant_label(self.algo, self.diff)

    @property
    def key_label(self) -> str:
        """The label under the method's registry key: stable in file names."""
        return variant_label(self.algo, self.diff, paper_name=False)

    @property
    def family(self) -> str:
        return "default" if not self.diff else ablation_family(self.diff)

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    def metric(self, name: str) -> tuple[float, float] | None:
        """Mean and standard error over seeds of a lifelong metric (fractions), or None."""
        if not self.runs:
            return None
        stats = aggregate_metrics([r.metrics for r in self.runs])[name]
        return stats["mean"], stats["stderr"]

    def quantity(self, name: str) -> tuple[float, float, int] | None:
        """Mean, standard error and count over the seeds that have it of ``RUN_QUANTITIES[name]``."""
        values = [v for v in (RUN_QUANTITIES[name](r) for r in self.runs) if v is not None]
        return (*mean_stderr(values), len(values)) if values else None


@dataclass
class ReportGroup:
    key: GroupKey
    variants: list[Variant]

    @property
    def benchmarks(self) -> list[str]:
        return sorted({v.benchmark for v in self.variants}, key=benchmark_sort_key)

    def main_variants(self) -> list[Variant]:
        """Rows of Table I: each method's default variant (or every variant when no default is known)."""
        return [v for v in self.variants if v.is_default]

    def ablations(self) -> dict[tuple[str, str, str], list[Variant]]:
        """(benchmark, algo, family) -> [default variant, ablated variants...] where ablations exist."""
        tables: dict[tuple[str, str, str], list[Variant]] = {}
        for variant in self.variants:
            if variant.is_default:
                continue
            default = next(
                (
                    v
                    for v in self.variants
                    if v.is_default
                    and not v.diff
                    and (v.benchmark, v.algo) == (variant.benchmark, variant.algo)
                ),
                None,
            )
            if default is None:
                continue
            rows = tables.setdefault((variant.benchmark, variant.algo, variant.family), [default])
            rows.append(variant)
        return tables


DefaultConfigFn = Callable[[RunResult], dict[str, Any] | None]


def trainer_default_config(run: RunResult) -> dict[str, Any] | None:
    """The resolved config the trainer would use for this run without overrides, if it can say."""
    try:
        from spread.training.config import ConfigError, make_preset
    except ImportError:
        return None
    try:
        return make_preset(run.preset, run.benchmark, run.algo, run.seed).to_dict()
    except ConfigError:  # an unknown preset or method (an older run): use the folder convention
        return None


def group_runs(
    runs: list[RunResult], default_config: DefaultConfigFn | None = trainer_default_config
) -> list[ReportGroup]:
    """Split runs into comparable groups and, within each, into method variants.

    A method's default variant is the one whose config equals ``default_config(run)`` (the
    trainer's resolved default); failing that, the one whose run folders sit in the method's own
    folder or in one named ``default`` (the sweep's layouts for no overrides), or the method's
    only variant. When none of
    these tells, every variant is a row of Table I, labelled by the keys in which it differs.
    """
    by_group: dict[GroupKey, dict[tuple[str, str], dict[str, list[RunResult]]]] = {}
    for run in runs:
        key = GroupKey(run.protocol, run.model_selection, run.preset)
        method = by_group.setdefault(key, {}).setdefault((run.benchmark, run.algo), {})
        method.setdefault(_signature(run.config), []).append(run)

    groups = []
    for key in sorted(by_group, key=lambda k: (k.protocol.name, k.protocol.n_pretrain, k.model_selection)):
        variants: list[Variant] = []
        by_algo: dict[str, list[Variant]] = {}
        for (benchmark, algo), by_signature in sorted(by_group[key].items()):
            reference = _reference_config(list(by_signature.values()), default_config)
            for members in by_signature.values():
                if reference is not None:
                    diff = config_diff(members[0].config, reference)
                    is_default = not diff
                else:
                    others = [m[0].config for m in by_signature.values() if m is not members]
                    diff, is_default = _union_diff(members[0].config, others), True
                variant = _make_variant(benchmark, algo, diff, members, is_default)
                variants.append(variant)
                by_algo.setdefault(algo, []).append(variant)
        for method_variants in by_algo.values():
            _same_labels_across_benchmarks(method_variants)
        groups.append(ReportGroup(key=key, variants=variants))
    return groups


def _same_labels_across_benchmarks(variants: list[Variant]) -> None:
    """Where a method's variants were told apart without its default, label every one of them, on
    every benchmark, by the same keys: a setting run on one suite alone (labelled by nothing
    there) and on another beside other settings (labelled by its keys) is one row, not two."""
    if any(not v.is_default for v in variants) or all(not v.diff for v in variants):
        return  # compared with a default (the trainer's, a `default` folder) or nothing to tell apart
    keys = sorted({k for v in variants for k in v.diff})
    for variant in variants:
        config = comparable_config((variant.runs + variant.incomplete)[0].config)
        variant.diff = {k: config.get(k) for k in keys}


def _reference_config(
    variants: list[list[RunResult]], default_config: DefaultConfigFn | None
) -> dict[str, Any] | None:
    """The config a method's variants are compared with, or None when no default can be told."""
    if default_config is not None:
        reference = default_config(variants[0][0])
        # use the trainer's default only when some variant is that default (an older trainer
        # version may resolve a config with other keys, which would make every run an ablation)
        if reference is not None and any(not config_diff(v[0].config, reference) for v in variants):
            return reference
    if len(variants) == 1:
        return variants[0][0].config
    for members in variants:
        # the sweep's layout for no overrides: <algo>/seed<k> (before 2026-12-24: <algo>/default/seed<k>)
        if any(run.run_dir.parent.name in ("default", run.algo) for run in members):
            return members[0].config
    return None


def _union_diff(config: dict[str, Any], others: list[dict[str, Any]]) -> dict[str, Any]:
    diff: dict[str, Any] = {}
    for other in others:
        diff.update(config_diff(config, other))
    return dict(sorted(diff.items()))


def _make_variant(benchmark, algo, diff, members: list[RunResult], is_default: bool) -> Variant:
    variant = Variant(benchmark=benchmark, algo=algo, diff=diff, is_default=is_default)
    seen: dict[int, RunResult] = {}
    for run in sorted(members, key=lambda r: str(r.path)):
        if not run.complete:
            variant.incomplete.append(run)
            continue
        if run.seed in seen:
            warnings.warn(
                f"{run.path}: seed {run.seed} of {variant.label} on {benchmark} already read from "
                f"{seen[run.seed].path}; using the first so no seed counts twice",
                stacklevel=2,
            )
            continue
        seen[run.seed] = run
        variant.runs.append(run)
    return variant


# ---- per-step quantities (from the success matrix; rows = after learning step τ) -------------


def _matrix(run: RunResult) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in run.success_matrix], dtype=float)


def seen_success_per_step(run: RunResult) -> np.ndarray:
    """After each step τ, the mean success over the tasks seen so far: mean_{k≤τ} c[τ, k]."""
    mat = _matrix(run)
    return np.array([mat[tau, : tau + 1].mean() for tau in range(mat.shape[0])])


FRESH_TASK_SUCCESS = 0.5  # a task counts as learnt fresh at this success in its own stage


def _final_success(run: RunResult) -> float | None:
    final = seen_success_per_step(run)[-1] if run.success_matrix else np.nan
    return float(final) if np.isfinite(final) else None


def _fresh_tasks(run: RunResult) -> float | None:
    diagonal = np.diag(_matrix(run)) if run.success_matrix else np.array([np.nan])
    return float((diagonal >= FRESH_TASK_SUCCESS).sum()) if np.isfinite(diagonal).all() else None


DRIFT_MODALITIES = ("agentview", "eye_in_hand", "language", "joint", "gripper")  # the paper's order


def mean_drift(modality: str) -> Callable[[RunResult], float | None]:
    """A run's mean over task changes of ``modality``'s drift (None where it recorded none)."""

    def of_run(run: RunResult) -> float | None:
        values = run.drift.get(modality) or []
        return float(np.mean(values)) if values else None

    return of_run


# What a run's lifelong metrics leave out: how good its last policy is on every task, how many
# tasks it learnt when they were fresh, and how far its features moved from one task to the next
# (the mean over task changes of results.json's drift, on its fixed probe batch).
RUN_QUANTITIES: dict[str, Callable[[RunResult], float | None]] = {
    "final": _final_success,
    "fresh": _fresh_tasks,
    "drift_agentview": mean_drift("agentview"),
    "drift_eye_in_hand": mean_drift("eye_in_hand"),
}


def forgetting_per_step(run: RunResult) -> np.ndarray:
    """After each step τ ≥ 1, the mean drop on earlier tasks: mean_{k<τ} (c[k, k] − c[τ, k]).

    Step 0 has no earlier task and is NaN. This is the per-step view the paper's NBT figure
    plots; the NBT in the tables is the per-task average LIBERO defines (spread.metrics).
    """
    mat = _matrix(run)
    out = np.full(mat.shape[0], np.nan)
    for tau in range(1, mat.shape[0]):
        out[tau] = np.mean([mat[k, k] - mat[tau, k] for k in range(tau)])
    return out


def per_task_metric(run: RunResult, name: str) -> np.ndarray | None:
    values = (run.metrics.get("per_task") or {}).get(name)
    return None if values is None else np.asarray(values, dtype=float)


def mean_stderr_over_seeds(series: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Element-wise mean and standard error of equally long per-seed series (NaN kept as NaN)."""
    stacked = np.vstack(series)
    means, errors = np.full(stacked.shape[1], np.nan), np.full(stacked.shape[1], np.nan)
    for j in range(stacked.shape[1]):
        column = stacked[:, j]
        if np.isfinite(column).all():
            means[j], errors[j] = mean_stderr([float(x) for x in column])
    return means, errors


__all__ = [
    "ABLATION_FAMILIES",
    "DRIFT_MODALITIES",
    "METRIC_NAMES",
    "RUN_QUANTITIES",
    "GroupKey",
    "ReportGroup",
    "Variant",
    "config_diff",
    "flatten_config",
    "forgetting_per_step",
    "group_runs",
    "mean_drift",
    "mean_stderr_over_seeds",
    "per_task_metric",
    "seen_success_per_step",
]
