"""results.json: the one schema of a run's results, its writer and its validating reader.

The trainer builds a run's results with :func:`new_results` and writes them with
:func:`write_results`, which validates before it writes, so a file on disk always reads back;
the report, the sweep and the tests read them with :func:`read_results`. The schema is the one in
docs/architecture.md (schema_version 1). Validation is strict about what the report reads, so a
malformed file fails with the file and the key named instead of producing a wrong number further
down.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spread.integrity import CHANGED, DIGEST_KEY, digest_matches, signed

RESULTS_FILE = "results.json"
SCHEMA_VERSION = 1
STATUSES = ("running", "complete")
METRIC_NAMES = ("fwt", "nbt", "auc")
MODALITIES = ("agentview", "eye_in_hand", "language", "joint", "gripper")  # drift is kept per modality


class ResultsError(ValueError):
    """A results.json that cannot be read: names the file and the offending key.

    Without a path it is about a set of files (each of which the problem names).
    """

    def __init__(self, path: Path | str | None, key: str | None, problem: str):
        self.path, self.key, self.problem = (Path(path) if path else None), key, problem
        where = f"{path}: " if path else ""
        super().__init__(where + (f"key {key!r}: " if key else "") + problem)


@dataclass(frozen=True)
class Protocol:
    name: str
    n_pretrain: int = 0

    @property
    def label(self) -> str:
        return self.name if self.n_pretrain == 0 else f"{self.name} (n_pretrain={self.n_pretrain})"


@dataclass
class RunResult:
    """One run folder's results, validated."""

    path: Path  # the results.json file
    status: str
    benchmark: str
    algo: str
    seed: int
    preset: str
    protocol: Protocol
    model_selection: str
    config: dict[str, Any]
    task_order: list[int]
    tasks: list[dict[str, Any]]
    success_matrix: list[list[float | None]]
    curves: list[list[float]]
    metrics: dict[str, Any]
    drift: dict[str, list[float]] = field(default_factory=dict)
    curve_epochs: list[list[int]] = field(default_factory=list)  # the epoch of each curve point
    first_stage: dict[str, str] = field(default_factory=dict)  # the shared snapshot: key, trained_on_cpu
    audit: dict[str, list[dict[str, Any]]] = field(default_factory=dict)  # gradient audit, by stage
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def run_dir(self) -> Path:
        return self.path.parent

    @property
    def complete(self) -> bool:
        return self.status == "complete"

    @property
    def n_tasks(self) -> int:
        return len(self.task_order)

    @property
    def n_learned(self) -> int:
        """How many tasks of the stream have a row in the success matrix."""
        return len(self.success_matrix)


def matrix_entry_after_stage(results: dict, stage: int, position: int | None) -> float | None:
    """The success-matrix entry of the stream's ``position``-th task for the policy ``stage`` kept
    (the row that stage filled last); None where the run has none."""
    stages, matrix = results.get("stages") or [], results.get("success_matrix") or []
    if position is None or stage >= len(stages) or not stages[stage]:
        return None
    row = stages[stage][-1]
    return matrix[row][position] if position <= row < len(matrix) else None


def _require(data: dict, key: str, path: Path, kind: type | tuple[type, ...]):
    if key not in data:
        raise ResultsError(path, key, "missing")
    value = data[key]
    # bool is an int in Python; a flag where a number is expected is a schema error
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise ResultsError(path, key, f"expected {_kind_name(kind)}, got a boolean")
    if not isinstance(value, kind):
        raise ResultsError(path, key, f"expected {_kind_name(kind)}, got {type(value).__name__}")
    return value


