"""Methods as compositions of small parts over the one training loop.

A ``Part`` implements any of a handful of hooks (each a no-op by default):

  ``start_task(ctx)``                 before the first update of a stage
  ``extend_batch(batch, ctx)``        change the uint8 batch (replay concatenates old windows)
  ``loss_terms(batch, out, ctx)``     extra named, already weighted loss terms {name: tensor}
  ``after_backward(ctx)``             edit gradients (PackNet freezes other tasks' weights)
  ``after_step(ctx)``                 edit parameters (PackNet restores frozen weights)
  ``end_task(ctx)``                   after the stage's best checkpoint is reloaded (teacher
                                      snapshot, Fisher update, prune, memory update)
  ``post_task_epochs(ctx)``           epochs of a second phase the loop then trains, with a fresh
                                      optimizer and its own model selection (PackNet: finetune
                                      the weights left after pruning); 0 = none
  ``acting_policy(policy, ctx)``      the model the method acts with, the same for every task:
                                      the trainer's ``policy``, or one a part trains in its place
                                      (BUDS' and LOTUS's hierarchical policy); what evaluation
                                      starts from and what the trainer saves after each stage
                                      (``policies/stage_<k>``) and as ``RUN/policy``
  ``eval_policy(policy, stage, ctx)`` the policy that serves a task learned in ``stage``, made from
                                      the acting one (PackNet: its weight mask for that task)
  ``state_dict()`` / ``load_state_dict(state, ctx)``   what a resumed run needs

A ``Method`` is a name plus a list of parts; the loop adds the behaviour-cloning term ``bc``.
Registering a method is one function, naming the settings groups (spread/algos/settings.py) its
builder reads; see ``spread/algos/er.py`` for a complete example.

This package imports nothing from ``spread.training``: the trainer depends on the methods, and
its config builds the ``algo`` section from the settings groups declared here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import torch

from spread.algos.settings import SETTINGS_GROUPS


class AlgoSettings(Protocol):
    """What a builder receives: the run's flat ``algo`` section, ``name`` plus every field of the
    settings groups its method registered (``cfg.rank``, ``cfg.n_memories``, ...)."""

    name: str

    def __getattr__(self, key: str) -> Any: ...


@dataclass
class TrainContext:
    """What the loop shares with the parts (a part never sees the benchmark itself)."""

    policy: torch.nn.Module
    algo: AlgoSettings
    device: torch.device
    seed: int = 0
    stage: int = 0  # index of the current stage (a task, or a jointly learned group)
    task_datasets: list = field(default_factory=list)  # per stage so far: its tasks' SequenceDatasets
    step: int = 0
    # set by replay each step: where the replayed windows begin in the step's batch (None: no replay)
    replay_start: int | None = None
    # set by the trainer: one pass of (augmented, policy-ready) batches of the current stage
    stage_batches: Callable[[], Any] | None = None
    # set by the trainer: wraps an iterable in the run's progress bar (desc), or returns it as is
    progress: Callable[[Any, str], Any] = lambda iterable, desc: iterable


class Part:
    """A piece of a method; override only the hooks it needs."""

    # True when the part changes nothing while the first stage trains (no loss term, no batch or
    # gradient edit, no state), so that stage is plain behaviour cloning and may be shared
    # between methods (spread/training/first_stage.py); a part that does not say so is not shared
    plain_first_stage: ClassVar[bool] = False
    # False when the part trains a model of its own in place of the trainer's policy (BUDS' and
    # LOTUS's hierarchy): the step then takes no behaviour-cloning term on that policy, and model
    # selection keeps the part's ``selected_state`` with the policy's weights
    trains_policy: ClassVar[bool] = True

    def selected_state(self, ctx: TrainContext) -> dict[str, torch.Tensor]:
        """The tensors model selection keeps and restores together with the policy's weights."""
        return {}

    def load_selected_state(self, state: dict[str, torch.Tensor], ctx: TrainContext) -> None:
        pass

    def start_task(self, ctx: TrainContext) -> None:
        pass

    def extend_batch(self, batch: dict, ctx: TrainContext) -> dict:
        return batch

    def after_train_mode(self, ctx: TrainContext) -> None:
        """The loop just put the policy in train mode (every epoch and before LIBERO's epoch-0 pass)."""

    def loss_terms(self, batch: dict, output, ctx: TrainContext) -> dict[str, torch.Tensor]:
        return {}

    def after_backward(self, ctx: TrainContext) -> None:
        pass

    def after_step(self, ctx: TrainContext) -> None:
        pass

    def end_task(self, ctx: TrainContext) -> None:
        pass

    def post_task_epochs(self, ctx: TrainContext) -> int:
        return 0

    def acting_policy(self, policy: torch.nn.Module, ctx: TrainContext) -> torch.nn.Module:
        """The model the method acts with given the trainer's ``policy`` (a saved policy folder's)."""
        return policy

    def eval_policy(self, policy: torch.nn.Module, stage: int, ctx: TrainContext) -> torch.nn.Module:
        return policy

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        pass


