"""Random states a checkpoint keeps, and the seeds and init states of every evaluation.

An evaluation's seed derives from the run's seed and where it happens (task, stage, epoch), never
from the training RNG, so anyone can replay an evaluation the trainer ran from the saved policies.
"""

from __future__ import annotations

import random

import numpy as np
import torch

from spread.training.config import RunConfig


def rng_state() -> dict:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def derived_seed(*parts: int) -> int:
    """A seed for one evaluation, independent of how the training RNG has been used."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def selection_eval_seed(run_seed: int, position: int, stage: int, epoch: int, phase: int = 0) -> int:
    """The seed of the model-selection evaluation of task ``position`` at ``epoch`` of ``stage``.

    ``phase`` 1 is PackNet's post-prune finetuning. With the saved policies, these seeds let anyone
    replay an evaluation the trainer ran (``experiments/probe_policy.py --reproduce``).
    """
    return derived_seed(run_seed, position, 1, stage, phase, epoch)


def matrix_eval_seed(run_seed: int, position: int, stage: int) -> int:
    """The seed of the success-matrix evaluation of task ``position`` after ``stage``."""
    return derived_seed(run_seed, position, 2, stage)


def eval_init_ids(cfg: RunConfig, bench, task: int, selection: bool) -> list[int]:
    """The init states an evaluation of benchmark task ``task`` starts from."""
    e = cfg.eval
    if selection and e.model_selection == "heldout":
        n_init = len(bench.init_states(task))
        return list(range(n_init - e.heldout_episodes, n_init))  # disjoint from the test ids
    return list(range(e.n_episodes))
