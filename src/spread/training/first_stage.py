"""One first stage for every run that would learn it alike.

Sequential, ER, EWC, M2Distill and SPREAD learn their first stage as plain behaviour cloning: for
one configuration and seed they produce it bit for bit alike, and only what follows differs. A
run given a cache folder saves what its first stage produced (the kept policy, its epoch, the
curves and losses, and every random state as the stage left it); a later run whose key matches
loads that instead of training, and from there runs exactly as if it had trained it
(tests/test_first_stage.py compares the two results.json). That is a third of `spread quickstart` and
about a fifth of a `long` run.

The key is everything that can change the first stage: the whole config except its ``algo``
section, the library versions, the code of this package that training runs (its syntax trees, so
comments and docstrings do not count; a snapshot from other code is never reused; the report code
is left out) and the checksums of the first stage's
demo files (nor one from other demonstrations). A method opts in through
``Method.shares_first_stage``. A run holds the key's lock while it trains the stage, so a second
run with the same key (a parallel sweep worker) waits for it instead of training it too. A
snapshot that fails to load is reported in one warning and the stage is trained again, which
rewrites it.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import spread
from spread.files import atomic_write_json, sha256_file, waiting_lock
from spread.training.checkpoint import CheckpointError, load_tree, save_tree

# what a first stage writes into results.json (its curves, losses, audit, timings and provenance)
SHARED_RESULT_KEYS = ("curves", "curve_epochs", "losses", "audit", "timings", "first_stage")


class FirstStageWarning(UserWarning):
    pass


# subpackages a training run never imports: editing a report table must not retrain first stages
NOT_TRAINING_CODE = ("report", "commands")


def code_of(source: bytes) -> bytes:
    """What of a module's source can change what it does: its syntax tree without comments and
    docstrings (a comment edit keeps every cached first stage); the bytes when it does not parse."""
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return source
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False).encode()


def tree_source_digest(root: Path) -> str:
    """sha256 over the code (paths and syntax trees) under ``root`` that a training run executes."""
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        relative = path.relative_to(root)
        if relative.parts[0] in NOT_TRAINING_CODE:
            continue
        digest.update(str(relative).encode() + b"\0" + code_of(path.read_bytes()) + b"\0")
    return digest.hexdigest()


@functools.cache  # read once per process: a run computes its key before and after its first stage
def source_digest() -> str:
    """The digest of this installed package's training code."""
    return tree_source_digest(Path(spread.__file__).parent)


def first_stage_config(config: dict) -> dict:
    """The part of a run's config that decides what its first stage learns: all but ``algo``,
    logging and the demos' folder (where the demos are, not what they hold)."""
    shared = {section: value for section, value in config.items() if section not in ("algo", "log")}
    shared["data"] = {k: v for k, v in shared.get("data", {}).items() if k != "demo_dir"}
    return shared


def first_stage_key(config: dict, versions: dict[str, str], demo_digests: list[str]) -> str:
    """The cache key of a run's first stage: ``first_stage_config``, the demo files' sha256
    (re-recorded or replaced demos are other data), software versions and source. The CPU kind is
    left out: a machine of another kind would train other last digits, and one snapshot for all is
    what keeps the methods of a sweep over several machines (or checkouts) comparable."""
    shared = first_stage_config(config)
    software = {name: version for name, version in versions.items() if name != "cpu"}
    blob = json.dumps(
        {"config": shared, "versions": software, "source": source_digest(), "demos": demo_digests},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


class FirstStageCache:
    """``ROOT/<key>.safetensors`` (the snapshot) and ``ROOT/<key>.json`` (its checksum and source)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def _paths(self, key: str) -> tuple[Path, Path]:
        return self.root / f"{key}.safetensors", self.root / f"{key}.json"

    def snapshot_files(self) -> list[tuple[Path, Path]]:
        """Every saved snapshot as (data, checksum file); locks and half-written ones left out."""
        pairs = [self._paths(meta.stem) for meta in sorted(self.root.glob("*.json"))]
        return [(data, meta) for data, meta in pairs if data.is_file()]

    def hold(self, key: str):
        """A context that holds ``key`` (waiting, with a message, while another run trains it)."""
        return waiting_lock(
            self.root / f"{key}.lock",
            f"waiting for another run to finish the first stage it shares with this one ({self.root})",
        )

    def load(self, key: str) -> dict[str, Any] | None:
        """The snapshot saved under ``key``, or None (absent, or damaged: then one warning)."""
        data, meta = self._paths(key)
        if not data.exists():
            return None
        try:
            info = json.loads(meta.read_text())
            if sha256_file(data) != info["sha256"]:
                raise CheckpointError(f"{data}: checksum mismatch")
            return load_tree(data)
        except (OSError, ValueError, KeyError, TypeError, CheckpointError) as exc:
            warnings.warn(
                f"first-stage snapshot {data} does not load ({exc}); training the first stage again",
                FirstStageWarning,
                stacklevel=2,
            )
            return None

    def save(self, key: str, snapshot: dict[str, Any], source: str) -> None:
        """Write atomically: the data first, then the checksum file that makes it valid."""
        data, meta = self._paths(key)
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write_json(meta, {"sha256": save_tree(data, snapshot), "source_run": source})
