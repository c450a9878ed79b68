"""The paper's figures from grouped runs, as PNG and PDF (matplotlib, Agg backend).

Every figure says in its title which suite and protocol it comes from, labels its axes with
units, and has a legend; values are percent. Curves are the mean over seeds with a band of
± one standard error.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from spread.report.aggregate import (  # noqa: E402
    DRIFT_MODALITIES,
    PAPER_METHOD_ORDER,
    ReportGroup,
    Variant,
    forgetting_per_step,
    in_paper_order,
    mean_stderr_over_seeds,
    method_name,
    method_sort_key,
    per_task_metric,
    seen_success_per_step,
)
from spread.report.paired import PairedComparison, block_benchmark  # noqa: E402
from spread.report.tables import ablation_row_label  # noqa: E402
from spread.results import METRIC_NAMES, RunResult  # noqa: E402

MODALITY_NAMES = {
    "agentview": "AgentView camera",
    "eye_in_hand": "Eye-in-hand camera",
    "language": "Language",
    "joint": "Joint states",
    "gripper": "Gripper states",
}
DPI = 110
# tasks and steps are numbered from 0 everywhere: results.json, spread eval, TensorBoard, figures
STEP_AXIS = "incremental step τ (task position in the stream, from 0)"


def _save(fig, out_dir: Path, name: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{name}.png", out_dir / f"{name}.pdf"]
    for path in paths:
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return paths


def _subtitle(group: ReportGroup) -> str:
    key = group.key
    return f"protocol: {key.protocol.label} · model selection: {key.model_selection} · preset: {key.preset}"


def _colors(labels: list[str]) -> dict[str, tuple]:
    """A method keeps its colour across figures: paper methods have fixed slots, others follow."""
    cmap = plt.get_cmap("tab10")
    colors, spare = {}, len(PAPER_METHOD_ORDER)
    for label in sorted(labels, key=method_sort_key):
        position = method_sort_key(label)[0]
        if position == len(PAPER_METHOD_ORDER) or label in colors or " " in label:
            position, spare = spare, spare + 1
        colors[label] = cmap(position % 10)
    return colors


def _seeds_text(variant: Variant, label: str | None = None) -> str:
    n = len(variant.runs)
    return f"{label or variant.label} · {n} seed{'s' if n != 1 else ''}"


def _per_step_plot(group, benchmark, variants, series_fn, title, ylabel, name, out_dir, zero_line=False):
    """One line per method: x = incremental step τ (0-based, as results.json, `spread eval` and
    TensorBoard number them), y = percent, band = ± s.e. over seeds."""
    series = []
    for variant in variants:
        per_seed = [s for s in (series_fn(run) for run in variant.runs) if s is not None]
        if per_seed and len({len(s) for s in per_seed}) == 1:
            series.append((variant, *mean_stderr_over_seeds(per_seed)))
    if not series:
        return []
    colors = _colors([v.label for v, _, _ in series])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for variant, mean, err in series:
        steps = np.arange(len(mean))
        valid = np.isfinite(mean)
        color = colors[variant.label]
        ax.plot(steps[valid], 100 * mean[valid], marker="o", color=color, label=_seeds_text(variant))
        band = valid & np.isfinite(err)
        ax.fill_between(
            steps[band], 100 * (mean - err)[band], 100 * (mean + err)[band], color=color, alpha=0.2
        )
    n_steps = max(len(m) for _, m, _ in series)
    ax.set_xticks(np.arange(n_steps))
    ax.set_xlabel(STEP_AXIS)
    ax.set_ylabel(ylabel)
    if zero_line:
        ax.axhline(0, color="grey", lw=0.8, ls="--")
    else:
        ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.set_title(f"{title} — {benchmark}\n{_subtitle(group)}", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, out_dir, f"{name}_{benchmark}")


def success_per_step_figure(group, benchmark, variants, out_dir):
    return _per_step_plot(
        group, benchmark, variants, seen_success_per_step,
        "Average success on seen tasks after each step", "success rate on tasks seen so far (%)",
        "success_per_step", out_dir,
    )  # fmt: skip


def fwt_per_step_figure(group, benchmark, variants, out_dir):
    return _per_step_plot(
        group, benchmark, variants, lambda run: per_task_metric(run, "fwt"),
        "Forward transfer (FWT) per incremental step, higher is better", "FWT of the task (%)",
        "fwt_per_step", out_dir,
    )  # fmt: skip


def nbt_per_step_figure(group, benchmark, variants, out_dir):
    return _per_step_plot(
        group, benchmark, variants, forgetting_per_step,
        "Forgetting (NBT) after each incremental step, lower is better",
        "mean drop on earlier tasks (% points)", "nbt_per_step", out_dir, zero_line=True,
    )  # fmt: skip


def _task_labels(run: RunResult) -> list[str]:
    """'k: instruction' for each position of the run's stream (the instruction cut to fit a legend)."""
    by_index = {t.get("index"): t.get("language", "") for t in run.tasks}
    labels = []
    for position, task in enumerate(run.task_order):
        text = by_index.get(task, "")
        labels.append(f"{position}: {text[:42] + '…' if len(text) > 43 else text}")
    return labels


