"""Lifelong-learning methods, each a short composition of parts (see base.py and docs/training.md).

The names below are imported from base.py on first use: the config reads ``spread.algos.settings``
(no torch) without loading the methods.
"""

_BASE_NAMES = (
    "AlgoSettings",
    "Method",
    "Part",
    "TrainContext",
    "build_method",
    "method_keys",
    "method_names",
    "method_settings",
    "register",
)


def __getattr__(name: str):
    if name in _BASE_NAMES:
        from spread.algos import base

        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = list(_BASE_NAMES)
