"""The format of a policy folder that stands alone, laid out as a Hugging Face Hub model repository.

    config.json        the PolicyConfig, the observation and action spec, the text encoder and its
                       normalisation, the benchmark and every one of its tasks with its instruction
                       and its task embedding, and (from a run) what it learnt and how well
    model.safetensors  the weights
    README.md          a model card: what it was trained on, its success matrix, FWT/NBT/AUC, the command

The embeddings are stored so that acting needs no text encoder (minilm takes seconds to load, bert
and clip need weights from a hub) and is fed exactly what training fed: under
``policy.text_norm=suite`` a task's embedding depends on every instruction of the suite.

This module writes and reads the folder and knows no model class (the policy's own
``save_pretrained`` / ``from_pretrained``, from ``StandAlonePolicy``, and
``pretrained.PretrainedPolicy`` build on it): config.json's ``policy_class`` names the model class
and its ``policy`` section is that class's ``config_class``, whose ``to_dict`` wrote it. A
folder that is missing a file, or holds a config or weights that do not fit, raises
``PretrainedPolicyError`` with one line saying what.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

from spread.benchmarks.base import CAMERA_KEYS, TaskSpec
from spread.files import atomic_write_bytes, atomic_write_json, make_dir

FORMAT = "spread-policy"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "README.md"
IMAGE_CONVENTIONS = ("upright", "flipped")


class PretrainedPolicyError(ValueError):
    """A policy folder (or hub id) that is missing, incomplete, or does not hold a spread policy."""


def weights_bytes(policy: torch.nn.Module) -> bytes:
    """The policy's state dict as safetensors bytes (CPU, contiguous)."""
    return safetensors_bytes({k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()})


class StandAlonePolicy:
    """``save_pretrained`` / ``from_pretrained`` for a model class with a ``config_class`` (whose
    ``from_dict`` rebuilds what ``config.to_dict()`` wrote) that is built from that config alone."""

    def save_pretrained(self, folder, **kwargs) -> Path:
        """config.json, model.safetensors and a README.md model card in ``folder``; the keyword
        arguments (benchmark, tasks, task_embeddings, ...) are ``policy_folder.save_pretrained``'s."""
        return save_pretrained(self, folder, **kwargs)

    @classmethod
    def from_pretrained(cls, source, device="cpu", revision: str | None = None):
        """The policy of a ``save_pretrained`` folder or Hugging Face Hub id, in eval mode (with its
        task embeddings: ``PretrainedPolicy.from_pretrained``, which takes any policy class)."""
        return load_folder(source, cls, device, revision)[1]


# ----------------------------------------------------------------------------------- saving
def policy_spec(config) -> tuple[dict, dict]:
    """What the policy takes (one step's observation) and gives, as shapes and dtypes."""
    image = {"shape": [config.image_size, config.image_size, 3], "dtype": "uint8"}
    observation = {key: dict(image) for key in CAMERA_KEYS}
    observation["joint_states"] = {"shape": [config.joint_dim], "dtype": "float32"}
    observation["gripper_states"] = {"shape": [config.gripper_dim], "dtype": "float32"}
    action = {"shape": [config.action_dim], "dtype": "float32", "low": -1.0, "high": 1.0}
    return observation, action


