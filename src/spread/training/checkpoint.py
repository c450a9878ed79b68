"""Atomic checkpoints: the deployable policy apart from the training state, both as safetensors.

Layout of one checkpoint folder::

    model.safetensors      the policy's weights (what a user deploys)
    config.json            the PolicyConfig to rebuild it
    training_state.safetensors   everything else: algorithm state (teacher, Fisher, masks,
                           replay indices), optimizer, scheduler, RNG states, run progress

``training_state`` holds an arbitrary tree (dicts with str/int keys, lists, tuples, tensors,
numpy arrays, JSON scalars): tensors go into the safetensors payload, the tree's shape into its
metadata. Every file is written to a temporary name and ``os.replace``d, and a run's
``latest.json`` pointer moves only after a whole folder is complete, so a kill at any moment
leaves the previous checkpoint intact and nothing truncated is ever read as valid.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

_TREE_KEY = "spread_tree"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, incomplete or does not match the run."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())


def _encode(node: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(node, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = node.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(node, np.ndarray):
        key = f"t{len(tensors)}"
        tensors[key] = torch.from_numpy(np.ascontiguousarray(node))
        return {"__ndarray__": key}
    if isinstance(node, dict):
        return {"__dict__": [[_encode(k, tensors), _encode(v, tensors)] for k, v in node.items()]}
    if isinstance(node, tuple):
        return {"__tuple__": [_encode(v, tensors) for v in node]}
    if isinstance(node, list):
        return [_encode(v, tensors) for v in node]
    if isinstance(node, np.generic):
        return node.item()
    if node is None or isinstance(node, bool | int | float | str):
        return node
    raise TypeError(f"cannot store a {type(node).__name__} in a training state")


def _decode(node: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(node, list):
        return [_decode(v, tensors) for v in node]
    if isinstance(node, dict):
        if "__tensor__" in node:
            return tensors[node["__tensor__"]]
        if "__ndarray__" in node:
            return tensors[node["__ndarray__"]].numpy()
        if "__tuple__" in node:
            return tuple(_decode(v, tensors) for v in node["__tuple__"])
        return {_decode(k, tensors): _decode(v, tensors) for k, v in node["__dict__"]}
    return node


def save_tree(path: Path, tree: Any) -> None:
    """Store a nested state atomically as one safetensors file."""
    tensors: dict[str, torch.Tensor] = {}
    encoded = _encode(tree, tensors)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata={_TREE_KEY: json.dumps(encoded)})
    with open(tmp, "rb+") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def load_tree(path: Path) -> Any:
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: training state file is missing")
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for truncated files
        raise CheckpointError(f"{path}: unreadable training state ({exc})") from None
    if _TREE_KEY not in metadata:
        raise CheckpointError(f"{path}: not a spread training state (no {_TREE_KEY!r} metadata)")
    return _decode(json.loads(metadata[_TREE_KEY]), tensors)


def stage_policy_dir(run_dir: Path, stage: int) -> Path:
    """Where a run keeps the policy it had after ``stage`` (``policies/stage_<k>``)."""
    return Path(run_dir) / "policies" / f"stage_{stage}"


def saved_policy_stages(run_dir: Path) -> list[int]:
    """The stages a run saved a policy after, in training order (stage_10 after stage_2)."""
    folders = (Path(run_dir) / "policies").glob("stage_*")
    suffixes = (folder.name.removeprefix("stage_") for folder in folders if folder.is_dir())
    return sorted(int(suffix) for suffix in suffixes if suffix.isdigit())


def save_policy(folder: Path, policy: torch.nn.Module) -> None:
    """``model.safetensors`` + ``config.json`` (the PolicyConfig), each written atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    tmp = folder / f".model.safetensors.tmp{os.getpid()}"
    save_file(state, str(tmp))
    os.replace(tmp, folder / "model.safetensors")
    atomic_write_json(folder / "config.json", policy.config.to_dict())


def load_policy_state(folder: Path) -> dict[str, torch.Tensor]:
    path = Path(folder) / "model.safetensors"
    if not path.is_file():
        raise CheckpointError(f"{path}: policy weights are missing")
    try:
        return load_file(str(path))
    except Exception as exc:
        raise CheckpointError(f"{path}: unreadable policy weights ({exc})") from None


def load_policy(folder: Path, device: str | torch.device = "cpu"):
    """Rebuild a saved ResNet-T policy (eval mode) from ``folder``."""
    from spread.models import PolicyConfig, ResNetTPolicy

    config_path = Path(folder) / "config.json"
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: policy config is missing")
    policy = ResNetTPolicy(PolicyConfig.from_dict(json.loads(config_path.read_text())))
    policy.load_state_dict(load_policy_state(folder))
    return policy.to(device).eval()


class CheckpointStore:
    """Numbered checkpoint folders under ``root`` with an atomically moved ``latest.json`` pointer."""

    def __init__(self, root: Path, keep: int = 1):
        self.root = Path(root)
        self.keep = keep

    def save(self, policy: torch.nn.Module, training_state: Any) -> Path:
        self.root.mkdir(parents=True, exist_ok=True)
        latest = self.latest_number()
        number = 0 if latest is None else latest + 1
        folder = self.root / f"ckpt_{number:06d}"
        if folder.exists():  # left by a kill before its pointer moved: never valid, rewrite it
            shutil.rmtree(folder)
        save_policy(folder, policy)
        save_tree(folder / "training_state.safetensors", training_state)
        atomic_write_json(self.root / "latest.json", {"folder": folder.name, "number": number})
        for old in sorted(self.root.glob("ckpt_*")):
            if old.name != folder.name and int(old.name.split("_")[1]) <= number - self.keep:
                shutil.rmtree(old, ignore_errors=True)
        return folder

    def latest_number(self) -> int | None:
        pointer = self.root / "latest.json"
        if not pointer.is_file():
            return None
        try:
            return int(json.loads(pointer.read_text())["number"])
        except (ValueError, KeyError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{pointer}: corrupt checkpoint pointer ({exc})") from None

    def load_latest(self) -> tuple[dict[str, torch.Tensor], Any] | None:
        """``(policy_state, training_state)`` of the newest complete checkpoint, or None."""
        number = self.latest_number()
        if number is None:
            return None
        folder = self.root / f"ckpt_{number:06d}"
        return load_policy_state(folder), load_tree(folder / "training_state.safetensors")
