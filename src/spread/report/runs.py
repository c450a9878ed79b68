"""Finding run folders: every ``results.json`` under the paths a user names, read and validated.

The schema, its reader and its writer are in :mod:`spread.results`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from spread.results import RESULTS_FILE, ResultsError, RunResult, read_results


@dataclass
class LoadedRuns:
    runs: list[RunResult]
    skipped: list[ResultsError]  # files that failed validation (when not strict)


def discover_results(paths: list[Path | str]) -> list[Path]:
    """Every results.json at or under the given paths (files or folders), sorted, without repeats."""
    found: set[Path] = set()
    for given in paths:
        given = Path(given)
        if given.is_file():
            found.add(given.resolve())
        elif given.is_dir():
            found.update(p.resolve() for p in given.rglob(RESULTS_FILE) if p.is_file())
        else:
            raise FileNotFoundError(f"{given}: no such file or folder")
    return sorted(found)


def load_runs(paths: list[Path | str], strict: bool = False) -> LoadedRuns:
    """Load every run under ``paths``.

    A file that fails validation raises :class:`ResultsError` when ``strict``; otherwise it is
    skipped and returned in ``skipped`` (the report lists it) so one broken run in a large
    sweep does not hide the others. No valid run at all is always an error.
    """
    files = discover_results(paths)
    if not files:
        raise FileNotFoundError(f"no {RESULTS_FILE} found under {', '.join(str(p) for p in paths)}")
    runs, skipped = [], []
    for file in files:
        try:
            runs.append(read_results(file))
        except ResultsError as err:
            if strict:
                raise
            skipped.append(err)
    if not runs:
        reasons = "; ".join(str(e) for e in skipped)
        raise ResultsError(None, None, f"none of the {len(files)} results files is valid: {reasons}")
    return LoadedRuns(runs=runs, skipped=skipped)