def save_pretrained(
    policy: torch.nn.Module,
    folder: str | Path,
    *,
    benchmark: str,
    tasks: Sequence[TaskSpec],
    task_embeddings: torch.Tensor,
    text_encoder: str,
    text_norm: str,
    image_convention: str = "upright",
    results: Mapping[str, Any] | None = None,
    command: str | None = None,
) -> Path:
    """Write ``folder``/config.json, model.safetensors and README.md, each atomically; return ``folder``.

    ``tasks``: the benchmark's tasks (``bench.tasks``); ``task_embeddings`` (len(tasks), text_dim)
    their ``task_emb`` rows, in that order. ``results``: the run's results.json, for what it learnt
    and how well (card and ``training``); ``command``: the command that made it.
    """
    config = policy.config
    embeddings = torch.as_tensor(task_embeddings, dtype=torch.float32).detach().cpu()
    if embeddings.shape != (len(tasks), config.text_dim) or not torch.isfinite(embeddings).all():
        raise PretrainedPolicyError(
            f"task_embeddings must be finite ({len(tasks)}, {config.text_dim}): one row per task of "
            f"{benchmark}, of the policy's text_dim; got {tuple(embeddings.shape)}"
        )
    if image_convention not in IMAGE_CONVENTIONS:
        raise PretrainedPolicyError(
            f"image_convention must be one of {IMAGE_CONVENTIONS}; got {image_convention!r}"
        )
    observation, action = policy_spec(config)
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy_class": type(policy).__name__,
        "policy": config.to_dict(),
        "observation": observation,
        "image_convention": image_convention,
        "action": action,
        "text_encoder": text_encoder,
        "text_norm": text_norm,
        "benchmark": benchmark,
        # float32 -> float -> JSON -> float32 is exact: these are the rows training fed
        "tasks": [
            {"index": t.index, "name": t.name, "language": t.language, "embedding": row.tolist()}
            for t, row in zip(tasks, embeddings)
        ],
    }
    if results is not None or command:
        meta["training"] = training_summary(results or {}, command)
    return write_folder(folder, policy, meta)


def write_folder(folder: str | Path, policy: torch.nn.Module, meta: Mapping[str, Any]) -> Path:
    """config.json (``meta``), model.safetensors and the card made from ``meta``, each atomically."""
    folder = Path(folder)
    make_dir(folder)
    atomic_write_json(folder / CONFIG_FILE, meta)
    atomic_write_bytes(folder / WEIGHTS_FILE, weights_bytes(policy))
    atomic_write_bytes(folder / CARD_FILE, model_card(meta).encode())
    return folder


def training_summary(results: Mapping[str, Any], command: str | None = None) -> dict[str, Any]:
    """What a run's results.json says about the policy it ended with."""
    metrics = results.get("metrics") or {}
    keys = ("algo", "seed", "preset", "task_order", "stages", "success_matrix", "config")
    summary = {key: results.get(key) for key in keys}  # the config: `spread eval` evaluates as the run did
    summary.update({key: metrics.get(key) for key in ("fwt", "nbt", "auc")})
    summary["command"] = command
    return summary


