"""Table I (methods × suites × {FWT, NBT, AUC}), the ablation tables and Table II (the last
policy's success, the fresh tasks learnt, the representation drift), as Markdown and LaTeX.

A table is built once as a :class:`Table` of numeric cells, then rendered; the best value of
each column is bold and the second underlined, in the metric's own direction (FWT and AUC
higher is better, NBT lower is better). Success rates are percent with one decimal, as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from spread.report.aggregate import (
    FRESH_TASK_SUCCESS,
    ReportGroup,
    Variant,
    comparable_config,
    method_name,
    method_sort_key,
)
from spread.results import METRIC_NAMES

DETAIL_NAMES = ("final", "fresh", "drift_agentview", "drift_eye_in_hand")  # Table II's, RUN_QUANTITIES'
HIGHER_IS_BETTER = {
    "fwt": True, "nbt": False, "auc": True,
    "final": True, "fresh": True, "drift_agentview": False, "drift_eye_in_hand": False,
}  # fmt: skip
HEADERS = {
    "fwt": "FWT", "nbt": "NBT", "auc": "AUC", "final": "final", "fresh": f"fresh ≥ {FRESH_TASK_SUCCESS}",
    "drift_agentview": "agentview drift", "drift_eye_in_hand": "eye-in-hand drift",
}  # fmt: skip
LATEX_HEADERS = {"fresh": rf"fresh $\geq$ {FRESH_TASK_SUCCESS}"}
# how a column's values print: success rates in percent, task counts and drift as they are
FORMATS = {"fresh": "{:.1f}", "drift_agentview": "{:.2f}", "drift_eye_in_hand": "{:.2f}"}
ARROWS = {True: "↑", False: "↓"}
LATEX_ARROWS = {True: r"$\uparrow$", False: r"$\downarrow$"}


@dataclass
class Cell:
    mean: float  # fraction
    stderr: float
    n: int
    rank: int | None = None  # 0 = best, 1 = second, in its column


@dataclass
class Table:
    title: str
    caption: str
    column_groups: list[str]  # e.g. benchmarks; each spans the metrics
    metrics: tuple[str, ...]
    row_labels: list[str]
    cells: list[list[Cell | None]]  # [row][group * len(metrics) + metric]
    notes: list[str] = field(default_factory=list)

    @property
    def columns(self) -> list[tuple[str, str]]:
        return [(group, metric) for group in self.column_groups for metric in self.metrics]


def _cell(variant: Variant | None, metric: str) -> Cell | None:
    if variant is None:
        return None
    if metric in DETAIL_NAMES:
        detail = variant.quantity(metric)
        return None if detail is None else Cell(mean=detail[0], stderr=detail[1], n=detail[2])
    value = variant.metric(metric)
    if value is None:
        return None
    return Cell(mean=value[0], stderr=value[1], n=len(variant.runs))


def rank_columns(table: Table) -> None:
    """Mark best (rank 0) and second (rank 1) per column; ties share a rank. Needs ≥ 2 rows."""
    for j, (_, metric) in enumerate(table.columns):
        column = [row[j] for row in table.cells if row[j] is not None]
        distinct = sorted({round(c.mean, 6) for c in column}, reverse=HIGHER_IS_BETTER[metric])
        if len(column) < 2:
            continue
        for cell in column:
            position = distinct.index(round(cell.mean, 6))
            cell.rank = position if position < 2 else None


def _common_n(table: Table) -> int:
    ns = [c.n for row in table.cells for c in row if c is not None]
    return max(ns) if ns else 0


def _per_suite_table(variants: list[Variant], metrics: tuple[str, ...], benchmarks: list[str]) -> tuple:
    """Row labels and cells: a row per variant label, a column group per benchmark."""
    labels = sorted({v.label for v in variants}, key=method_sort_key)
    cells = []
    for label in labels:
        row = []
        for benchmark in benchmarks:
            variant = next((v for v in variants if v.label == label and v.benchmark == benchmark), None)
            row.extend(_cell(variant, metric) for metric in metrics)
        cells.append(row)
    return labels, cells


def main_table(group: ReportGroup) -> Table:
    labels, cells = _per_suite_table(group.main_variants(), METRIC_NAMES, group.benchmarks)
    table = Table(
        title=f"Table I — {group.key.label}",
        caption=_caption(group, "Lifelong metrics per suite"),
        column_groups=group.benchmarks,
        metrics=METRIC_NAMES,
        row_labels=labels,
        cells=cells,
    )
    rank_columns(table)
    table.notes.extend(_incomplete_notes(group.variants))
    return table


def details_table(group: ReportGroup) -> Table:
    """Table II: every variant's last policy, fresh tasks and drift, beside Table I's metrics."""
    labels, cells = _per_suite_table(group.variants, DETAIL_NAMES, group.benchmarks)
    what = (
        "The last policy's mean success over every task (final, %), the tasks whose own stage left "
        f"them at {FRESH_TASK_SUCCESS:.0%} success or more (fresh), and the mean over task changes of "
        "the L2 distance between consecutive policies' features on a fixed probe batch (drift), "
        "for every variant"
    )
    table = Table(
        title=f"Table II — {group.key.label}",
        caption=_caption(
            group, what, "the per-run values", "final and fresh: higher is better; drift: lower is better"
        ),
        column_groups=group.benchmarks,
        metrics=DETAIL_NAMES,
        row_labels=labels,
        cells=cells,
    )
    rank_columns(table)
    return table


def ablation_tables(group: ReportGroup) -> list[Table]:
    tables = []
    for (benchmark, algo, family), variants in sorted(group.ablations().items()):
        cells = [[_cell(v, metric) for metric in METRIC_NAMES] for v in variants]
        table = Table(
            title=f"Ablation ({family}) — {method_name(algo)} on {benchmark}, {group.key.label}",
            caption=_caption(group, f"Ablation of {method_name(algo)}'s {family} on {benchmark}"),
            column_groups=[benchmark],
            metrics=METRIC_NAMES,
            row_labels=[ablation_row_label(v, variants) for v in variants],
            cells=cells,
        )
        rank_columns(table)
        tables.append(table)
    return tables


def ablation_row_label(variant: Variant, rows: list[Variant]) -> str:
    """The default row names the default values of the keys its ablations change."""
    if variant.diff:
        return variant.label
    keys = sorted({key for row in rows for key in row.diff})
    default = comparable_config(variant.runs[0].config) if variant.runs else {}
    values = ", ".join(f"{k.rsplit('.', 1)[-1]}={default[k]}" for k in keys if k in default)
    return f"{method_name(variant.algo)} (default{': ' + values if values else ''})"


def _caption(group: ReportGroup, what: str, values: str = "success rates (%)", better: str = "") -> str:
    better = better or "FWT and AUC: higher is better; NBT: lower is better"
    return (
        f"{what}. Protocol: {group.key.protocol.label}; model selection: {group.key.model_selection}; "
        f"preset: {group.key.preset}. Mean ± standard error over seeds of {values}; a cell of "
        f"one seed shows its value alone. Best in bold, second underlined ({better})."
    )


def _incomplete_notes(variants: list[Variant]) -> list[str]:
    notes = []
    for variant in variants:
        for run in variant.incomplete:
            notes.append(
                f"not included, still running: {variant.label} on {variant.benchmark}, seed {run.seed} "
                f"({run.n_learned} of {run.n_tasks} tasks learned) — {run.run_dir}"
            )
    return notes


# ---- rendering -----------------------------------------------------------------------------------


def _percent(value: float) -> str:
    return f"{100 * value:.1f}"


def _value(value: float, metric: str) -> str:
    return FORMATS[metric].format(value) if metric in FORMATS else _percent(value)


def _format_cell(cell: Cell | None, metric: str, common_n: int, bold, underline, spread, na: str) -> str:
    if cell is None:
        return na
    mean = _value(cell.mean, metric)
    if cell.rank == 0:
        mean = bold(mean)
    elif cell.rank == 1:
        mean = underline(mean)
    if cell.n == 1:  # one seed has no spread to show; "± 0.0" would read as a measured zero
        text = mean
    else:
        text = f"{mean} {spread(_value(cell.stderr, metric) if math.isfinite(cell.stderr) else 'n/a')}"
    return text if cell.n == common_n else f"{text} (n={cell.n})"


def to_markdown(table: Table) -> str:
    common_n = _common_n(table)
    header = ["Method"] + [
        f"{group} {HEADERS[metric]} {ARROWS[HIGHER_IS_BETTER[metric]]}" for group, metric in table.columns
    ]
    lines = [f"### {table.title}", "", table.caption + f" Seeds per cell: {common_n} unless marked.", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join([":---"] + [":---:"] * len(table.columns)) + "|")
    for label, row in zip(table.row_labels, table.cells):
        rendered = [
            _format_cell(
                c, metric, common_n, lambda s: f"**{s}**", lambda s: f"<u>{s}</u>", lambda e: f"± {e}", "–"
            )
            for c, (_, metric) in zip(row, table.columns)
        ]
        lines.append("| " + " | ".join([label] + rendered) + " |")
    if table.notes:
        lines.append("")
        lines.extend(f"- {note}" for note in table.notes)
    return "\n".join(lines) + "\n"


def to_text(table: Table) -> str:
    """The table for a terminal: aligned columns under one heading per suite, no markup; the best
    value of a column marked with '*', the second with '+'."""
    common_n = _common_n(table)
    metrics = ["Method"] + [
        f"{HEADERS[metric]} {ARROWS[HIGHER_IS_BETTER[metric]]}" for _, metric in table.columns
    ]
    rows = [
        [label]
        + [
            _format_cell(c, metric, common_n, lambda s: f"{s}*", lambda s: f"{s}+", lambda e: f"± {e}", "-")
            for c, (_, metric) in zip(row, table.columns)
        ]
        for label, row in zip(table.row_labels, table.cells)
    ]
    widths = [max(len(line[i]) for line in [metrics, *rows]) for i in range(len(metrics))]
    groups: list[tuple[str, list[int]]] = []  # each suite's heading over its columns
    for i, (group, _) in enumerate(table.columns, start=1):
        if groups and groups[-1][0] == group:
            groups[-1][1].append(i)
        else:
            groups.append((group, [i]))
    for group, cols in groups:  # a heading wider than its columns widens the last of them
        span = sum(widths[c] for c in cols) + 2 * (len(cols) - 1)
        widths[cols[-1]] += max(0, len(group) - span)

    def render(line: list[str]) -> str:
        return "  ".join([line[0].ljust(widths[0])] + [v.rjust(w) for v, w in zip(line[1:], widths[1:])])

    heading = " " * widths[0] + "".join(
        "  " + group.center(sum(widths[c] for c in cols) + 2 * (len(cols) - 1)) for group, cols in groups
    )
    lines = [table.title, heading.rstrip(), render(metrics), "  ".join("-" * w for w in widths)]
    lines += [render(row) for row in rows]
    lines.append(f"(* best, + second; seeds per cell: {common_n} unless marked)")
    lines.extend(f"- {note}" for note in table.notes)
    return "\n".join(lines) + "\n"


_LATEX_SPECIALS = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}"}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIALS.get(c, c) for c in text)


def to_latex(table: Table) -> str:
    common_n = _common_n(table)
    n_metrics = len(table.metrics)
    spec = "l" + "|".join(["c" * n_metrics] * len(table.column_groups))
    group_header = " & ".join(
        rf"\multicolumn{{{n_metrics}}}{{c}}{{{latex_escape(g)}}}" for g in table.column_groups
    )
    metric_header = " & ".join(
        f"{LATEX_HEADERS.get(m) or latex_escape(HEADERS[m])} ({LATEX_ARROWS[HIGHER_IS_BETTER[m]]})"
        for _, m in table.columns
    )
    lines = [
        r"% needs \usepackage{multirow,graphicx}",
        r"\begin{table*}[t]",
        r"\centering",
        rf"\caption{{{latex_escape(table.caption)} Seeds per cell: {common_n} unless marked.}}",
        r"\resizebox{\textwidth}{!}{%",
        rf"\begin{{tabular}}{{{spec}}}",
        r"\hline",
        rf"\multirow{{2}}{{*}}{{Method}} & {group_header} \\",
        rf" & {metric_header} \\ \hline",
    ]
    for label, row in zip(table.row_labels, table.cells):
        rendered = [  # the paper's style: 62.0 ($\pm$ 1.0)
            _format_cell(
                c,
                metric,
                common_n,
                lambda s: rf"\textbf{{{s}}}",
                lambda s: rf"\underline{{{s}}}",
                lambda e: rf"($\pm$ {e})",
                "-",
            )
            for c, (_, metric) in zip(row, table.columns)
        ]
        lines.append(f"{latex_escape(label)} & " + " & ".join(rendered) + r" \\")
    lines += [r"\hline", r"\end{tabular}%", "}", r"\end{table*}"]
    if table.notes:
        lines += [f"% {note}" for note in table.notes]
    return "\n".join(lines) + "\n"
