"""Benchmarks: task suites with environments, fixed evaluation init states and scripted experts.

``get_benchmark(name)`` is the only entry point the rest of the package uses.
"""

from __future__ import annotations

import importlib

from spread.benchmarks.base import Benchmark, TaskSpec

# benchmark name -> "module:factory"; the module is imported on first use so that the LIBERO
# extra is needed only by LIBERO benchmarks.
_REGISTRY: dict[str, str] = {
    "tabletop_object": "spread.benchmarks.tabletop:make_benchmark",
    "tabletop_spatial": "spread.benchmarks.tabletop:make_benchmark",
    "tabletop_goal": "spread.benchmarks.tabletop:make_benchmark",
    "libero_object": "spread.benchmarks.libero:make_benchmark",
    "libero_goal": "spread.benchmarks.libero:make_benchmark",
    "libero_spatial": "spread.benchmarks.libero:make_benchmark",
    "libero_10": "spread.benchmarks.libero:make_benchmark",
    "libero_90": "spread.benchmarks.libero:make_benchmark",
}

BENCHMARK_NAMES = tuple(_REGISTRY)


def get_benchmark(name: str, **kwargs) -> Benchmark:
    """Return the benchmark called ``name`` (see ``BENCHMARK_NAMES``)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown benchmark {name!r}; choose from {', '.join(BENCHMARK_NAMES)}")
    module_name, factory = _REGISTRY[name].split(":")
    module = importlib.import_module(module_name)
    return getattr(module, factory)(name, **kwargs)


def benchmark_version(name: str) -> str:
    """The version a benchmark's recorded demos carry (its module's ``VERSION``; "" if none),
    read without building the benchmark."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown benchmark {name!r}; choose from {', '.join(BENCHMARK_NAMES)}")
    module = importlib.import_module(_REGISTRY[name].split(":")[0])
    return str(getattr(module, "VERSION", ""))


def demo_cache_name(name: str, image_size: int) -> str:
    """Folder name of the default demo cache: a new benchmark version never reads old demos."""
    version = benchmark_version(name)
    return f"{name}_{image_size}px" + (f"_v{version}" if version else "")


__all__ = [
    "BENCHMARK_NAMES",
    "Benchmark",
    "TaskSpec",
    "benchmark_version",
    "demo_cache_name",
    "get_benchmark",
]
