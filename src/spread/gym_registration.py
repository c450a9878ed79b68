"""Registers the ``spread/<benchmark>-v0`` gymnasium ids when ``spread`` is imported, cheaply.

Importing gymnasium (numpy under it) costs 0.2-0.3 s, which ``spread --help`` and every command
that needs neither should not pay. So the ids are registered at once when gymnasium is already
imported, and otherwise the moment it is: a finder ahead of the others hands out gymnasium's own
import spec with its loader wrapped to register after gymnasium's module has run.
"""

from __future__ import annotations

import sys


def _register() -> None:
    from spread.benchmarks.gym_envs import register_envs

    register_envs()


class _RegisterAfterGymnasium:
    """A meta path finder (the protocol: ``importlib.abc`` itself costs 0.1 s to import)."""

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        import importlib.util

        sys.meta_path.remove(self)  # one use: found through the other finders from here on
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            return spec
        run = spec.loader.exec_module

        def exec_module(module) -> None:
            run(module)
            _register()

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    """Register the ids now if gymnasium is imported, else when it is."""
    if "gymnasium" in sys.modules:
        _register()
    elif not any(isinstance(finder, _RegisterAfterGymnasium) for finder in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterGymnasium())
