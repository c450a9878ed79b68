"""Runs that should share a first stage but do not: a note in the report, not a silent comparison.

Methods whose first stage is plain behaviour cloning learn it bit for bit alike for one config and
seed on one kind of CPU, or load it from one cache (docs/training.md, "One first stage"). Runs
gathered from machines with other CPU kernels and no shared cache, or from other code, start from
other first-stage policies; the report says so, because their comparison then carries that
variation too, like another seed.
"""

from __future__ import annotations

import json

from spread.results import RunResult


def _shares_first_stage(run: RunResult) -> bool:
    from spread.algos import build_method
    from spread.training.config import ConfigError, from_dict

    try:
        algo = from_dict({"algo": {**run.config.get("algo", {}), "name": run.algo}}).algo
        return build_method(algo).shares_first_stage
    except (ConfigError, TypeError, ValueError):  # a config of other code, or edited: nothing to compare
        return False


def _training_config(run: RunResult) -> dict:
    """What of the config decides the first stage (the cache key's part), with today's defaults for
    keys added since (a config of other code: as written)."""
    from spread.training.first_stage import first_stage_config
    from spread.training.run_folder import with_defaults

    try:
        return first_stage_config(with_defaults(first_stage_config(run.config)))
    except (AttributeError, TypeError):  # a section edited into a number: compared as written
        return run.config


def _trained_on(run: RunResult) -> str:
    """The CPU kind that trained the run's first stage: the snapshot's when it shared one (a run
    that loaded it may have run elsewhere), else the run's own."""
    versions = run.raw.get("versions")
    own = versions.get("cpu") if isinstance(versions, dict) else None
    return str(run.first_stage.get("trained_on_cpu") or own or "not recorded")


def _first_stage(run: RunResult) -> tuple:
    return run.success_matrix[0][0], tuple(run.curves[0])


def first_stage_notes(runs: list[RunResult]) -> list[str]:
    """One line for each config and seed whose first-stage-sharing runs disagree on the first stage."""
    together: dict[str, list[RunResult]] = {}
    for run in runs:
        if run.curves and run.curves[0] and run.success_matrix and _shares_first_stage(run):
            training = _training_config(run)
            key = json.dumps([run.benchmark, run.seed, run.preset, training], sort_keys=True, default=str)
            together.setdefault(key, []).append(run)
    notes = []
    for members in together.values():
        kinds: dict[tuple, list[RunResult]] = {}
        for run in members:
            kinds.setdefault(_first_stage(run), []).append(run)
        if len(kinds) < 2:
            continue
        parts = []
        for (c00, curve), same in kinds.items():
            names = ", ".join(sorted({r.algo for r in same}))
            cpus = sorted({_trained_on(r) for r in same})
            curve_text = " / ".join(f"{c:g}" for c in curve)
            parts.append(f"{names} (c_00 {c00:g}, stage-0 curve {curve_text}, CPU {', '.join(cpus)})")
        run = members[0]
        notes.append(
            f"{run.benchmark}, seed {run.seed}, preset {run.preset}: runs that learn the same first "
            f"stage start from {len(kinds)} different ones: {'; '.join(parts)}. They ran on other "
            "kinds of CPU or other code, so comparing them also compares their first stages."
        )
    return notes