@dataclass
class Method:
    name: str
    parts: list[Part]
    joint_all_tasks: bool = False  # multitask: one stage over every task of the stream

    @property
    def adapts_policy_per_task(self) -> bool:
        """Whether a part changes the policy per task at evaluation (PackNet's weight masks).

        Then the policy saved after a stage (``acting_policy``) is not what each task was evaluated
        with, and tools that evaluate saved policies (`spread eval`, report videos,
        ``experiments/probe_policy.py``) refuse it.
        """
        return any(type(p).eval_policy is not Part.eval_policy for p in self.parts)

    @property
    def acts_with_trainer_policy(self) -> bool:
        """Whether the trainer's ResNet-T is the model that acts (not BUDS' or LOTUS's skills and
        meta-controller, ``Part.acting_policy``): only then do its tokens' drift describe the method."""
        return all(type(p).acting_policy is Part.acting_policy for p in self.parts)

    @property
    def shares_first_stage(self) -> bool:
        """Whether the first stage is plain behaviour cloning, the same for every such method."""
        return not self.joint_all_tasks and all(p.plain_first_stage for p in self.parts)

    @property
    def trains_policy(self) -> bool:
        """Whether the trainer's policy is what the method trains (its behaviour-cloning term)."""
        return all(p.trains_policy for p in self.parts)

    def selected_state(self, ctx: TrainContext) -> dict[str, torch.Tensor]:
        return {f"{i}.{k}": v for i, p in enumerate(self.parts) for k, v in p.selected_state(ctx).items()}

    def load_selected_state(self, state: dict[str, torch.Tensor], ctx: TrainContext) -> None:
        for i, part in enumerate(self.parts):
            own = {k.split(".", 1)[1]: v for k, v in state.items() if k.split(".", 1)[0] == str(i)}
            if own:
                part.load_selected_state(own, ctx)

    def start_task(self, ctx: TrainContext) -> None:
        for part in self.parts:
            part.start_task(ctx)

    def extend_batch(self, batch: dict, ctx: TrainContext) -> dict:
        for part in self.parts:
            batch = part.extend_batch(batch, ctx)
        return batch

    def after_train_mode(self, ctx: TrainContext) -> None:
        for part in self.parts:
            part.after_train_mode(ctx)

    def loss_terms(self, batch: dict, output, ctx: TrainContext) -> dict[str, torch.Tensor]:
        terms: dict[str, torch.Tensor] = {}
        for part in self.parts:
            for name, value in part.loss_terms(batch, output, ctx).items():
                terms[name] = terms[name] + value if name in terms else value
        return terms

    def after_backward(self, ctx: TrainContext) -> None:
        for part in self.parts:
            part.after_backward(ctx)

    def after_step(self, ctx: TrainContext) -> None:
        for part in self.parts:
            part.after_step(ctx)

    def end_task(self, ctx: TrainContext) -> None:
        for part in self.parts:
            part.end_task(ctx)

    def post_task_epochs(self, ctx: TrainContext) -> int:
        return sum(part.post_task_epochs(ctx) for part in self.parts)

    def acting_policy(self, policy: torch.nn.Module, ctx: TrainContext) -> torch.nn.Module:
        for part in self.parts:
            policy = part.acting_policy(policy, ctx)
        return policy

    def eval_policy(self, policy: torch.nn.Module, stage: int, ctx: TrainContext) -> torch.nn.Module:
        for part in self.parts:
            policy = part.eval_policy(policy, stage, ctx)
        return policy

    def state_dict(self) -> dict:
        return {f"{i}:{type(p).__name__}": p.state_dict() for i, p in enumerate(self.parts)}

    def load_state_dict(self, state: dict, ctx: TrainContext) -> None:
        expected = [f"{i}:{type(p).__name__}" for i, p in enumerate(self.parts)]
        if sorted(state) != sorted(expected):
            raise ValueError(f"algorithm state has parts {sorted(state)}, method {self.name} has {expected}")
        for key, part in zip(expected, self.parts):
            part.load_state_dict(state[key], ctx)