def curves_figure(group, benchmark, variants, out_dir):
    """Each task's success while it is learnt (its curve c[k, k, epoch]), one panel per method,
    one line per task labelled by its instruction: the first seed's run (curves' epochs differ
    between runs only where a stage stopped early)."""
    shown = [v for v in variants if v.runs and v.runs[0].curves]
    if not shown:
        return []
    cols = min(len(shown), 3)
    rows = -(-len(shown) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.8 * cols, 4.2 * rows), squeeze=False, sharey=True)
    for ax in list(axes.flat)[len(shown) :]:
        ax.axis("off")
    for ax, variant in zip(axes.flat, shown):
        run = variant.runs[0]
        labels = _task_labels(run)
        epochs = run.curve_epochs
        shade = max(1, len(run.curves) - 1)
        for position, curve in enumerate(run.curves):
            if curve:
                label = labels[position] if position < len(labels) else str(position)
                x = epochs[position] if position < len(epochs) else []
                x = x if len(x) == len(curve) else list(range(len(curve)))  # results without epochs
                y = 100 * np.asarray(curve, dtype=float)
                ax.plot(x, y, marker=".", lw=1, label=label, color=plt.cm.viridis(position / shade))
        ax.set_xlabel("epoch of the task's stage (0 = before any update)")
        ax.set_title(textwrap.fill(f"{variant.label}, seed {run.seed}", 48), fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("success on the task being learnt (%)")
    axes.flat[len(shown) - 1].legend(fontsize=6, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.suptitle(f"Per-task learning curves — {benchmark}\n{_subtitle(group)}", fontsize=10)
    return _save(fig, out_dir, f"curves_{benchmark}")


def success_matrix_figure(group, benchmark, variants, out_dir):
    """One heatmap per method: mean over seeds of c[after step τ, task k], annotated in percent."""
    panels = []
    for variant in variants:
        mats = [
            np.array([[np.nan if v is None else v for v in row] for row in r.success_matrix])
            for r in variant.runs
        ]
        if mats and len({m.shape for m in mats}) == 1:
            panels.append((variant, np.mean(mats, axis=0)))
    if not panels:
        return []
    n = len(panels)
    cols = min(n, 3)
    rows = -(-n // cols)
    size = panels[0][1].shape[0]
    cell = max(0.45, 3.2 / size)
    fig, axes = plt.subplots(
        rows, cols, figsize=(cols * (size * cell + 1.4), rows * (size * cell + 1.2)), squeeze=False
    )
    image = None
    for ax, (variant, mat) in zip(axes.flat, panels):
        image = ax.imshow(100 * mat, vmin=0, vmax=100, cmap="viridis")
        for tau in range(size):
            for k in range(size):
                if np.isfinite(mat[tau, k]):
                    value = 100 * mat[tau, k]
                    ax.text(k, tau, f"{value:.0f}", ha="center", va="center", fontsize=7,
                            color="black" if value > 60 else "white")  # fmt: skip
        ticks = np.arange(size)
        ax.set_xticks(ticks, [str(t) for t in ticks])
        orders = {tuple(r.task_order) for r in variant.runs}
        first_column = ax.get_subplotspec().is_first_col()
        if first_column and len(orders) == 1:  # step τ learnt task τ of the one stream: name it
            labels = [text if len(text) <= 36 else text[:35] + "…" for text in _task_labels(variant.runs[0])]
            ax.set_yticks(ticks, labels[:size], fontsize=6)
        else:
            ax.set_yticks(ticks, [str(t) for t in ticks])
        ax.set_xlabel("evaluated task k")
        ax.set_ylabel("after learning step τ")
        ax.set_title(textwrap.fill(_seeds_text(variant), 48), fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8, label="success rate (%)")
    fig.suptitle(f"Success matrix c[τ, k] (mean over seeds) — {benchmark}\n{_subtitle(group)}", fontsize=10)
    return _save(fig, out_dir, f"success_matrix_{benchmark}")


def _drift_curves(variants) -> dict[str, list[tuple[Variant, np.ndarray, np.ndarray]]]:
    """modality -> [(variant, drift per incremental step: mean and s.e. over seeds)], in paper order."""
    curves: dict[str, list[tuple[Variant, np.ndarray, np.ndarray]]] = {}
    for modality in DRIFT_MODALITIES:
        for variant in variants:
            per_seed = [np.asarray(r.drift[modality], float) for r in variant.runs if r.drift.get(modality)]
            if per_seed and len({len(s) for s in per_seed}) == 1:
                curves.setdefault(modality, []).append((variant, *mean_stderr_over_seeds(per_seed)))
    return curves


def _finish_drift(fig, axes, n_panels: int, group, benchmark: str, how: str, legend_y: float,
                  out_dir: Path, name: str, **spacing) -> list[Path]:  # fmt: skip
    """Blank the unused panels, add one legend for all and the title, save as ``name``."""
    for ax in list(axes.flat)[n_panels:]:
        ax.axis("off")
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, legend_y), ncol=min(len(names), 6),
               fontsize=9)  # fmt: skip
    fig.suptitle(
        f"Representation drift between consecutive policies — {benchmark} (lower is better)\n"
        f"{how}\n{_subtitle(group)}",
        fontsize=9,
    )
    fig.subplots_adjust(**spacing)
    return _save(fig, out_dir, name)


def drift_figure(group, benchmark, variants, out_dir):
    """The paper's drift radar per modality; grouped bars for a stream of fewer than three steps."""
    curves = _drift_curves(variants)
    if not curves:
        return []
    n_steps = max(len(values) for entries in curves.values() for _, values, _ in entries)
    if n_steps >= 3:  # a radar needs three spokes
        return drift_radar_figure(group, benchmark, curves, out_dir)
    return drift_bars_figure(group, benchmark, curves, out_dir)


def drift_bars_figure(group, benchmark, curves, out_dir):
    """Per modality, bars per incremental step, one per method: the radar's content for short streams."""
    modalities = list(curves)
    colors = _colors(sorted({v.label for m in modalities for v, _, _ in curves[m]}))
    cols = min(len(modalities), 3)
    rows = -(-len(modalities) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, modality in zip(axes.flat, modalities):
        entries = curves[modality]
        n_steps = max(len(values) for _, values, _ in entries)
        width = 0.8 / len(entries)
        positions = np.arange(n_steps)
        for i, (variant, values, errors) in enumerate(entries):
            ax.bar(positions[: len(values)] + (i - (len(entries) - 1) / 2) * width, values, width,
                   yerr=np.nan_to_num(errors), capsize=2, error_kw={"elinewidth": 0.8},
                   color=colors[variant.label], label=_seeds_text(variant))  # fmt: skip
        ax.set_xticks(positions, [f"{i}→{i + 1}" for i in range(n_steps)], fontsize=8)
        ax.set_xlabel("incremental step (after task i → after task i+1)", fontsize=8)
        ax.set_ylabel("mean feature distance", fontsize=8)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(MODALITY_NAMES.get(modality, modality), fontsize=10)
    how = (
        "bars: mean feature distance per step, ± one standard error over seeds "
        "(a radar needs three steps; this stream has fewer)"
    )
    return _finish_drift(fig, axes, len(modalities), group, benchmark, how, 0.91, out_dir,
                         f"drift_bars_{benchmark}", top=0.76, hspace=0.6, wspace=0.35)  # fmt: skip


def drift_radar_figure(group, benchmark, curves, out_dir):
    """Per modality, a radar with one axis per incremental step and one polygon per method."""
    modalities = [m for m in curves if len(curves[m][0][1]) >= 3]
    if not modalities:
        return []
    colors = _colors(sorted({v.label for m in modalities for v, _, _ in curves[m]}))
    cols = min(len(modalities), 3)
    rows = -(-len(modalities) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.3 * rows), subplot_kw={"projection": "polar"},
                             squeeze=False)  # fmt: skip
    for ax, modality in zip(axes.flat, modalities):
        for variant, values, _ in curves[modality]:  # a polygon shows the mean only
            angles = np.linspace(0, 2 * np.pi, len(values), endpoint=False)
            closed = np.append(angles, angles[0])
            ax.plot(closed, np.append(values, values[0]), color=colors[variant.label], label=variant.label)
            ax.fill(closed, np.append(values, values[0]), color=colors[variant.label], alpha=0.12)
        n_axes = len(curves[modality][0][1])
        # entry i is the drift from the policy after task i+1 to the one after task i+2
        steps = [f"{i}→{i + 1}" for i in range(n_axes)]
        ax.set_xticks(np.linspace(0, 2 * np.pi, n_axes, endpoint=False), steps, fontsize=8)
        ax.set_rlabel_position(90 + 180 / n_axes)  # radial numbers between two spokes, not on one
        ax.tick_params(axis="y", labelsize=7)
        ax.set_title(MODALITY_NAMES.get(modality, modality), fontsize=10, pad=12)
    how = "radius: mean feature distance; spokes: incremental step (after task i → after task i+1)"
    return _finish_drift(fig, axes, len(modalities), group, benchmark, how, 0.93, out_dir,
                         f"drift_radar_{benchmark}", top=0.80, hspace=0.45)  # fmt: skip


def ablation_figure(group, benchmark, algo, family, variants, out_dir):
    """Grouped bars: FWT, NBT, AUC per variant; error bars = s.e. over seeds."""
    rows = [(v, [v.metric(m) for m in METRIC_NAMES]) for v in variants if v.runs]
    labels = {v.label: ablation_row_label(v, variants) for v, _ in rows}
    if len(rows) < 2:
        return []
    width = 0.8 / len(rows)
    colors = _colors([v.label for v, _ in rows])
    fig, ax = plt.subplots(figsize=(6.8, 4.0))
    positions = np.arange(len(METRIC_NAMES))
    for i, (variant, values) in enumerate(rows):
        means = [100 * v[0] for v in values]
        errors = [100 * v[1] if np.isfinite(v[1]) else 0.0 for v in values]
        ax.bar(positions + (i - (len(rows) - 1) / 2) * width, means, width, yerr=errors, capsize=3,
               color=colors[variant.label], label=_seeds_text(variant, labels[variant.label]))  # fmt: skip
    ax.set_xticks(positions, ["FWT (↑)", "NBT (↓)", "AUC (↑)"])
    ax.set_ylabel("percent (%)")
    ax.set_ylim(min(0, ax.get_ylim()[0]), max(100, ax.get_ylim()[1]))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Ablation of {method_name(algo)}: {family} — {benchmark}\n{_subtitle(group)}", fontsize=10)
    return _save(fig, out_dir, f"ablation_{benchmark}_{algo}_{family.replace(' ', '_')}")


def _audit_series(audit: dict, term: str, key: str) -> tuple[list[int], list[float], list[int]]:
    """x (epochs counted over the whole run), y, and the x where each later stage starts."""
    xs, ys, starts, x = [], [], [], 0
    for stage in sorted(audit, key=int):
        if x:
            starts.append(x + 0.5)
            xs.append(x + 0.5)  # a NaN point: lines break where a new task starts
            ys.append(float("nan"))
        for entry in audit[stage]:
            x += 1
            value = (entry.get("terms", {}).get(term) or {}).get(key)
            if value is not None:
                xs.append(x)
                ys.append(value)
    return xs, ys, starts


AUDIT_PANELS = (
    ("all_norm", "gradient norm of the term alone, all parameters", "log"),
    ("trunk_norm", "gradient norm of the term alone, image trunks", "log"),
    ("trunk_cos_bc", "cosine with the BC gradient, image trunks", "cos"),
)


def audit_figure(run: RunResult, out_dir: Path) -> list[Path]:
    """A run's gradient audit: each term's gradient norm (all parameters, trunks) and cosine with BC's."""
    audit = run.audit
    terms = sorted({t for entries in audit.values() for e in entries for t in e.get("terms", {})})
    if not terms:
        return []
    colors = {t: plt.get_cmap("tab10")(i % 10) for i, t in enumerate(terms)}
    fig, axes = plt.subplots(1, len(AUDIT_PANELS), figsize=(15, 4.0))
    for ax, (key, ylabel, scale) in zip(axes, AUDIT_PANELS):
        starts: list[float] = []
        for term in terms:
            if scale == "cos" and term == "bc":
                continue  # 1 by definition
            if key.startswith("trunk") and not any(
                y for y in _audit_series(audit, term, "trunk_norm")[1] if y == y
            ):
                continue  # no gradient on the trunks (older runs recorded a cosine of 0 there)
            xs, ys, starts = _audit_series(audit, term, key)
            points = [(x, y) for x, y in zip(xs, ys) if scale != "log" or not y <= 0]  # NaN breaks stay
            if any(y == y for _, y in points):
                style = dict(ls="--", lw=1.0, zorder=1) if term == "total" else dict(zorder=2)
                ax.plot(*zip(*points), marker=".", color=colors[term], label=term, **style)
        for start in starts:
            ax.axvline(start, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("training epoch over the run (dotted: a new task starts)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if scale == "log":
            ax.set_yscale("log")
        else:
            ax.axhline(0, color="grey", lw=0.8, ls="--")
            ax.set_ylim(-1.05, 1.05)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(
        f"Gradient audit — {method_name(run.algo)} on {run.benchmark}, seed {run.seed} "
        f"(train.audit_every={run.config.get('train', {}).get('audit_every')}; "
        "total dashed; a term with no gradient on the trunks is not drawn there)",
        fontsize=10,
    )
    return _save(fig, out_dir, f"audit_{run.benchmark}_{run.algo}_seed{run.seed}")


def paired_figure(group: ReportGroup, comparisons: list[PairedComparison], out_dir: Path) -> list[Path]:
    """One point per block for each paired comparison's AUC difference, with its mean and 95 %
    t-interval: the spread between blocks is what the interval is made of."""
    shown = [c for c in comparisons if "auc" in c.stats]
    if not shown:
        return []
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(shown), 4.2))
    suites = sorted({block_benchmark(block) for c in shown for block in c.blocks})
    markers, labelled = dict(zip(suites, "osD^v<>")), set()
    for x, comparison in enumerate(shown):
        stat = comparison.stats["auc"]
        for offset, (block, value) in enumerate(zip(comparison.blocks, stat.differences)):
            suite = block_benchmark(block)
            jitter = (offset - (stat.n - 1) / 2) * min(0.05, 0.5 / stat.n)
            label = None if suite in labelled else suite
            labelled.add(suite)
            marker = markers.get(suite, "o")
            ax.scatter(x + jitter, value, marker=marker, color="0.45", s=22, zorder=3, label=label)
        low, high = stat.interval
        ax.errorbar(x + 0.25, stat.mean, yerr=[[stat.mean - low], [high - stat.mean]] if stat.n > 1 else None,
                    fmt="_", color="C3", markersize=16, capsize=4, zorder=4)  # fmt: skip
    ax.axhline(0, color="0.3", lw=0.8)
    names = [textwrap.fill(c.name, 26) for c in shown]
    ax.set_xticks(range(len(shown)), names, fontsize=7)
    ax.set_xlim(-0.6, len(shown) - 0.4)
    ax.set_ylabel("AUC difference per block (points)")
    ax.set_title(f"Paired AUC differences (mean, 95 % t-interval)\n{_subtitle(group)}", fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    if labels:
        ax.legend(fontsize=7, loc="best")
    return _save(fig, out_dir, "paired_auc")


def group_figures(group: ReportGroup, out_dir: Path) -> list[Path]:
    """Every figure this group's runs support; returns the files written."""
    written: list[Path] = []
    main = group.main_variants()
    for benchmark in group.benchmarks:
        variants = in_paper_order([v for v in main if v.benchmark == benchmark and v.runs])
        for make in (success_per_step_figure, fwt_per_step_figure, nbt_per_step_figure,
                     success_matrix_figure, curves_figure, drift_figure):  # fmt: skip
            written += make(group, benchmark, variants, out_dir)
    for (benchmark, algo, family), variants in sorted(group.ablations().items()):
        written += ablation_figure(group, benchmark, algo, family, variants, out_dir)
    for variant in group.variants:
        for run in variant.runs:
            written += audit_figure(run, out_dir)
    return written
