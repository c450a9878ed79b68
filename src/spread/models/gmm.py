"""Gaussian-mixture action head (robomimic / LIBERO ``GMMHead``) and seeded sampling from it.

An MLP on the action token gives, per mode, a tanh-squashed mean, a softplus scale plus a floor,
and a mixture logit; the distribution is
``MixtureSameFamily(Categorical(logits), Independent(Normal(mean, scale), 1))`` and the behaviour
cloning loss is ``-log_prob(action)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import distributions as D
from torch import nn

# one stream for the whole batch, or one per row of a (N,) batch (see sample_gmm)
Generators = torch.Generator | Sequence[torch.Generator] | None

# robomimic's "low-noise evaluation" replaces every learned scale by this constant.
LOW_NOISE_STD = 1e-4


def mlp(sizes: list[int], activate_last: bool = False) -> nn.Sequential:
    """Linear layers between consecutive ``sizes`` with ReLU between them (and after the last if asked)."""
    layers: list[nn.Module] = []
    for index, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(fan_in, fan_out))
        if activate_last or index < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def libero_trunk(input_dim: int, hidden_dim: int, num_layers: int) -> nn.Sequential:
    """LIBERO's ``GMMHead`` trunk: ``num_layers`` Linear + ReLU pairs, then one more Linear (no ReLU).

    ``num_layers=2`` is therefore three linear layers (in -> H, H -> H, H -> H), as
    ``libero/lifelong/models/policy_head.py`` builds it from ``sizes = [in] + [H] * num_layers``.
    """
    return mlp([input_dim] + [hidden_dim] * (num_layers + 1))


class GMMHead(nn.Module):
    """``(..., input_dim)`` -> mixture over ``action_dim`` actions with batch shape ``...``."""

    def __init__(
        self,
        input_dim: int,
        action_dim: int,
        num_modes: int = 5,
        hidden_dim: int = 1024,
        num_layers: int = 2,
        min_std: float = 1e-4,
    ):
        super().__init__()
        self.num_modes = num_modes
        self.action_dim = action_dim
        self.min_std = min_std
        self.shared = libero_trunk(input_dim, hidden_dim, num_layers) if num_layers > 0 else nn.Identity()
        features = hidden_dim if num_layers > 0 else input_dim
        self.mean_layer = nn.Linear(features, num_modes * action_dim)
        self.scale_layer = nn.Linear(features, num_modes * action_dim)
        self.logits_layer = nn.Linear(features, num_modes)

    def forward(self, x: torch.Tensor, low_noise: bool = False) -> D.MixtureSameFamily:
        shared = self.shared(x)
        mode_shape = (*x.shape[:-1], self.num_modes, self.action_dim)
        means = torch.tanh(self.mean_layer(shared)).view(mode_shape)
        if low_noise:
            scales = torch.full_like(means, LOW_NOISE_STD)
        else:
            scales = F.softplus(self.scale_layer(shared)).view(mode_shape) + self.min_std
        return gmm(means, scales, self.logits_layer(shared))


def gmm(means: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor) -> D.MixtureSameFamily:
    """The head's distribution from its (..., K, A) means and scales and (..., K) mode logits."""
    # Parameters are valid by construction (scale >= min_std), so skip torch's per-call checks.
    components = D.Independent(D.Normal(loc=means, scale=scales, validate_args=False), 1)
    return D.MixtureSameFamily(
        D.Categorical(logits=logits, validate_args=False), components, validate_args=False
    )


def slice_gmm(dist: D.MixtureSameFamily, index) -> D.MixtureSameFamily:
    """``dist`` restricted to ``index`` of its first batch dimension (gradients flow through)."""
    normal = dist.component_distribution.base_dist
    return gmm(normal.loc[index], normal.scale[index], dist.mixture_distribution.logits[index])


def sample_gmm(dist: D.MixtureSameFamily, generator: Generators = None) -> torch.Tensor:
    """One sample per batch element, like ``dist.sample()`` but reproducible through ``generator``.

    ``torch.distributions`` cannot take a generator; evaluation wants the same rollouts for the
    same seed whatever else drew random numbers meanwhile. A sequence of generators, one per row
    of a ``(N,)`` batch, draws each row from its own stream, so a row's sample does not depend on
    which other rows share the batch (an evaluation episode's actions then do not depend on how
    many episodes run side by side).
    """
    probs = dist.mixture_distribution.probs  # (..., K)
    normal = dist.component_distribution.base_dist
    if generator is None or isinstance(generator, torch.Generator):
        return _draw(probs, normal.loc, normal.scale, generator)
    generators = list(generator)
    if probs.ndim != 2 or len(generators) != probs.shape[0]:
        raise ValueError(
            f"one generator per row needs a (N,) batch of N = {len(generators)}; "
            f"the mixture's batch shape is {tuple(probs.shape[:-1])}"
        )
    rows = [
        _draw(probs[i : i + 1], normal.loc[i : i + 1], normal.scale[i : i + 1], g)
        for i, g in enumerate(generators)
    ]
    return torch.cat(rows)


def _draw(
    probs: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, generator: torch.Generator | None
) -> torch.Tensor:
    """A mode per batch element from ``probs`` (..., K), then a Gaussian draw of that mode."""
    batch_shape = probs.shape[:-1]
    # A generator only draws on its own device (a CPU generator can drive a CUDA policy).
    draw_device = generator.device if generator is not None else probs.device
    flat_probs = probs.reshape(-1, probs.shape[-1]).to(draw_device)
    modes = torch.multinomial(flat_probs, 1, generator=generator).view(batch_shape).to(probs.device)
    index = modes[..., None, None].expand(*batch_shape, 1, loc.shape[-1])
    loc = loc.gather(-2, index).squeeze(-2)
    scale = scale.gather(-2, index).squeeze(-2)
    noise = torch.randn(loc.shape, generator=generator, device=draw_device, dtype=loc.dtype)
    return loc + scale * noise.to(loc.device)
