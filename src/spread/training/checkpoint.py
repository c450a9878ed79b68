"""Atomic checkpoints: the deployable policy apart from the training state, both as safetensors.

Layout of one checkpoint folder::

    model.safetensors      the policy's weights (what a user deploys)
    config.json            the PolicyConfig to rebuild it
    training_state.safetensors   everything else: algorithm state (teacher, Fisher, masks,
                           replay indices), optimizer, scheduler, RNG states, run progress
    checksums.json         the sha256 of each of the three, written after them

``training_state`` holds an arbitrary tree (dicts with str/int keys, lists, tuples, tensors,
numpy arrays, JSON scalars): tensors go into the safetensors payload, the tree's shape into its
metadata. Every file is written to a temporary name, fsynced and ``os.replace``d (and its folder
fsynced), and a run's ``latest.json`` pointer moves only after a whole folder is complete, so a
kill at any moment leaves the previous checkpoint intact and nothing truncated is ever read as
valid. The last two checkpoints are kept: one that fails to load anyway (a bad disk, a copy cut
short, a flipped bit its checksum catches) is reported in one warning and the one before it is used.
A write that fails (a full disk, a read-only folder) removes its temporary file and raises
``RunWriteError`` naming the file: what was written before stays as it was.
"""

from __future__ import annotations

import json
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

from spread.files import atomic_write_bytes, atomic_write_json, make_dir, sha256_file
from spread.models.policy_folder import misfit, weights_bytes
from spread.models.pretrained import DEFAULT_POLICY_CLASS, policy_class

_TREE_KEY = "spread_tree"
CHECKSUMS = "checksums.json"
_CHECKED = ("model.safetensors", "config.json", "training_state.safetensors")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, incomplete or does not match the run."""


class CheckpointWarning(UserWarning):
    """A checkpoint that does not load and was passed over for the one before it."""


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


def save_tree(path: Path, tree: Any) -> str:
    """Store a nested state atomically as one safetensors file; return the file's sha256."""
    tensors: dict[str, torch.Tensor] = {}
    metadata = {_TREE_KEY: json.dumps(_encode(tree, tensors))}
    return atomic_write_bytes(path, safetensors_bytes(tensors, metadata=metadata))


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


def policy_config_json(policy: torch.nn.Module) -> dict[str, Any]:
    """A saved policy's config.json: its config, with ``policy_class`` naming a class other than
    ResNet-T (a folder naming none, as every one written before, holds a ResNet-T)."""
    config = policy.config.to_dict()
    name = type(policy).__name__
    return config if name == DEFAULT_POLICY_CLASS else {"policy_class": name, **config}


def save_policy(folder: Path, policy: torch.nn.Module) -> dict[str, str]:
    """``model.safetensors`` + ``config.json`` (``policy_config_json``), each written atomically;
    their sha256."""
    folder = Path(folder)
    make_dir(folder)
    return {
        "model.safetensors": atomic_write_bytes(folder / "model.safetensors", weights_bytes(policy)),
        "config.json": atomic_write_json(folder / "config.json", policy_config_json(policy)),
    }


def load_policy_state(folder: Path) -> dict[str, torch.Tensor]:
    path = Path(folder) / "model.safetensors"
    if not path.is_file():
        raise CheckpointError(f"{path}: policy weights are missing")
    try:
        return load_file(str(path))
    except Exception as exc:
        raise CheckpointError(f"{path}: unreadable policy weights ({exc})") from None


def load_policy(folder: Path, device: str | torch.device = "cpu", method=None):
    """Rebuild a saved policy (eval mode) from ``folder``: a ResNet-T, or the class its config names.

    With ``method`` (the run's ``algos.Method``), the flat policy of a method that acts through a
    model of its own (``trains_policy`` False: BUDS, LOTUS) is refused: their runs saved that
    untrained policy before they saved the hierarchical one.
    """
    config_path = Path(folder) / "config.json"
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: policy config is missing")
    try:
        config = json.loads(config_path.read_text())
        if not isinstance(config, dict):
            raise TypeError(f"a {type(config).__name__}, not an object")
        cls = policy_class(config.pop("policy_class", None))
        policy = cls(cls.config_class.from_dict(config))
    except (OSError, ValueError, TypeError, KeyError, RecursionError) as exc:
        raise CheckpointError(f"{config_path}: unreadable policy config ({exc})") from None
    if method is not None and not method.trains_policy and cls.__name__ == DEFAULT_POLICY_CLASS:
        raise CheckpointError(
            f"{folder} holds the flat ResNet-T policy, which {method.name} never trains (saved in place "
            "of its hierarchical policy by an older spread); the run's `spread train` command rewrites "
            "its last stage's policy and RUN/policy from the checkpoint"
        )
    state = load_policy_state(folder)
    problems = misfit(policy, state)
    if problems:
        raise CheckpointError(
            f"{Path(folder) / 'model.safetensors'} does not fit the policy of config.json: {problems}"
        )
    policy.load_state_dict(state)
    return policy.to(device).eval()


