"""Reports like the paper's: Table I, ablation tables, figures and rollout videos from run folders.

``build_report(run_paths, out_dir)`` is the entry point; ``load_runs`` / ``read_results``
validate results.json files (docs/architecture.md, schema_version 1).
"""

from spread.report.build import Report, build_report
from spread.report.runs import load_runs
from spread.results import ResultsError, RunResult, read_results

__all__ = ["Report", "ResultsError", "RunResult", "build_report", "load_runs", "read_results"]
