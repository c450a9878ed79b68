"""Paired comparisons: methods compared block by block, where a block is one shared first stage.

Runs that loaded one first stage (one benchmark, seed and training config, the same snapshot)
differ only from the second task on, so the difference of two methods within a block removes the
first stage's share of the variation, which between seeds is as large as a method's effect
(docs/findings.md). For every two variants of a report group that meet in at least two blocks,
the report gives the per-block differences of each quantity, their mean with a 95 % t-interval,
and a two-sided sign-flip p-value: under "no difference" each block's difference is as likely to
have either sign, so p is the share of the 2^n sign assignments whose mean is at least as far
from zero as the one observed (exact up to ``EXACT_UP_TO`` blocks, else a seeded sample).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field

import numpy as np

from spread.report.aggregate import DRIFT_MODALITIES, RUN_QUANTITIES, ReportGroup, mean_drift, method_sort_key
from spread.report.first_stages import _first_stage, _training_config
from spread.results import RunResult

# what each block difference is taken of, in the order of the table (metrics as percentages)
PAIRED_QUANTITIES: dict[str, tuple[str, float]] = {
    "auc": ("AUC", 100.0),
    "nbt": ("NBT", 100.0),
    "fwt": ("FWT", 100.0),
    "final": ("final success", 100.0),
    "fresh": ("fresh tasks", 1.0),
}
# and each modality's mean drift over task changes, in its own table (lower: its features moved less)
DRIFT_QUANTITIES: dict[str, str] = {f"drift_{m}": m for m in DRIFT_MODALITIES}
# every quantity's factor to the tables' units (drift as it is)
SCALES = {q: scale for q, (_, scale) in PAIRED_QUANTITIES.items()} | dict.fromkeys(DRIFT_QUANTITIES, 1.0)
EXACT_UP_TO = 16  # blocks: 2^16 sign assignments are enumerated; beyond, SAMPLED_FLIPS are drawn
SAMPLED_FLIPS = 200_000


def t_quantile(probability: float, df: int) -> float:
    """Student's t quantile for ``probability`` in (0.5, 1), by bisection on its CDF.

    The CDF is 1 - I_x(df/2, 1/2) / 2 with x = df / (df + t^2); the regularised incomplete beta is
    integrated numerically (substituting u^(2/df) removes the endpoint singularity), enough for
    four digits at every df >= 1.
    """
    if not 0.5 < probability < 1 or df < 1:
        raise ValueError(f"t_quantile needs 0.5 < probability < 1 and df >= 1, got {probability}, {df}")
    a, b = df / 2.0, 0.5
    log_beta = math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)

    def upper_tail(t: float) -> float:  # P(T > t) = I_x(a, b) / 2
        x = df / (df + t * t)
        # I_x(a, b) = x^a / (a B(a, b)) * int_0^1 (1 - x v^(1/a))^(b-1) dv, midpoint rule
        v = (np.arange(20_000) + 0.5) / 20_000
        integral = np.mean((1.0 - x * v ** (1.0 / a)) ** (b - 1.0))
        return 0.5 * math.exp(a * math.log(x) - log_beta) / a * integral

    low, high = 0.0, 1.0
    while upper_tail(high) > 1 - probability:
        high *= 2
    for _ in range(60):
        middle = (low + high) / 2
        low, high = (middle, high) if upper_tail(middle) > 1 - probability else (low, middle)
    return (low + high) / 2


def sign_flip_p(differences: np.ndarray, seed: int = 0) -> float:
    """Two-sided sign-flip p-value of the mean of paired ``differences`` (1.0 when all are zero)."""
    d = np.asarray(differences, dtype=float)
    if not len(d):
        return float("nan")
    observed = abs(d.mean())
    if len(d) <= EXACT_UP_TO:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))
    else:
        signs = np.random.default_rng(seed).choice((1.0, -1.0), size=(SAMPLED_FLIPS, len(d)))
    means = np.abs(signs @ d) / len(d)
    return float(np.mean(means >= observed - 1e-12 * max(1.0, observed)))


@dataclass
class PairedStat:
    quantity: str
    differences: list[float]  # per block, in the table's units

    @property
    def n(self) -> int:
        return len(self.differences)

    @property
    def mean(self) -> float:
        return float(np.mean(self.differences))

    @property
    def interval(self) -> tuple[float, float]:
        """95 % t-interval of the mean difference (NaN for fewer than two blocks)."""
        if self.n < 2:
            return float("nan"), float("nan")
        half = t_quantile(0.975, self.n - 1) * float(np.std(self.differences, ddof=1)) / math.sqrt(self.n)
        return self.mean - half, self.mean + half

    @property
    def p(self) -> float:
        return sign_flip_p(np.array(self.differences))

    def to_dict(self) -> dict:
        low, high = self.interval
        finite = lambda v: v if math.isfinite(v) else None  # noqa: E731 -- JSON has no NaN
        return {
            "n": self.n, "mean": self.mean, "ci95": [finite(low), finite(high)], "p_sign_flip": self.p,
            "differences": self.differences,
        }  # fmt: skip


@dataclass
class PairedComparison:
    """``a`` minus ``b`` over the blocks where both ran."""

    a: str
    b: str
    blocks: list[str]  # "benchmark seed s"
    stats: dict[str, PairedStat] = field(default_factory=dict)
    by: str = "first stage"  # or "seed": the two never shared a first stage, so blocks are seeds

    @property
    def name(self) -> str:
        return f"{self.a} − {self.b}" + (" (by seed)" if self.by == "seed" else "")


def block_of(run: RunResult) -> str:
    """A run's block: the first-stage snapshot it trained or loaded (its cache key), or else its
    benchmark, seed, preset, training config and first-stage results, which runs of one first stage
    share."""
    key = run.first_stage.get("key")
    if key:
        return f"key:{key}"
    identity = [run.benchmark, run.seed, run.preset, _training_config(run), _first_stage(run)]
    return json.dumps(identity, sort_keys=True, default=str)


def _value(run: RunResult, quantity: str) -> float | None:
    if quantity in DRIFT_QUANTITIES:
        return mean_drift(DRIFT_QUANTITIES[quantity])(run)
    if quantity in RUN_QUANTITIES:
        return RUN_QUANTITIES[quantity](run)
    value = run.metrics.get(quantity)
    return float(value) if isinstance(value, int | float) else None


def paired_comparisons(group: ReportGroup) -> list[PairedComparison]:
    """Every two variants of ``group`` that share at least two blocks, later method minus earlier
    (the paper's order: SPREAD minus ER), each with its per-block differences.

    Two methods' default variants that never share a first stage (BUDS and LOTUS learn their own;
    so do runs made apart) are paired by benchmark and seed instead, from one seed on: the same
    demonstrations, data order and evaluation seeds, but each its own first stage, whose share of
    the difference the pairing then keeps (``by="seed"``).
    """
    by_block: dict[str, dict[str, RunResult]] = {}  # block -> variant label -> run
    by_seed: dict[str, dict[str, RunResult]] = {}  # "benchmark seed s" -> default variant -> run
    order: dict[str, tuple] = {}
    defaults = {variant.label for variant in group.variants if not variant.diff}
    for variant in group.variants:
        order[variant.label] = (method_sort_key(variant.label), bool(variant.diff), variant.label)
        for run in variant.runs:
            if run.success_matrix and run.curves and run.curves[0]:
                by_block.setdefault(block_of(run), {})[variant.label] = run
                by_seed.setdefault(_block_label(run), {})[variant.label] = run
    labels = sorted(order, key=order.get)
    comparisons = []
    for first, second in itertools.combinations(labels, 2):
        a, b = second, first  # the later method minus the earlier one
        shared = [members for members in by_block.values() if a in members and b in members]
        if len(shared) >= 2:
            comparisons.append(_compare(a, b, shared, "first stage"))
        elif not shared and {a, b} <= defaults:
            seeds = [members for members in by_seed.values() if a in members and b in members]
            if seeds:
                comparisons.append(_compare(a, b, seeds, "seed"))
    return comparisons


def _compare(a: str, b: str, blocks: list[dict[str, RunResult]], by: str) -> PairedComparison:
    """``a`` minus ``b`` over ``blocks`` (each: variant label -> run), in block-label order."""
    blocks = sorted(blocks, key=lambda members: _block_label(members[a]))
    comparison = PairedComparison(a, b, [_block_label(members[a]) for members in blocks], by=by)
    for quantity, scale in SCALES.items():
        pairs = [(_value(members[a], quantity), _value(members[b], quantity)) for members in blocks]
        if all(x is not None and y is not None for x, y in pairs):
            comparison.stats[quantity] = PairedStat(quantity, [scale * (x - y) for x, y in pairs])
    return comparison


def _block_label(run: RunResult) -> str:
    return f"{run.benchmark} seed {run.seed}"


def block_benchmark(block: str) -> str:
    """The benchmark of a block label ("tabletop_goal seed 10" -> "tabletop_goal")."""
    return block.rsplit(" seed ", 1)[0]


def paired_markdown(comparisons: list[PairedComparison]) -> list[str]:
    """The paired table: one row per comparison, each quantity's mean [95 % interval], AUC's p."""
    if not comparisons:
        return []
    header = ["comparison", "blocks"] + [PAIRED_QUANTITIES[q][0] for q in PAIRED_QUANTITIES] + ["p (AUC)"]
    lines = [
        "#### Paired differences over shared first stages",
        "",
        "Each block is one first stage that both methods loaded; mean difference [95 % t-interval]"
        " over the blocks (metrics in points, fresh tasks in tasks), and the two-sided sign-flip"
        " p-value of the AUC difference.",
    ]

    def row(c: PairedComparison) -> str:
        cells = _row_cells(c, PAIRED_QUANTITIES, digits=1)
        auc = c.stats.get("auc")
        cells.append("–" if auc is None or auc.n < 2 else f"{auc.p:.3f}")
        return "| " + " | ".join(cells) + " |"

    first_stage = [row(c) for c in comparisons if c.by == "first stage"]
    if first_stage:
        lines += ["", *_table_head(header), *first_stage]
    by_seed = [row(c) for c in comparisons if c.by == "seed"]
    if by_seed:
        lines += [
            "",
            "Paired by seed only (the two methods never shared a first stage: the same demonstrations,"
            " data order and evaluation seeds, but each difference also holds the two first stages';"
            " no interval from one block):",
            "",
            *_table_head(header),
            *by_seed,
        ]
    return lines + [""] + _drift_markdown(comparisons) + _blocks_markdown(comparisons)


def _blocks_markdown(comparisons: list[PairedComparison]) -> list[str]:
    """Each comparison's differences block by block, then, where its blocks span several
    benchmarks, each benchmark's mean and range (a few blocks each: no interval)."""
    header = ["comparison", "block"] + [PAIRED_QUANTITIES[q][0] for q in PAIRED_QUANTITIES]
    lines = ["Per block (differences in the same units):", "", *_table_head(header)]
    per_benchmark: list[str] = []
    for c in comparisons:
        for i, block in enumerate(c.blocks):
            cells = [c.name, block]
            cells += [f"{c.stats[q].differences[i]:+.1f}" if q in c.stats else "–" for q in PAIRED_QUANTITIES]
            lines.append("| " + " | ".join(cells) + " |")
        benchmarks = sorted({block_benchmark(block) for block in c.blocks})
        if len(benchmarks) < 2:
            continue
        for benchmark in benchmarks:
            rows = [i for i, block in enumerate(c.blocks) if block_benchmark(block) == benchmark]
            cells = [c.name, benchmark, str(len(rows))]
            for q in PAIRED_QUANTITIES:
                if q not in c.stats:
                    cells.append("–")
                    continue
                values = [c.stats[q].differences[i] for i in rows]
                cells.append(f"{np.mean(values):+.1f} ({min(values):+.1f} to {max(values):+.1f})")
            per_benchmark.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if per_benchmark:
        header = ["comparison", "benchmark", "blocks"] + [PAIRED_QUANTITIES[q][0] for q in PAIRED_QUANTITIES]
        lines += [
            "Per benchmark: the mean difference (smallest to largest block), without an interval",
            "",
            *_table_head(header),
            *per_benchmark,
            "",
        ]
    return lines


