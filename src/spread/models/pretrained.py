"""A saved policy with what it needs to act: ``PretrainedPolicy`` (the folder's format is
``policy_folder``).

    policy = PretrainedPolicy.from_pretrained("runs/er0/policy")  # a folder or a hub id
    act = policy.actor(task=0)                                     # observation dict -> (7,) action

The policy is of the class its folder names (``POLICY_CLASSES``: the flat ResNet-T, or BUDS' and
LOTUS's ``HierarchicalPolicy``); ``policy_class`` is what a run's stage folders are loaded with too.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spread.benchmarks.base import TaskSpec
from spread.models.policy_folder import (
    CARD_FILE,
    CONFIG_FILE,
    FORMAT,
    WEIGHTS_FILE,
    PretrainedPolicyError,
    is_policy_folder,
    load_folder,
    model_card,
    save_pretrained,
    training_summary,
    write_folder,
)

# the model classes a saved policy may name, and the module each is imported from when named
POLICY_CLASSES = {
    "ResNetTPolicy": "spread.models.policy",
    "HierarchicalPolicy": "spread.skills.policies",
}
DEFAULT_POLICY_CLASS = "ResNetTPolicy"  # a folder that names none: every stage folder of a flat policy


def policy_class(name: str | None) -> type:
    """The model class a saved policy's config names (None: ResNet-T); PretrainedPolicyError if unknown."""
    name = DEFAULT_POLICY_CLASS if name is None else name
    if name not in POLICY_CLASSES:
        raise PretrainedPolicyError(
            f"names the policy class {name!r}, which this spread does not know ({', '.join(POLICY_CLASSES)})"
        )
    return getattr(importlib.import_module(POLICY_CLASSES[name]), name)


@dataclass
class PretrainedPolicy:
    """A saved policy with what it needs to act: the per-task embeddings and the benchmark's tasks."""

    policy: torch.nn.Module  # a ResNetTPolicy or a HierarchicalPolicy (POLICY_CLASSES)
    benchmark: str
    tasks: list[TaskSpec]
    task_embeddings: torch.Tensor  # (len(tasks), text_dim), row i for tasks[i]
    text_encoder: str
    text_norm: str
    image_convention: str
    meta: dict[str, Any]  # config.json as read

    @classmethod
    def from_pretrained(
        cls, source: str | Path, device: str | torch.device = "cpu", revision: str | None = None
    ) -> PretrainedPolicy:
        """Load a policy folder, or a Hugging Face Hub id (``revision``: a branch, tag or commit)."""
        meta, policy = load_folder(source, policy_class, device, revision)
        tasks = [TaskSpec(t["index"], t["name"], t["language"]) for t in meta["tasks"]]
        embeddings = torch.tensor([t["embedding"] for t in meta["tasks"]], dtype=torch.float32)
        return cls(
            policy,
            meta["benchmark"],
            tasks,
            embeddings,
            meta["text_encoder"],
            meta["text_norm"],
            meta["image_convention"],
            meta,
        )

    def save_pretrained(self, folder: str | Path) -> Path:
        """Write this policy as a folder again (say, to upload it), config.json as it was read."""
        return write_folder(folder, self.policy, self.meta)

    @property
    def config(self):
        """The policy's config (``PolicyConfig``, or ``HierarchicalConfig``), sizes read alike."""
        return self.policy.config

    @property
    def image_size(self) -> int:
        return self.policy.config.image_size

    def embedding(self, task: int) -> torch.Tensor:
        """The ``task_emb`` (text_dim,) of the benchmark's task ``task`` (its index)."""
        for spec, row in zip(self.tasks, self.task_embeddings):
            if spec.index == task:
                return row
        known = ", ".join(str(t.index) for t in self.tasks)
        raise PretrainedPolicyError(
            f"{self.benchmark} has no task {task!r} in this policy; its tasks: {known}"
        )

    def runner(self, task: int, seed: int | None = None, device: str | torch.device | None = None):
        """A ``PolicyRunner`` for ``evaluate(runner, bench, task, ...)`` (batches of episodes)."""
        # evaluation imports h5py and multiprocessing: only a caller that acts pays for them
        from spread.evaluation.policy_runner import PolicyRunner

        device = device if device is not None else next(self.policy.parameters()).device
        return PolicyRunner(self.policy, self.embedding(task), self.config.seq_len, device, seed=seed)

    def actor(self, task: int, seed: int | None = None) -> PolicyActor:
        """``act(obs) -> (action_dim,)`` for one env's observations of task ``task``, step by step."""
        return PolicyActor(self.runner(task, seed))


class PolicyActor:
    """One env's policy: ``act(obs)`` keeps the episode's last ``seq_len`` steps; ``reset()`` starts
    the next episode (call it after ``env.reset``; its actions draw from the next per-episode stream)."""

    def __init__(self, runner):
        self.runner = runner
        self.episode, self.step = 0, 0

    def reset(self) -> None:
        self.episode, self.step = self.episode + 1, 0

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        batch: dict[str, Any] = {key: np.asarray(obs[key])[None] for key in self.runner.obs_keys}
        batch.update(episode=[self.episode], step=[self.step])
        self.step += 1
        return self.runner(batch)[0]


__all__ = [  # the folder's format too: what callers of a saved policy need, from one module
    "CARD_FILE",
    "CONFIG_FILE",
    "FORMAT",
    "POLICY_CLASSES",
    "WEIGHTS_FILE",
    "PolicyActor",
    "PretrainedPolicy",
    "PretrainedPolicyError",
    "is_policy_folder",
    "model_card",
    "policy_class",
    "save_pretrained",
    "training_summary",
    "write_folder",
]