_FOLDER = re.compile(r"^ckpt_(\d+)$")


def _verify_checksums(folder: Path) -> None:
    """Each file against the checksum saved with it: safetensors reads a flipped bit as a wrong weight."""
    path = folder / CHECKSUMS
    if not path.is_file():
        return  # a checkpoint written before checksums were kept
    try:
        expected = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable checksums ({exc})") from None
    if not isinstance(expected, dict):
        raise CheckpointError(f"{path}: unreadable checksums (not a JSON object)")
    for name, digest in expected.items():
        file = folder / str(name)
        if file.is_file() and sha256_file(file) != digest:
            raise CheckpointError(f"{file}: contents do not match their checksum (a corrupt file)")


class CheckpointStore:
    """Numbered checkpoint folders under ``root`` with an atomically moved ``latest.json`` pointer.

    The newest ``keep`` folders stay. ``load_latest`` walks back from the pointer's folder to the
    first that loads, warning once for each one it passes over; the next ``save`` then takes the
    number after the one loaded, replacing the folder that did not load.
    """

    def __init__(self, root: Path, keep: int = 2):
        self.root = Path(root)
        self.keep = max(1, keep)
        self._loaded: int | None = None  # the number load_latest fell back to, when it did

    def save(self, policy: torch.nn.Module, training_state: Any) -> Path:
        make_dir(self.root)
        if self._loaded is not None:
            latest = self._loaded
        else:
            try:
                latest = self.latest_number()
            except CheckpointError:  # a corrupt pointer: count on from the folders
                latest = max(self.folder_numbers(), default=None)
        number = 0 if latest is None else latest + 1
        folder = self.folder(number)
        if folder.exists():  # left by a kill before its pointer moved, or did not load: rewrite it
            shutil.rmtree(folder)
        # the checksums of the bytes written, not of a second read (which would re-read the checkpoint)
        digests = save_policy(folder, policy)
        digests["training_state.safetensors"] = save_tree(
            folder / "training_state.safetensors", training_state
        )
        atomic_write_json(folder / CHECKSUMS, {name: digests[name] for name in _CHECKED})
        atomic_write_json(self.pointer, {"folder": folder.name, "number": number})
        self._loaded = None
        for old in self.folder_numbers():
            if old <= number - self.keep:
                shutil.rmtree(self.folder(old), ignore_errors=True)
        return folder

    @property
    def pointer(self) -> Path:
        """``latest.json``: the number of the newest completed checkpoint."""
        return self.root / "latest.json"

    def folder(self, number: int) -> Path:
        """Where checkpoint ``number`` lives (whether or not it exists)."""
        return self.root / f"ckpt_{number:06d}"

    def latest_folder(self) -> Path | None:
        """The folder the pointer names (None before the first checkpoint); a corrupt pointer raises."""
        number = self.latest_number()
        return None if number is None else self.folder(number)

    def folder_numbers(self) -> list[int]:
        """The numbers of the checkpoint folders present, complete or not, in increasing order."""
        if not self.root.is_dir():
            return []
        matches = (_FOLDER.match(p.name) for p in self.root.iterdir() if p.is_dir())
        return sorted(int(m.group(1)) for m in matches if m)

    def latest_number(self) -> int | None:
        pointer = self.pointer
        if not pointer.is_file():
            return None
        try:
            return int(json.loads(pointer.read_text())["number"])
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{pointer}: corrupt checkpoint pointer ({exc})") from None

    def load_latest(self) -> tuple[dict[str, torch.Tensor], Any] | None:
        """``(policy_state, training_state)`` of the newest checkpoint that loads; None before the first.

        Raises ``CheckpointError``, saying what to delete, when checkpoints exist and none loads.
        """
        problems = []
        try:
            number = self.latest_number()
        except CheckpointError as exc:  # each folder's files are atomic: try the newest folder first
            number = None
            problems.append(str(exc))
        if number is None and not problems:
            return None  # no pointer: no checkpoint was ever completed
        # folders after the pointer's were never completed; the pointer's and earlier ones were
        candidates = [n for n in self.folder_numbers() if number is None or n <= number]
        if number is not None and number not in candidates:
            problems.append(f"{self.folder(number)}: checkpoint folder is missing")
        for n in reversed(candidates):
            folder = self.folder(n)
            try:
                _verify_checksums(folder)
                loaded = load_policy_state(folder), load_tree(folder / "training_state.safetensors")
            except CheckpointError as exc:
                problems.append(str(exc))
                continue
            for problem in problems:  # one line for each checkpoint passed over
                warnings.warn(
                    f"{problem}; resuming from the previous checkpoint, {folder}",
                    CheckpointWarning,
                    stacklevel=2,
                )
            self._loaded = None if n == number else n
            return loaded
        raise CheckpointError(
            f"no checkpoint in {self.root} loads ({'; '.join(problems)}); delete {self.root} to start "
            "this run over from its beginning"
        )