def is_index(value) -> bool:
    """A non-negative integer (a task index or count), not a boolean."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _kind_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


def _check_rate(value, path: Path, key: str, allow_null: bool = False) -> float | None:
    if value is None and allow_null:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ResultsError(path, key, f"expected a success rate, got {value!r}")
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise ResultsError(path, key, f"success rate must be a finite fraction in [0, 1], got {value!r}")
    return float(value)


def _check_number(value, path: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ResultsError(path, key, f"expected a finite number, got {value!r}")
    return float(value)


def parse_results(data: Any, path: Path | str) -> RunResult:
    """Validate a decoded results.json and return it as a :class:`RunResult`."""
    path = Path(path)
    if not isinstance(data, dict):
        raise ResultsError(path, None, f"the top level must be a JSON object, not a {type(data).__name__}")
    version = _require(data, "schema_version", path, int)
    if version != SCHEMA_VERSION:
        raise ResultsError(path, "schema_version", f"this report reads {SCHEMA_VERSION}, got {version}")
    status = _require(data, "status", path, str)
    if status not in STATUSES:
        raise ResultsError(path, "status", f"expected one of {STATUSES}, got {status!r}")
    protocol_raw = _require(data, "protocol", path, dict)
    n_pretrain = protocol_raw.get("n_pretrain", 0) or 0
    if not is_index(n_pretrain):
        raise ResultsError(path, "protocol.n_pretrain", f"expected a task count, got {n_pretrain!r}")
    protocol = Protocol(name=_require(protocol_raw, "name", path, str), n_pretrain=n_pretrain)
    task_order = _require(data, "task_order", path, list)
    n_tasks = len(task_order)
    if n_tasks == 0:
        raise ResultsError(path, "task_order", "empty task stream")
    for k, task in enumerate(task_order):
        if not is_index(task):
            raise ResultsError(path, f"task_order[{k}]", f"expected a task index, got {task!r}")
    tasks = _require(data, "tasks", path, list)
    if len(tasks) != n_tasks:
        raise ResultsError(path, "tasks", f"{len(tasks)} entries for a stream of {n_tasks} tasks")

    for k, task in enumerate(tasks):
        if not isinstance(task, dict):
            raise ResultsError(path, f"tasks[{k}]", f"expected an object, got {task!r}")
        if "index" in task and not is_index(task["index"]):
            raise ResultsError(path, f"tasks[{k}].index", f"expected a task index, got {task['index']!r}")
        for text in ("name", "language"):
            if text in task and not isinstance(task[text], str):
                raise ResultsError(path, f"tasks[{k}].{text}", f"expected a string, got {task[text]!r}")

    matrix = _require(data, "success_matrix", path, list)
    if len(matrix) > n_tasks:
        raise ResultsError(path, "success_matrix", f"{len(matrix)} rows for a stream of {n_tasks} tasks")
    if status == "complete" and len(matrix) != n_tasks:
        raise ResultsError(path, "success_matrix", f"complete run has {len(matrix)} of {n_tasks} rows")
    if status == "running":  # the trainer writes every row up front; the stages still to come are all null
        while matrix and isinstance(matrix[-1], list) and all(value is None for value in matrix[-1]):
            matrix = matrix[:-1]
    checked_matrix: list[list[float | None]] = []
    for tau, row in enumerate(matrix):
        if not isinstance(row, list) or len(row) != n_tasks:
            raise ResultsError(path, f"success_matrix[{tau}]", f"expected a row of {n_tasks} entries")
        checked_row = []
        for k, value in enumerate(row):
            key = f"success_matrix[{tau}][{k}]"
            rate = _check_rate(value, path, key, allow_null=True)
            if k <= tau and rate is None:
                raise ResultsError(path, key, "a task already learned must have a success rate, got null")
            checked_row.append(rate)
        checked_matrix.append(checked_row)

    curves = data.get("curves", [])
    if not isinstance(curves, list):
        raise ResultsError(path, "curves", "expected a list of per-task curves")
    for k, curve in enumerate(curves):
        if not isinstance(curve, list):
            raise ResultsError(path, f"curves[{k}]", "expected a list of success rates")
        for e, value in enumerate(curve):
            _check_rate(value, path, f"curves[{k}][{e}]")

    curve_epochs = data.get("curve_epochs") or []
    if not isinstance(curve_epochs, list) or len(curve_epochs) > n_tasks:
        raise ResultsError(path, "curve_epochs", f"expected a list of at most {n_tasks} lists of epochs")
    for k, epochs in enumerate(curve_epochs):
        if not isinstance(epochs, list) or not all(is_index(e) for e in epochs):
            raise ResultsError(path, f"curve_epochs[{k}]", f"expected a list of epochs, got {epochs!r}")
    first_stage = data.get("first_stage") or {}
    if not isinstance(first_stage, dict) or not all(isinstance(v, str) for v in first_stage.values()):
        raise ResultsError(path, "first_stage", f"expected an object of strings, got {first_stage!r}")
    audit = data.get("audit") or {}
    if not isinstance(audit, dict):
        raise ResultsError(path, "audit", "expected an object mapping stage -> list of audit entries")
    for stage, entries in audit.items():
        if not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("terms", {}), dict) for e in entries
        ):
            raise ResultsError(path, f"audit.{stage}", "expected a list of audit entries")

    metrics = data.get("metrics") or {}
    if status == "complete":
        metrics = _require(data, "metrics", path, dict)
        for name in METRIC_NAMES:
            _check_number(metrics.get(name), path, f"metrics.{name}")
        per_task = metrics.get("per_task", {})
        if not isinstance(per_task, dict):
            raise ResultsError(path, "metrics.per_task", "expected an object of per-task lists")
        for name, values in per_task.items():
            if not isinstance(values, list) or len(values) != n_tasks:
                raise ResultsError(path, f"metrics.per_task.{name}", f"expected a list of {n_tasks} numbers")
            for k, value in enumerate(values):
                _check_number(value, path, f"metrics.per_task.{name}[{k}]")

    drift = data.get("drift") or {}
    if not isinstance(drift, dict):
        raise ResultsError(path, "drift", "expected an object mapping modality -> list of numbers")
    for modality, values in drift.items():
        if not isinstance(values, list):
            raise ResultsError(path, f"drift.{modality}", "expected a list of numbers")
        for i, value in enumerate(values):
            _check_number(value, path, f"drift.{modality}[{i}]")

    return RunResult(
        path=path,
        status=status,
        benchmark=_require(data, "benchmark", path, str),
        algo=_require(data, "algo", path, str),
        seed=_require(data, "seed", path, int),
        preset=str(data.get("preset", "unknown")),
        protocol=protocol,
        model_selection=_require(data, "model_selection", path, str),
        config=_require(data, "config", path, dict),
        task_order=list(task_order),
        tasks=tasks,
        success_matrix=checked_matrix,
        curves=curves,
        metrics=metrics,
        drift=drift,
        curve_epochs=curve_epochs,
        first_stage=first_stage,
        audit=audit,
        raw=data,
    )


def read_results(path: Path | str) -> RunResult:
    """Read and validate one results.json."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ResultsError(path, None, f"cannot be read ({err.strerror or err})") from err
    except UnicodeDecodeError as err:  # a flipped high bit
        raise ResultsError(path, None, f"not valid JSON (not UTF-8 text at byte {err.start})") from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ResultsError(path, None, f"not valid JSON ({err.msg} at line {err.lineno})") from err
    except RecursionError:  # arrays or objects nested deeper than the decoder recurses
        raise ResultsError(path, None, "not valid JSON (nested too deep)") from None
    if digest_matches(data) is False:
        raise ResultsError(path, DIGEST_KEY, f"{CHANGED} (rerunning the run's command restores it)")
    return parse_results(data, path)


