"""Assemble a whole report: load runs, group them, write tables, figures and an index page."""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from spread.files import make_dir
from spread.integrity import signed
from spread.report.aggregate import RUN_QUANTITIES, ReportGroup, group_runs
from spread.report.evaluations import evaluations_section
from spread.report.figures import group_figures, paired_figure
from spread.report.first_stages import first_stage_notes
from spread.report.paired import PairedComparison, paired_comparisons, paired_markdown, paired_summary
from spread.report.runs import LoadedRuns, load_runs
from spread.report.tables import (
    Table,
    ablation_tables,
    details_table,
    main_table,
    to_latex,
    to_markdown,
    to_text,
)
from spread.results import ResultsError


@dataclass
class GroupOutput:
    group: ReportGroup
    main: Table
    ablations: list[Table]
    details: Table  # Table II
    paired: list[PairedComparison] = field(default_factory=list)  # over shared first stages
    files: list[Path] = field(default_factory=list)


@dataclass
class Report:
    out_dir: Path
    groups: list[GroupOutput]
    skipped: list[ResultsError]
    index: Path  # report.md
    notes: list[str] = field(default_factory=list)
    evaluations: list[str] = field(default_factory=list)  # Markdown: the saved-policy evaluations
    evaluation_summary: list[dict] = field(default_factory=list)

    def markdown_tables(self) -> str:
        """Every main table as Markdown (report.md's)."""
        return "\n".join(to_markdown(g.main) for g in self.groups)

    def text_tables(self) -> str:
        """Every main table as plain text (what `spread report`, `sweep` and `quickstart` print)."""
        return "\n".join(to_text(g.main) for g in self.groups)


def build_report(
    run_paths: list[Path | str],
    out_dir: Path | str,
    strict: bool = False,
    figures: bool = True,
    videos: bool = False,
    default_config=None,
) -> Report:
    """Read every results.json under ``run_paths`` and write the report into ``out_dir``.

    ``default_config`` overrides how a method's default config is found (see
    :func:`spread.report.aggregate.group_runs`); None uses the trainer's presets.
    """
    out_dir = Path(out_dir)
    make_dir(out_dir)  # an unwritable --out is one line naming it
    loaded: LoadedRuns = load_runs(list(run_paths), strict=strict)
    for error in loaded.skipped:
        warnings.warn(f"skipping invalid results file: {error}", stacklevel=2)
    kwargs = {} if default_config is None else {"default_config": default_config}
    groups = group_runs(loaded.runs, **kwargs)

    outputs = []
    for group in groups:
        folder = out_dir / group.key.slug if len(groups) > 1 else out_dir
        output = GroupOutput(
            group=group,
            main=main_table(group),
            ablations=ablation_tables(group),
            details=details_table(group),
            paired=paired_comparisons(group),
        )
        output.files += _write_table(output.main, folder, "table1")
        output.files += _write_table(output.details, folder, "table2")
        for i, table in enumerate(output.ablations):
            output.files += _write_table(table, folder, f"ablation{i + 1}")
        if output.paired:
            paired = folder / "paired.md"
            paired.parent.mkdir(parents=True, exist_ok=True)
            paired.write_text("\n".join(paired_markdown(output.paired)))
            output.files.append(paired)
        if figures:
            output.files += group_figures(group, folder / "figures")
            output.files += paired_figure(group, output.paired, folder / "figures")
        outputs.append(output)

    report = Report(out_dir=out_dir, groups=outputs, skipped=loaded.skipped, index=out_dir / "report.md")
    report.notes += first_stage_notes(loaded.runs)
    single = Path(run_paths[0]).resolve() if len(run_paths) == 1 else None
    root = single if single is not None and single.is_dir() else None
    report.evaluations, notes, report.evaluation_summary = evaluations_section(loaded.runs, root)
    report.notes += notes
    if videos:
        from spread.report.videos import write_videos

        report.notes += write_videos([v for g in groups for v in g.main_variants()], out_dir / "videos")
    report.index.write_text(_index_markdown(report))
    (out_dir / "summary.json").write_text(json.dumps(signed(_summary(report)), indent=2))
    return report


def _write_table(table: Table, folder: Path, stem: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    md, tex = folder / f"{stem}.md", folder / f"{stem}.tex"
    md.write_text(to_markdown(table))
    tex.write_text(to_latex(table))
    return [md, tex]


def _index_markdown(report: Report) -> str:
    lines = ["# Report", ""]
    lines.append(
        "Numbers from different protocols, model-selection modes or presets are never averaged "
        "together: each section below is one such setting."
    )
    for output in report.groups:
        lines += ["", f"## {output.group.key.label}", "", to_markdown(output.main)]
        for table in output.ablations:
            lines += [to_markdown(table)]
        lines += [to_markdown(output.details)]
        lines += paired_markdown(output.paired)
        images = [p for p in output.files if p.suffix == ".png"]
        if images:
            lines += ["#### Figures", ""]
            lines += [f"![{p.stem}]({p.relative_to(report.out_dir).as_posix()})" for p in images]
    lines += report.evaluations
    if report.skipped:
        lines += ["", "## Skipped results files (failed validation)", ""]
        lines += [f"- {error}" for error in report.skipped]
    if report.notes:
        lines += ["", "## Notes", ""] + [f"- {note}" for note in report.notes]
    return "\n".join(lines) + "\n"


def _summary(report: Report) -> dict:
    groups = []
    for output in report.groups:
        key = output.group.key
        cells = []
        for variant in output.group.variants:
            entry = {
                "benchmark": variant.benchmark,
                "algo": variant.algo,
                "label": variant.label,
                "default": variant.is_default,
                "diff": variant.diff,
                "seeds": variant.seeds,
                "incomplete": [str(r.run_dir) for r in variant.incomplete],
            }
            for name in ("fwt", "nbt", "auc"):
                value = variant.metric(name)
                entry[name] = (
                    None if value is None else {"mean": value[0], "stderr": _finite_or_none(value[1])}
                )
            for name in RUN_QUANTITIES:
                detail = variant.quantity(name)
                entry[name] = (
                    None
                    if detail is None
                    else {"mean": detail[0], "stderr": _finite_or_none(detail[1]), "n": detail[2]}
                )
            cells.append(entry)
        groups.append(
            {
                "protocol": {"name": key.protocol.name, "n_pretrain": key.protocol.n_pretrain},
                "model_selection": key.model_selection,
                "preset": key.preset,
                "variants": cells,
                "paired": paired_summary(output.paired),
                "files": [str(p.relative_to(report.out_dir)) for p in output.files],
            }
        )
    return {
        "groups": groups,
        "evaluations": report.evaluation_summary,
        "skipped": [str(e) for e in report.skipped],
        "notes": report.notes,
    }


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None  # JSON has no NaN
