"""eval.json: the schema of one `spread eval`, its writer and its reader, in one place.

`spread eval` writes the file a task at a time (``status: running``) and once more at the end
(``complete``); the report reads complete ones beside the run's success matrix. Both go through
here: ``write_eval`` validates and signs what it writes, ``read_eval`` checks the digest and every
key the readers use, and raises ``EvalFileError`` naming the file and the key.
docs/data_and_evaluation.md ("spread eval") lists the keys.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spread.files import atomic_write_json
from spread.integrity import CHANGED, digest_matches, signed
from spread.results import is_index

EVAL_FILE = "eval.json"
EVAL_SCHEMA_VERSION = 1
STATUSES = ("running", "complete")

# what makes two eval.json files the same evaluation; where it ran (workers, device, versions, the
# folder's path: a run folder may move) does not
SAME_EVALUATION = (
    "schema_version", "benchmark", "policy_sha256", "run_benchmark", "algo", "run_seed", "stage",
    "init_states", "max_steps", "settle_steps", "image_size", "text_encoder", "text_norm", "policy_config",
    "run_config",
)  # fmt: skip


class EvalFileError(ValueError):
    """An eval.json that cannot be used: unreadable, changed after it was written, or off-schema."""

    def __init__(self, path: Path | str, problem: str):
        self.path = Path(path)
        super().__init__(f"{path} is not a readable eval.json ({problem})")


@dataclass
class EvalRecord:
    """One eval.json, validated."""

    path: Path
    data: dict[str, Any]

    @property
    def status(self) -> str:
        return self.data["status"]

    @property
    def stage(self) -> int:
        return self.data["stage"]

    @property
    def tasks(self) -> list[dict[str, Any]]:
        return self.data["tasks"]

    @property
    def init_states(self) -> str:
        return self.data.get("init_states", "?")

    @property
    def success_rate(self) -> float | None:
        return self.data.get("success_rate")


def check_eval(data: Any, path: Path | str) -> EvalRecord:
    """Validate a decoded eval.json (what the writer and every reader rely on)."""

    def bad(problem: str):
        raise EvalFileError(path, problem)

    if not isinstance(data, dict):
        bad(f"the top level must be a JSON object, not a {type(data).__name__}")
    if digest_matches(data) is False:
        bad(CHANGED)
    if data.get("schema_version") != EVAL_SCHEMA_VERSION:
        bad(f"schema_version: this version reads {EVAL_SCHEMA_VERSION}, got {data.get('schema_version')!r}")
    if data.get("status") not in STATUSES:
        bad(f"status: expected one of {STATUSES}, got {data.get('status')!r}")
    if not is_index(data.get("stage")):
        bad(f"stage: expected a stage index, got {data.get('stage')!r}")
    if not isinstance(data.get("benchmark"), str):
        bad(f"benchmark: expected a name, got {data.get('benchmark')!r}")
    tasks = data.get("tasks")
    if not isinstance(tasks, list):
        bad(f"tasks: expected a list, got {type(tasks).__name__}")
    for k, task in enumerate(tasks):
        if not isinstance(task, dict) or not is_index(task.get("index")):
            bad(f"tasks[{k}]: expected an object with a task index")
        successes = task.get("successes")
        if not isinstance(successes, list) or not all(isinstance(s, bool) for s in successes):
            bad(f"tasks[{k}].successes: expected a list of booleans")
        if not isinstance(task.get("language", ""), str):
            bad(f"tasks[{k}].language: expected a string")
    rate = data.get("success_rate")
    if rate is not None and (
        isinstance(rate, bool) or not isinstance(rate, int | float) or not math.isfinite(rate)
    ):
        bad(f"success_rate: expected a finite number or null, got {rate!r}")
    if data["status"] == "complete" and rate is None:
        bad("success_rate: a complete evaluation must have one")
    return EvalRecord(Path(path), data)


def read_eval(path: Path | str) -> EvalRecord:
    """An eval.json from disk, validated; an unusable one is an ``EvalFileError`` naming it."""
    try:
        data = json.loads(Path(path).read_bytes())
    except (OSError, ValueError, RecursionError) as exc:  # missing, unreadable, not UTF-8, not JSON
        raise EvalFileError(path, f"{type(exc).__name__}: {exc}") from None
    return check_eval(data, path)


def write_eval(path: Path | str, data: dict[str, Any]) -> None:
    """Validate, sign and atomically write an eval.json (a file this writes always reads back)."""
    check_eval(data, path)
    atomic_write_json(path, signed(data))


def same_evaluation(earlier: EvalRecord, record: dict[str, Any]) -> list[str]:
    """The keys in which ``earlier`` is another evaluation than ``record`` (empty: the same one)."""
    ours = json.loads(json.dumps({key: record.get(key) for key in SAME_EVALUATION}))  # tuples as lists
    return [key for key in SAME_EVALUATION if earlier.data.get(key) != ours[key]]