def new_results(
    *,
    benchmark: str,
    algo: str,
    seed: int,
    preset: str,
    protocol: dict[str, Any],
    model_selection: str,
    config: dict[str, Any],
    tasks: list[dict[str, Any]],
    task_order: list[int],
    stages: list[list[int]],
    versions: dict[str, str],
) -> dict[str, Any]:
    """The results of a run that has learnt nothing yet (status ``running``, every entry empty)."""
    k = len(task_order)
    return {
        "schema_version": SCHEMA_VERSION,
        "status": "running",
        "benchmark": benchmark,
        "algo": algo,
        "seed": seed,
        "preset": preset,
        "protocol": dict(protocol),
        "model_selection": model_selection,
        "official": model_selection == "official",
        # each evaluation episode draws its actions from its own stream (PolicyRunner's seed);
        # runs without this key drew from one stream shared across episodes (before 2026-12-15)
        "eval_action_draws": "per_episode",
        "config": config,
        "task_order": list(task_order),
        "tasks": tasks,
        "stages": [list(s) for s in stages],
        "success_matrix": [[None] * k for _ in range(k)],
        "curves": [[] for _ in range(k)],
        "curve_epochs": [[] for _ in range(k)],
        "best_epochs": [None] * k,
        "metrics": None,
        "losses": {},
        "drift": {m: [] for m in MODALITIES},
        "timings": {
            "train_s": 0.0,
            "eval_s": 0.0,
            "data_wait_s": 0.0,
            "augment_s": 0.0,
            "steps": 0,
            "stages": [],
        },
        "versions": versions,
    }


def write_results(path: Path | str, data: dict[str, Any]) -> None:
    """Validate ``data`` (``ResultsError`` names the bad key) and write it atomically to ``path``,
    with the digest of its content (spread.integrity)."""
    from spread.files import atomic_write_json

    parse_results(data, path)
    atomic_write_json(Path(path), signed(data))
