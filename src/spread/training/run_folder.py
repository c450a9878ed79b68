"""A run folder (OUT): its config.json decides whether a run resumes there, is refused, or replaces it."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from typing import Any

from spread.files import atomic_write_json, check_folder, make_dir
from spread.integrity import CHANGED, DIGEST_KEY, digest_matches, signed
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
    process trains it). config.json carries a digest of its content (as results.json does): one
    changed after it was written is rewritten, with a warning, when the run's results.json says
    it is this run; otherwise it is refused, naming it, unless ``force``.
    """
    out = Path(out)
    check_folder(out)
    config_path = out / "config.json"
    if config_path.is_file():
        saved = read_json(config_path)
        if digest_matches(saved) is False and force:
            saved = None  # says nothing of the run it was: that run is deleted below
        elif digest_matches(saved) is False:
            if with_defaults(results_config(out)) != resolved:
                raise RunFolderError(
                    f"{config_path}: {CHANGED}, and the run's results.json does not say it is this run; "
                    "restore it, choose another --out, or pass --force (force=True) to delete that run and "
                    "start this one"
                )
            warnings.warn(f"{config_path}: {CHANGED}; rewritten from results.json", stacklevel=3)
            saved = resolved
        existing = with_defaults(unsigned(saved))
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
    atomic_write_json(config_path, signed(resolved))


def read_json(path: Path) -> Any:
    """``path``'s JSON content; None for a file that is not JSON (or not UTF-8 text)."""
    try:
        return json.loads(path.read_bytes())
    except (ValueError, RecursionError):  # not JSON, not UTF-8, nested too deep
        return None


def unsigned(config: Any) -> Any:
    """A saved config without its digest (which is no config key)."""
    return {k: v for k, v in config.items() if k != DIGEST_KEY} if isinstance(config, dict) else config


def results_config(out: Path) -> Any:
    """The config the run's results.json holds, if that file is intact (its digest matches); else None."""
    results = read_json(out / "results.json") if (out / "results.json").is_file() else None
    if not isinstance(results, dict) or digest_matches(results) is False:
        return None
    return results.get("config")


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
