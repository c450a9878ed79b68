"""The machine a run runs on: its device, its mixed precision, and the versions it records."""

from __future__ import annotations

import contextlib
import platform

import numpy as np
import torch

from spread.training.config import ConfigError, RunConfig


def resolve_device(cfg: RunConfig) -> torch.device:
    wanted = cfg.device.device
    if wanted == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if wanted.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device.device={wanted!r} but CUDA is not available here; use cpu or auto")
    return torch.device(wanted)


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's CPU threads at ``n`` (0: unchanged) inside the context, as they were after it."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def autocast_context(cfg: RunConfig, device: torch.device):
    use_bf16 = cfg.device.amp == "bf16" or (cfg.device.amp == "auto" and device.type == "cuda")
    if use_bf16:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def versions() -> dict[str, str]:
    import spread

    out = {"spread": spread.__version__, "torch": torch.__version__, "numpy": np.__version__}
    out["python"] = platform.python_version()
    # the CPU kernels torch dispatches to (AVX2, AVX512, ...): they round differently, so two
    # machines train the same config to different last digits
    out["cpu"] = torch.backends.cpu.get_cpu_capability()
    try:
        import mujoco

        out["mujoco"] = mujoco.__version__
    except ImportError:  # pragma: no cover - mujoco is a dependency
        pass
    return out