def _drift_markdown(comparisons: list[PairedComparison]) -> list[str]:
    """Each modality's drift difference per comparison, where both methods recorded drift."""
    rows = [c for c in comparisons if any(q in c.stats for q in DRIFT_QUANTITIES)]
    if not rows:
        return []
    header = ["comparison", "blocks"] + [f"{m} drift" for m in DRIFT_MODALITIES]
    lines = [
        "Drift per modality (the mean over task changes of the distance between consecutive policies'"
        " features on the fixed probe batch): mean difference [95 % t-interval] over the blocks;"
        " negative is the first method's features moving less.",
        "",
        *_table_head(header),
    ]
    for c in rows:
        lines.append("| " + " | ".join(_row_cells(c, DRIFT_QUANTITIES, digits=2)) + " |")
    return lines + [""]


def _table_head(header: list[str]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]


def _row_cells(c: PairedComparison, quantities, digits: int) -> list[str]:
    """The comparison, its block count, and each quantity's mean [95 % interval] ("–" where absent)."""
    cells = [c.name, str(len(c.blocks))]
    for quantity in quantities:
        stat = c.stats.get(quantity)
        if stat is None:
            cells.append("–")
            continue
        low, high = stat.interval
        interval = f" [{low:+.{digits}f}, {high:+.{digits}f}]" if stat.n > 1 else ""
        cells.append(f"{stat.mean:+.{digits}f}{interval}")
    return cells


def paired_summary(comparisons: list[PairedComparison]) -> list[dict]:
    return [
        {"a": c.a, "b": c.b, "by": c.by, "blocks": c.blocks, **{q: s.to_dict() for q, s in c.stats.items()}}
        for c in comparisons
    ]
