"""The lifelong training engine: typed config, the one loop, checkpoints, `spread train`.

The trainer is imported on first use, so that `spread.training.config` stays light (the sweep and
the CLI import it; the algos import nothing from here).
"""

import importlib

from spread.training.config import ConfigError, RunConfig, make_preset, resolve_config

# name -> the module that defines it (imported on first use: the trainer pulls in torch)
_LAZY = {
    "NonFiniteLossError": "spread.training.guards",
    "RunFolderError": "spread.training.run_folder",
    "Trainer": "spread.training.trainer",
    "run_training": "spread.training.trainer",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ConfigError", "RunConfig", "make_preset", "resolve_config", *_LAZY]
