"""Saved-policy evaluations (`spread eval`) beside the run's own success matrix.

A run folder's ``eval/<name>/eval.json`` (`spread eval RUN --out RUN/eval/<name>`) and an archive's
``eval_<name>.json`` (experiments/archive_runs.py) are both read. Each run gets one table per
evaluated stage: a row per task with the success-matrix entry of that stage's last row and each
evaluation's rate as successes / episodes, so held-out and official init states sit side by side
(docs/data_and_evaluation.md, "spread eval"). Evaluations still running, or that do not parse, are
left out with a note.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from spread.evaluation.records import EVAL_FILE, EvalFileError, EvalRecord, read_eval
from spread.results import RunResult, matrix_entry_after_stage


@dataclass
class Evaluation:
    name: str  # heldout, official, ...: the eval folder's name or the archived file's suffix
    record: EvalRecord

    @property
    def stage(self) -> int:
        return self.record.stage


def run_evaluations(run_dir: Path) -> tuple[list[Evaluation], list[str]]:
    """A run's complete evaluations, and a note for each one left out."""
    paths = {p.parent.name: p for p in sorted(run_dir.glob(f"eval/*/{EVAL_FILE}"))}
    paths.update({p.stem.removeprefix("eval_"): p for p in sorted(run_dir.glob("eval_*.json"))})
    found, notes = [], []
    for name, path in sorted(paths.items()):
        try:
            record = read_eval(path)
        except EvalFileError as exc:
            notes.append(f"{exc}; left out")
            continue
        if record.status != "complete":
            notes.append(
                f"{path}: still running (stage {record.stage}, {len(record.tasks)} task(s) so far); left out"
            )
            continue
        found.append(Evaluation(name, record))
    return found, notes


def _rate(successes: list) -> str:
    return f"{sum(map(bool, successes)) / len(successes):.2f} ({sum(map(bool, successes))}/{len(successes)})"


def _matrix_entry(run: RunResult, stage: int, task: int) -> str:
    position = run.task_order.index(task) if task in run.task_order else None
    value = matrix_entry_after_stage(run.raw, stage, position)
    return "–" if value is None else f"{value:.2f}"


def _column(evaluation: Evaluation) -> str:
    init_states = evaluation.record.init_states
    return evaluation.name if evaluation.name == init_states else f"{evaluation.name} ({init_states})"


def evaluation_tables(run: RunResult, evaluations: list[Evaluation], title: str) -> list[str]:
    """Markdown: one table per evaluated stage of ``run``."""
    lines = []
    for stage in sorted({e.stage for e in evaluations}):
        chosen = [e for e in evaluations if e.stage == stage]
        tasks = sorted({t["index"] for e in chosen for t in e.record.tasks})
        names = {t["index"]: t.get("language", "") for e in chosen for t in e.record.tasks}
        head = ["task", f"success matrix (stage {stage})"]
        head += [_column(e) for e in chosen]
        lines += ["", f"#### {title}, stage {stage} policy", "", "| " + " | ".join(head) + " |"]
        lines.append("|" + "---|" * len(head))
        for task in tasks:
            cells = [f"{task}: {names[task]}", _matrix_entry(run, stage, task)]
            for e in chosen:
                entry = next((t for t in e.record.tasks if t["index"] == task), None)
                cells.append(_rate(entry["successes"]) if entry and entry["successes"] else "–")
            lines.append("| " + " | ".join(cells) + " |")
        means = ["mean", "", *(f"{e.record.success_rate:.2f}" for e in chosen)]
        lines.append("| " + " | ".join(means) + " |")
    return lines


def evaluations_section(runs: list[RunResult], root: Path | None = None) -> tuple[list[str], list[str], list]:
    """(Markdown lines, notes, summary entries) for every run with evaluations."""
    lines, notes, summary = [], [], []
    for run in sorted(runs, key=lambda r: str(r.run_dir)):
        evaluations, left_out = run_evaluations(run.run_dir)
        notes += left_out
        if not evaluations:
            continue
        where = run.run_dir.relative_to(root) if root and run.run_dir.is_relative_to(root) else run.run_dir
        title = f"{run.algo} on {run.benchmark}, seed {run.seed} ({where})"
        lines += evaluation_tables(run, evaluations, title)
        for e in evaluations:
            summary.append(
                {
                    "run": str(where),
                    "name": e.name,
                    "stage": e.stage,
                    "init_states": e.record.init_states,
                    "success_rate": e.record.success_rate,
                    "tasks": [
                        {"index": t["index"], "successes": sum(map(bool, t["successes"])),
                         "episodes": len(t["successes"])}
                        for t in e.record.tasks
                    ],
                }
            )  # fmt: skip
    if lines:
        lines = ["", "## Saved-policy evaluations (`spread eval`)", *lines]
    return lines, notes, summary
