"""The lifelong training engine: typed config, the one loop, checkpoints, `spread train`.

The trainer is imported on first use, so that `spread.training.config` stays light (the sweep and
the CLI import it; the algos import nothing from here).
"""

from spread.training.config import ConfigError, RunConfig, make_preset, resolve_config

_TRAINER_NAMES = ("NonFiniteLossError", "RunFolderError", "Trainer", "run_training")


def __getattr__(name: str):
    if name in _TRAINER_NAMES:
        from spread.training import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ConfigError", "RunConfig", "make_preset", "resolve_config", *_TRAINER_NAMES]