Builder = Callable[[AlgoSettings], Method]
_REGISTRY: dict[str, Builder] = {}
_SETTINGS: dict[str, tuple[type, ...]] = {}


def register(name: str, settings: tuple[type, ...] = ()) -> Callable[[Builder], Builder]:
    """Decorator: ``@register("er", settings=(ReplaySettings,)) def build(cfg) -> Method``.

    ``settings`` are the groups of spread/algos/settings.py whose ``algo.*`` keys the builder reads;
    it is given only those (reading another key is an error), and they are what `spread report`
    compares between two runs of the method and what `spread train --help` lists for it.
    """
    unknown = [group for group in settings if group not in SETTINGS_GROUPS]
    if unknown:
        raise ValueError(
            f"method {name!r}: {', '.join(g.__name__ for g in unknown)} is not a settings group of "
            "spread.algos.settings.SETTINGS_GROUPS (the config's algo section is built from that list)"
        )

    def wrap(builder: Builder) -> Builder:
        if name in _REGISTRY:
            raise ValueError(f"method {name!r} is already registered")
        _REGISTRY[name] = builder
        _SETTINGS[name] = tuple(settings)
        return builder

    return wrap


def method_names() -> tuple[str, ...]:
    _import_builtin_methods()
    return tuple(_REGISTRY)


def _known(name: str) -> str:
    _import_builtin_methods()
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(_REGISTRY)}")
    return name


def method_settings(name: str) -> tuple[type, ...]:
    """The settings groups method ``name`` registered, in its order; ValueError for an unknown method."""
    return _SETTINGS[_known(name)]


def method_keys(name: str) -> frozenset[str]:
    """The ``algo.*`` leaf names method ``name`` reads, plus ``"name"``."""
    groups = method_settings(name)
    return frozenset({"name", *(f.name for group in groups for f in dataclasses.fields(group))})


class _RegisteredKeys:
    """The flat ``algo`` section as a builder sees it: only the keys its method registered."""

    __slots__ = ("_cfg", "_keys")

    def __init__(self, cfg: AlgoSettings, keys: frozenset[str]):
        self._cfg, self._keys = cfg, keys

    def __getattr__(self, key: str) -> Any:
        if key in self._keys:
            return getattr(self._cfg, key)
        raise AttributeError(
            f"method {self._cfg.name!r} reads algo.{key}, which none of its registered settings groups "
            f"declares; add that group to its register(..., settings=...)"
        )


def build_method(cfg: AlgoSettings) -> Method:
    """The method ``cfg.name``, built from the flat ``algo`` section ``cfg``."""
    name = _known(cfg.name)
    return _REGISTRY[name](_RegisteredKeys(cfg, method_keys(name)))


# modules of this package that hold building blocks, not methods
_NOT_METHODS = frozenset({"base", "parts", "settings", "skill_hierarchy"})  # the library a method is made of


def _import_builtin_methods() -> None:
    """Import every module of ``spread.algos``: a new method is one file there, nothing else to edit."""
    import importlib
    import pkgutil

    import spread.algos

    for info in pkgutil.iter_modules(spread.algos.__path__):
        if info.name not in _NOT_METHODS and not info.name.startswith("_"):
            importlib.import_module(f"spread.algos.{info.name}")
