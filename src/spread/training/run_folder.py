"""A run folder (OUT): its config.json decides whether a run resumes there, is refused, or replaces it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from spread.files import atomic_write_json, check_folder, make_dir
from spread.training.config import ConfigError, from_dict
from spread.training.run_lock import RunLock

# what a run writes into OUT, and so what --force deletes (nothing else there is touched)
OWNED = ("checkpoints", "policies", "policy", "tb", "wandb", "videos", "results.json", "config.json")


class RunFolderError(RuntimeError):
    """OUT holds a run of another configuration (or something that is not a run)."""


def prepare_run_folder(out: Path, resolved: dict[str, Any], force: bool) -> None:
    """Make ``out`` hold the run whose resolved config is ``resolved``.

    The same config (keys added to the code since the run started count as their defaults): the
    run resumes there, and config.json is rewritten complete. Another one: ``RunFolderError``
    naming what differs, unless ``force``, which deletes the old run's files (never while another
    process trains it).
    """
    out = Path(out)
    check_folder(out)
    config_path = out / "config.json"
    if config_path.is_file():
        try:
            existing = with_defaults(json.loads(config_path.read_text()))
        except json.JSONDecodeError:
            existing = None
        if existing != resolved:
            if not force:
                raise RunFolderError(
                    f"{out} holds a run of another configuration ({config_diff(existing, resolved)}); "
                    "choose another --out, or pass --force (force=True) to delete that run and start this one"
                )
            RunLock(out).acquire().release()  # never delete a run another process is training
            for name in OWNED:
                target = out / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
    elif (out / "results.json").exists() and not force:
        raise RunFolderError(f"{out} has a results.json but no config.json; pass --force to overwrite it")
    make_dir(out)
    atomic_write_json(config_path, resolved)


def with_defaults(config: Any) -> Any:
    """A saved config with the keys added to the code since filled in with their defaults (which
    is what that run used), so a run started by an older version resumes under a newer one. A
    config that names a key the code no longer has is returned as it is (and so differs)."""
    if not isinstance(config, dict):
        return config
    try:
        return from_dict(config).to_dict()
    except (ConfigError, TypeError, ValueError):
        return config


def config_diff(old: Any, new: dict) -> str:
    """The first five ``section.key: old -> new`` differences, for the refusal's message."""
    if not isinstance(old, dict):
        return "its config.json is unreadable"
    diffs = []
    for section, value in new.items():
        if isinstance(value, dict) and isinstance(old.get(section), dict):
            diffs += [
                f"{section}.{k}: {old[section].get(k)!r} -> {v!r}"
                for k, v in value.items()
                if old[section].get(k) != v
            ]
        elif old.get(section) != value:
            diffs.append(f"{section}: {old.get(section)!r} -> {value!r}")
    return "; ".join(diffs[:5]) or "different keys"
