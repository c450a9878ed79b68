"""Adapter from ``evaluate``'s observation batches to a policy's ``act(batch)``.

Keeps the last ``seq_len`` steps of every running episode, turns them into the batch of
docs/architecture.md (images uint8 HWC -> float CHW in [0, 1], shape (N, L, ...)) and calls the
policy under ``torch.no_grad`` in eval mode.

Early in an episode fewer than L steps exist and the window is simply shorter, as in LIBERO's
evaluation (its ``latent_queue`` grows up to ``max_seq_len``): training windows always start at a
real first frame (padding is at their end), so a front-padded window would put the frames at time
positions the policy never saw. Episodes whose windows differ in length are sent in one call per
length. A policy with ``encode_tokens``/``act_from_tokens`` (``ResNetTPolicy``) has each new frame
encoded once and its tokens queued, as LIBERO does; any other policy gets observation windows
through ``act``.

With ``seed``, each episode draws its actions from its own generator, seeded from ``seed`` and
the episode's init state (``episode_seed(..., POLICY_STREAM)``) and passed to the policy as
``generator=[one per row]``: a stochastic policy then takes the same actions in an episode
whether it runs alone (``n_workers=0``) or beside 19 others, and in any order. Without ``seed``
the policy draws from torch's global stream, which batching interleaves across episodes.

A policy that keeps state through an episode (BUDS' and LOTUS's ``HierarchicalPolicy``: the skill
its meta-controller chose) says so by an ``act`` that takes ``episodes``: it is given one key per
row, new for every episode the runner starts, and its ``reset()`` is called with the runner's. The
trainer's evaluations and `spread eval` both drive a policy this way, so they act alike.
"""

from __future__ import annotations

import contextlib
import inspect
from collections import deque
from collections.abc import Sequence

import numpy as np
import torch

from spread.benchmarks.base import ACTION_DIM, OBS_KEYS
from spread.data.hdf5 import is_image_key
from spread.evaluation.rollout import POLICY_STREAM, episode_seed


@contextlib.contextmanager
def _eval_calls(policy):
    """Eval mode for a policy without ``eval_mode()`` (``ResNetTPolicy``'s, which restores each
    module's own mode): its ``eval()``, then ``train()`` if it was training."""
    was_training = getattr(policy, "training", False)
    if hasattr(policy, "eval"):
        policy.eval()
    try:
        yield policy
    finally:
        if was_training:
            policy.train()


