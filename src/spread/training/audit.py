"""Gradient audit: how strongly each loss term pulls on the policy, and in which direction.

Every ``train.audit_every`` optimizer steps (and at the first step of every stage, where the
student still equals the teacher, so the distillation terms there are their floor), the gradient
of each loss term alone is taken with respect to the image trunks, the temporal transformer and
all parameters, and compared with the BC term's gradient (cosine). How often gradient clipping
fired is counted at every step. Means per epoch go into ``results.json["audit"]`` and TensorBoard;
``spread report`` draws them per run. This is what a researcher reads to choose a distillation
weight on a new benchmark (docs/training.md, "Distillation scale").
"""

from __future__ import annotations

import math

import torch
from torch import nn

# parameter groups by the policy's module names (spread.models.policy.ResNetTPolicy)
GROUP_PREFIXES = {"trunk": ("image_encoders.",), "transformer": ("layers.",)}
GROUPS = ("trunk", "transformer", "all")
TOTAL = "total"  # the sum of the terms, what the optimizer steps on


def parameter_groups(policy: nn.Module) -> dict[str, list[int]]:
    """Indices into ``[p for p in policy.parameters() if p.requires_grad]`` per audit group."""
    named = [(name, p) for name, p in policy.named_parameters() if p.requires_grad]
    groups = {
        g: [i for i, (name, _) in enumerate(named) if name.startswith(ps)] for g, ps in GROUP_PREFIXES.items()
    }
    groups["all"] = list(range(len(named)))
    return groups


class GradientAudit:
    """Accumulates per-term gradient statistics over an epoch; ``epoch_summary()`` reads them out.

    Statistics stay on the device until the summary (no host synchronisation per step).
    """

    def __init__(self, policy: nn.Module, every: int):
        self.every = every
        self.params = [p for p in policy.parameters() if p.requires_grad]
        self.groups = parameter_groups(policy)
        self._reset()

    def _reset(self) -> None:
        self._sums: dict[str, dict[str, torch.Tensor]] = {}
        self._audited = 0
        self._steps = 0
        self._clipped: torch.Tensor | float = 0.0
        self._grad_norm: torch.Tensor | float = 0.0
        self.stage_start: dict[str, dict[str, float]] | None = None

    @property
    def enabled(self) -> bool:
        return self.every > 0

    def due(self, step: int, first_of_stage: bool) -> bool:
        return self.enabled and (first_of_stage or step % self.every == 0)

    def measure(self, terms: dict[str, torch.Tensor], first_of_stage: bool = False) -> None:
        """Gradients of each term alone; call before ``backward()`` of their sum (keeps the graph)."""
        flats = {}
        for name, value in terms.items():
            if not value.requires_grad:  # a constant term pulls on nothing
                flats[name] = [torch.zeros_like(p) for p in self.params]
                continue
            grads = torch.autograd.grad(value, self.params, retain_graph=True, allow_unused=True)
            flats[name] = [
                torch.zeros_like(p) if g is None else g.detach() for p, g in zip(self.params, grads)
            ]
        flats[TOTAL] = [sum(parts) for parts in zip(*flats.values())]
        stats = {name: self._term_stats(value, flats[name], flats.get("bc")) for name, value in
                 [*terms.items(), (TOTAL, sum(terms.values()))]}  # fmt: skip
        for name, values in stats.items():
            sums = self._sums.setdefault(name, {})
            for key, value in values.items():
                sums[key] = sums.get(key, 0.0) + value
        self._audited += 1
        if first_of_stage:
            self.stage_start = {n: {k: _finite(float(v)) for k, v in s.items()} for n, s in stats.items()}

    def _term_stats(self, value, grads: list[torch.Tensor], bc: list[torch.Tensor] | None) -> dict:
        out = {"value": value.detach().float()}
        for group, indices in self.groups.items():
            vector = _flatten(grads, indices)
            norm = out[f"{group}_norm"] = vector.norm()
            if bc is not None:
                reference = _flatten(bc, indices)
                denominator = norm * reference.norm()
                cosine = ((vector @ reference) / denominator.clamp_min(1e-30)).clamp(-1.0, 1.0)
                # undefined (NaN, then None in results.json) where either gradient is zero
                out[f"{group}_cos_bc"] = torch.where(denominator > 0, cosine, torch.nan)
        return out

    def clipping(self, total_norm: torch.Tensor, clip: float) -> None:
        """Count one optimizer step and whether ``clip_grad_norm_`` scaled it down."""
        self._steps += 1
        self._grad_norm = self._grad_norm + total_norm.detach().float()
        self._clipped = self._clipped + (total_norm.detach() > clip).float()

    def epoch_summary(self) -> dict | None:
        """Means over the epoch's audited steps, or None when the audit is off; then resets."""
        if not self.enabled:
            return None
        steps = max(self._steps, 1)
        summary = {
            "steps": self._steps,
            "audited_steps": self._audited,
            "clip_fraction": _finite(float(self._clipped) / steps),
            "grad_norm": _finite(float(self._grad_norm) / steps),
            "terms": {
                name: {k: _finite(float(v) / self._audited) for k, v in sums.items()}
                for name, sums in self._sums.items()
            },
        }
        if self.stage_start is not None:
            summary["stage_start"] = self.stage_start
        self._reset()
        return summary


def _flatten(grads: list[torch.Tensor], indices: list[int]) -> torch.Tensor:
    if not indices:
        return torch.zeros(1, device=grads[0].device if grads else None)
    return torch.cat([grads[i].reshape(-1).float() for i in indices])


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None