def is_policy_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds a policy saved by ``save_pretrained`` (its config.json says so)."""
    try:
        meta = json.loads((Path(folder) / CONFIG_FILE).read_text())
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT


def _percent(value) -> str:
    return "" if value is None else f"{100 * value:.1f}"


def model_card(meta: Mapping[str, Any]) -> str:
    """README.md of a policy folder: a Hub model card (YAML front matter), from its config.json."""
    training = meta.get("training") or {}
    policy = meta["policy"]
    by_index = {t["index"]: t for t in meta["tasks"]}
    order = training.get("task_order") or []
    sizes = policy.get("base", policy)  # a hierarchical policy's ResNet-T sizes are its sub-skills'
    shape = f"`{sizes['preset']}` size, {sizes['image_size']} px images, windows of {sizes['seq_len']} steps"
    name, what = "ResNet-T", f"ResNet-T GMM policy ({shape})"
    if "n_skills" in policy:
        name = "Hierarchical"
        what = (
            f"hierarchical policy (BUDS / LOTUS: a meta-controller picks one of {policy['n_skills']} "
            f"ResNet-T GMM sub-skills every {policy['meta_every']} steps; {shape})"
        )
    lines = [
        "---",
        "library_name: spread",
        "tags: [robotics, imitation-learning, lifelong-learning, spread]",
        "---",
        "",
        f"# {training.get('algo') or name} policy for {meta['benchmark']}",
        "",
        f"A {what} made with spread (the `spread-lil` package) for its "
        f"`{meta['benchmark']}` benchmark. Task embeddings: `{meta['text_encoder']}`, normalised "
        f"`{meta['text_norm']}`; those of all {len(meta['tasks'])} tasks are in config.json, so acting "
        "needs no text encoder.",
        "",
        "```python",
        "from spread.models import PretrainedPolicy",
        "",
        'policy = PretrainedPolicy.from_pretrained("<this folder or hub id>")',
        "act = policy.actor(task=0)  # then action = act(obs) for each observation of an episode",
        "```",
    ]
    if order:
        lines += ["", "## Trained on", "", "| position | task | instruction |", "|---|---|---|"]
        lines += [f"| {p} | {k} | {by_index[k]['language']} |" for p, k in enumerate(order) if k in by_index]
    matrix = training.get("success_matrix")
    if matrix:
        head = " | ".join(str(p) for p in range(len(matrix)))
        lines += ["", "## Success matrix (%)", ""]
        lines += ["Row τ: after learning the task at stream position τ; column k: on the task at k.", ""]
        lines += [f"| after \\ on | {head} |", "|---" * (len(matrix) + 1) + "|"]
        lines += [
            f"| {tau} | " + " | ".join(_percent(v) for v in row) + " |" for tau, row in enumerate(matrix)
        ]
    if any(training.get(key) is not None for key in ("fwt", "nbt", "auc")):
        lines += ["", "| FWT | NBT | AUC |", "|---|---|---|"]
        lines += ["| " + " | ".join(_percent(training.get(key)) for key in ("fwt", "nbt", "auc")) + " |"]
    if training.get("command"):
        lines += ["", "## Made by", "", "```", training["command"], "```"]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------- loading
def resolve_folder(source: str | Path, revision: str | None = None) -> Path:
    """A local folder as it is; anything else as a Hugging Face Hub id, downloaded (cached)."""
    path = Path(source).expanduser()
    if path.is_dir():
        return path
    if path.exists():
        raise PretrainedPolicyError(f"{source}: not a folder (a policy is a folder holding {CONFIG_FILE})")
    from huggingface_hub import snapshot_download
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(str(source))
    except HFValidationError:
        raise PretrainedPolicyError(f"{source}: no such policy folder (nor a Hugging Face Hub id)") from None
    try:
        return Path(snapshot_download(str(source), revision=revision))
    except Exception as exc:  # the hub raises HTTP, offline and cache errors alike
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PretrainedPolicyError(
            f"{str(source)!r} is no local folder and cannot be fetched from the Hugging Face Hub: {reason}"
        ) from None


def _field(meta: Mapping, key: str, kind: type, path: Path):
    value = meta.get(key)
    if isinstance(value, bool) or not isinstance(value, kind):
        raise PretrainedPolicyError(f"{path}: {key!r} must be of type {kind.__name__}; got {value!r}")
    return value


def read_meta(folder: Path) -> dict[str, Any]:
    """config.json of a policy folder, checked for the format and the fields every policy has."""
    path = folder / CONFIG_FILE
    if not path.is_file():
        raise PretrainedPolicyError(
            f"{folder}: no {CONFIG_FILE}; a spread policy folder holds {CONFIG_FILE} and {WEIGHTS_FILE}"
        )
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise PretrainedPolicyError(f"{path}: unreadable ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise PretrainedPolicyError(
            f"{path}: not a spread policy config (format {found!r}, expected {FORMAT!r})"
        )
    version = _field(meta, "format_version", int, path)
    if version > FORMAT_VERSION:
        raise PretrainedPolicyError(
            f"{path}: format version {version} is newer than this spread reads ({FORMAT_VERSION}): upgrade"
        )
    for key in ("benchmark", "text_encoder", "text_norm", "image_convention"):
        _field(meta, key, str, path)
    if meta.get("policy_class") is not None:
        _field(meta, "policy_class", str, path)
    _field(meta, "policy", dict, path)
    return meta


def policy_config(meta: Mapping[str, Any], config_class: type, path: Path) -> Any:
    """The ``policy`` section of a read config.json as ``config_class``, its tasks checked against it."""
    try:
        config = config_class.from_dict(meta["policy"])
    except (TypeError, ValueError) as exc:
        raise PretrainedPolicyError(f"{path}: 'policy': {exc}") from None
    text_dim = config.text_dim
    tasks = _field(meta, "tasks", list, path)
    for i, task in enumerate(tasks):
        where = path.with_name(f"{CONFIG_FILE} tasks[{i}]")
        if not isinstance(task, dict):
            raise PretrainedPolicyError(f"{where}: must be an object; got {task!r}")
        _field(task, "index", int, where)
        _field(task, "name", str, where)
        _field(task, "language", str, where)
        row = task.get("embedding")
        if not (
            isinstance(row, list)
            and len(row) == text_dim
            and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in row)
        ):
            raise PretrainedPolicyError(
                f"{where}: 'embedding' must be {text_dim} finite numbers (the policy's text_dim)"
            )
    if len({task["index"] for task in tasks}) != len(tasks) or not tasks:
        raise PretrainedPolicyError(f"{path}: 'tasks' must list each task once, by distinct indices")
    return config


def load_weights(folder: Path, policy: torch.nn.Module) -> None:
    """Load model.safetensors into ``policy``, checked key by key and shape by shape first."""
    path = folder / WEIGHTS_FILE
    if not path.is_file():
        raise PretrainedPolicyError(
            f"{folder}: no {WEIGHTS_FILE}; a spread policy folder holds {CONFIG_FILE} and {WEIGHTS_FILE}"
        )
    try:
        state = load_file(str(path))
    except (OSError, SafetensorError) as exc:
        raise PretrainedPolicyError(f"{path}: unreadable weights ({exc})") from None
    problems = misfit(policy, state)
    if problems:
        raise PretrainedPolicyError(f"{path} does not fit the policy of {CONFIG_FILE}: {problems}")
    policy.load_state_dict(state)


def misfit(policy: torch.nn.Module, state: Mapping[str, torch.Tensor]) -> str | None:
    """Which tensors of ``state`` do not fit ``policy`` ("tensors 1 missing (e.g. ...)"); None if all do."""
    expected = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [k for k in expected if k in state and tuple(state[k].shape) != expected[k]]
    problems = [f"{len(missing)} missing (e.g. {missing[0]})"] if missing else []
    problems += [f"{len(unexpected)} unexpected (e.g. {unexpected[0]})"] if unexpected else []
    if shapes:
        k = shapes[0]
        problems.append(
            f"{len(shapes)} of another shape (e.g. {k} {tuple(state[k].shape)}, expected {expected[k]})"
        )
    return f"tensors {'; '.join(problems)}" if problems else None


def load_folder(
    source: str | Path,
    policy_class: type | Callable[[str | None], type],
    device="cpu",
    revision: str | None = None,
):
    """(config.json as read, the policy in eval mode on ``device``) of a folder or a Hub id.

    ``policy_class``: the model class, which the folder must name (or name none), or a function
    from the class name config.json gives (None where it gives none) to the class to build.
    """
    folder = resolve_folder(source, revision)
    meta, path = read_meta(folder), folder / CONFIG_FILE
    named = meta.get("policy_class")
    if isinstance(policy_class, type):
        if named not in (None, policy_class.__name__):
            raise PretrainedPolicyError(
                f"{path}: holds a {named}, not a {policy_class.__name__} "
                "(PretrainedPolicy.from_pretrained loads a folder of any policy class)"
            )
    else:
        try:
            policy_class = policy_class(named)
        except PretrainedPolicyError as exc:
            raise PretrainedPolicyError(f"{path}: {exc}") from None
    config = policy_config(meta, policy_class.config_class, path)
    with torch.random.fork_rng(devices=[]):  # the initial weights, overwritten, draw from a copy
        policy = policy_class(config)
    load_weights(folder, policy)
    return meta, policy.to(device).eval()