class PolicyRunner:
    """``runner(obs_batch) -> (n, 7)`` actions; a ``policy_fn`` for ``evaluate``."""

    def __init__(
        self,
        policy,
        text_embedding,
        seq_len: int = 10,
        device: str | torch.device = "cpu",
        obs_keys: Sequence[str] = OBS_KEYS,
        seed: int | None = None,
    ):
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1; got {seq_len}")
        embedding = torch.as_tensor(text_embedding, dtype=torch.float32)
        if embedding.ndim == 2 and embedding.shape[0] == 1:
            embedding = embedding[0]
        if embedding.ndim != 1:
            raise ValueError(
                f"text_embedding must be one vector (E,) or (1, E); got {tuple(embedding.shape)}"
            )
        self.policy = policy
        self.device = torch.device(device)
        self.text_embedding = embedding.to(self.device)
        self.seq_len = seq_len
        self.obs_keys = tuple(obs_keys)
        self._histories: dict[int, deque] = {}
        self._generators: dict[int, torch.Generator] = {}
        self._episode_keys: dict[int, object] = {}
        # queue per-step tokens instead of re-encoding every frame of every window
        self.caches_tokens = hasattr(policy, "encode_tokens") and hasattr(policy, "act_from_tokens")
        self.tracks_episodes = (
            not self.caches_tokens
            and hasattr(policy, "act")
            and "episodes" in inspect.signature(policy.act).parameters
        )
        self.seed = seed
        if seed is not None:
            act = policy.act_from_tokens if self.caches_tokens else policy.act
            if "generator" not in inspect.signature(act).parameters:
                raise TypeError(
                    f"{type(policy).__name__}.{act.__name__} takes no `generator`, so per-episode "
                    "action streams (seed=...) cannot reach it; give it one or pass seed=None"
                )

    def reset(self) -> None:
        """Forget all episodes (``evaluate`` calls this before its first step)."""
        self._histories.clear()
        self._generators.clear()
        self._episode_keys.clear()
        if self.tracks_episodes:
            self.policy.reset()

    def __call__(self, obs_batch: dict) -> np.ndarray:
        missing = [key for key in self.obs_keys if key not in obs_batch]
        if missing:
            raise KeyError(f"observation batch lacks {missing}; it has {sorted(obs_batch)}")
        n = len(obs_batch[self.obs_keys[0]])
        episodes = [int(e) for e in obs_batch.get("episode", range(n))]
        init_states = [int(i) for i in obs_batch.get("init_state", episodes)]
        steps = obs_batch.get("step")
        with self.policy.eval_mode() if hasattr(self.policy, "eval_mode") else _eval_calls(self.policy):
            with torch.no_grad():
                if self.caches_tokens:
                    frames = self.make_batch([[row] for row in self._rows(obs_batch, n)])
                    step_tokens = self.policy.encode_tokens(frames)
                    entries = [{name: t[row] for name, t in step_tokens.items()} for row in range(n)]
                else:
                    entries = self._rows(obs_batch, n)
                for row, episode in enumerate(episodes):
                    if episode not in self._histories or (steps is not None and int(steps[row]) == 0):
                        self._histories[episode] = deque(maxlen=self.seq_len)
                        self._episode_keys[episode] = object()  # another episode's state never carries over
                        if self.seed is not None:
                            stream = episode_seed(self.seed, init_states[row], POLICY_STREAM)
                            self._generators[episode] = torch.Generator().manual_seed(stream)
                    self._histories[episode].append(entries[row])
                # episodes absent from this batch have ended (evaluate sends every running episode)
                for episode in set(self._histories) - set(episodes):
                    del self._histories[episode]
                    self._generators.pop(episode, None)
                    self._episode_keys.pop(episode, None)
                actions = torch.empty(n, ACTION_DIM)
                by_length: dict[int, list[int]] = {}
                for row, episode in enumerate(episodes):
                    by_length.setdefault(len(self._histories[episode]), []).append(row)
                for rows in by_length.values():
                    windows = [self._histories[episodes[row]] for row in rows]
                    draws = {}
                    if self.seed is not None:
                        draws["generator"] = [self._generators[episodes[row]] for row in rows]
                    if self.tracks_episodes:
                        draws["episodes"] = [self._episode_keys[episodes[row]] for row in rows]
                    if self.caches_tokens:
                        tokens = {
                            name: torch.stack([torch.cat([step[name] for step in w]) for w in windows])
                            for name in windows[0][0]
                        }
                        out = self.policy.act_from_tokens(tokens, **draws)
                    else:
                        out = self.policy.act(self.make_batch(windows), **draws)
                    out = torch.as_tensor(out).detach().float().cpu()
                    expected = (len(rows), ACTION_DIM)
                    if out.shape != expected:
                        raise ValueError(f"policy.act returned shape {tuple(out.shape)}; expected {expected}")
                    actions[rows] = out
        return actions.numpy()

    def _rows(self, obs_batch: dict, n: int) -> list[dict]:
        return [{key: obs_batch[key][row] for key in self.obs_keys} for row in range(n)]

    def make_batch(self, histories: Sequence[Sequence[dict]]) -> dict[str, torch.Tensor]:
        """Equal-length observation windows -> the policy's batch of tensors."""
        batch: dict[str, torch.Tensor] = {}
        for key in self.obs_keys:
            windows = []
            for history in histories:
                frames = list(history)
                windows.append(np.stack([np.asarray(frame[key]) for frame in frames]))
            array = torch.from_numpy(np.stack(windows))
            if is_image_key(key):
                if array.dtype != torch.uint8 or array.ndim != 5 or array.shape[-1] != 3:
                    raise ValueError(
                        f"{key} must be uint8 (H, W, 3) images; got {array.dtype} {tuple(array.shape[2:])}"
                    )
                # (N, L, H, W, 3) uint8 -> (N, L, 3, H, W) float in [0, 1]
                array = array.to(self.device).permute(0, 1, 4, 2, 3).float().div_(255.0)
            else:
                # the policy's forward does not read values (a GPU sync); the env's are checked here
                if not torch.isfinite(array).all():
                    raise ValueError(f"observation {key!r} holds NaN or infinite values")
                array = array.to(self.device, torch.float32)
            batch[key] = array
        batch["task_emb"] = self.text_embedding.expand(len(histories), -1)
        return batch


def evaluate_seeded(
    policy_fn, bench, task_index: int, init_ids, seed: int, cuda_devices: Sequence[int] = (), **kwargs
):
    """``evaluate`` with torch's global seed set to ``seed``, the caller's RNG state restored after.

    The trainer evaluates this way, so an evaluation never perturbs its training stream, and a
    replay with the same seed (``spread eval``, ``report`` videos, ``probe_policy``) repeats it.
    ``cuda_devices``: the CUDA devices whose RNG state to restore as well.
    """
    from spread.evaluation.rollout import evaluate

    with torch.random.fork_rng(devices=list(cuda_devices)):
        torch.manual_seed(seed)
        return evaluate(policy_fn, bench, task_index, init_ids, seed=seed, **kwargs)
