"""LIBERO's image augmentation, batched on the batch's own device.

LIBERO's ResNet-T (``bc_transformer_policy.yaml``: ``DataAugGroup((BatchWiseImgColorJitterAug,
TranslationAug))``) concatenates both cameras along the time axis into (N, 2L, 3, H, W), then
  1. colour jitter (``train.color_jitter``):
     "sample" (default, LIBERO's ``BatchWiseImgColorJitterAug``, "to combat BatchNorm"): for each
       sample independently, with probability 1 - epsilon (0.9), one draw of torchvision's
       ``ColorJitter(0.3, 0.3, 0.3, 0.3)`` -- brightness / contrast / saturation factors uniform in
       [0.7, 1.3], a hue shift uniform in [-0.3, 0.3] and a random order of the four adjustments --
       shared by both cameras and every time step of that sample; contrast blends with each image's
       own grey mean. Vectorised over the batch: per-sample factor tensors, and for each of the 4
       positions x 4 adjustments an index-select / index-copy of the samples that take it there
       (in pieces of ~4 MB on the CPU);
     "batch" (``ImgColorJitterAug``, the behaviour of earlier runs): with probability 0.95 ONE
       such draw for the whole batch;
     "off": none;
  2. random translation: replicate-pad ``translation // 2`` pixels per side and crop back at a
     random offset, one offset per sample shared by both cameras and every time step.
Written here in plain torch (no torchvision dependency); every draw comes from the Augmenter's
own ``torch.Generator``, whose state is checkpointed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch

from spread.data.dataset import CAMERA_KEYS


def _grayscale(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(-3)
    return (0.2989 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def _hue_sextant(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(hue in [0, 6), max, max - min) per pixel: the parts of HSV a hue rotation needs."""
    r, g, b = x.unbind(-3)
    maxc = x.amax(-3)
    delta = maxc - x.amin(-3)
    safe = delta.clamp_min(1e-12)
    hue = torch.where(
        maxc == r, (g - b) / safe, torch.where(maxc == g, (b - r) / safe + 2, (r - g) / safe + 4)
    )
    return hue.remainder_(6.0), maxc, delta


Factor = float | torch.Tensor  # a number, or one value per sample: shape (N,) for x (N, ..., 3, H, W)


def _per_sample(factor: Factor, x: torch.Tensor, ndim: int) -> Factor:
    """A number as is; a (N,) tensor as (N, 1, ..., 1) of ``ndim`` dims on ``x``'s device and dtype."""
    if isinstance(factor, torch.Tensor):
        return factor.to(device=x.device, dtype=x.dtype).view(-1, *(1,) * (ndim - 1))
    return factor


def adjust_brightness(x: torch.Tensor, factor: Factor) -> torch.Tensor:
    return (x * _per_sample(factor, x, x.ndim)).clamp(0, 1)


def adjust_contrast(x: torch.Tensor, factor: Factor) -> torch.Tensor:
    """Blend with each image's grey mean (over its (3, H, W), as torchvision)."""
    factor = _per_sample(factor, x, x.ndim)
    mean = _grayscale(x).mean(dim=(-3, -2, -1), keepdim=True)
    return (factor * x + (1 - factor) * mean).clamp(0, 1)


def adjust_saturation(x: torch.Tensor, factor: Factor) -> torch.Tensor:
    factor = _per_sample(factor, x, x.ndim)
    return (factor * x + (1 - factor) * _grayscale(x)).clamp(0, 1)


def adjust_hue(x: torch.Tensor, shift: Factor) -> torch.Tensor:
    """Rotate the hue by ``shift`` turns, keeping HSV saturation and value (torchvision's definition).

    Uses the closed form of HSV -> RGB, c_n = V - V S clamp(min(k_n, 4 - k_n), 0, 1) with
    k_n = (n + 6 H) mod 6 for n = 5, 3, 1, and V S = max - min, so no full HSV image is built.
    """
    hue, maxc, delta = _hue_sextant(x)
    hue = (hue + 6.0 * _per_sample(shift, x, x.ndim - 1)).remainder_(6.0)
    offsets = torch.tensor([5.0, 3.0, 1.0], dtype=x.dtype, device=x.device).view(3, 1, 1)
    k = (hue.unsqueeze(-3) + offsets).remainder_(6.0)
    weight = torch.minimum(k, 4.0 - k).clamp_(0.0, 1.0)
    return maxc.unsqueeze(-3) - delta.unsqueeze(-3) * weight


def color_jitter(
    x: torch.Tensor,
    generator: torch.Generator,
    strength: float = 0.3,
    hue: float = 0.3,
    epsilon: float = 0.05,
) -> torch.Tensor:
    """One random colour setting for the whole batch ``x`` (..., 3, H, W) in [0, 1] ("batch" mode)."""
    draws = torch.rand(6, generator=generator).tolist()
    if draws[0] <= epsilon:  # LIBERO skips the jitter with probability epsilon
        return x
    order = torch.randperm(4, generator=generator).tolist()
    brightness, contrast, saturation = (1 - strength + 2 * strength * d for d in draws[1:4])
    hue_shift = -hue + 2 * hue * draws[4]
    for op in order:
        if op == 0:
            x = adjust_brightness(x, brightness)
        elif op == 1:
            x = adjust_contrast(x, contrast)
        elif op == 2:
            x = adjust_saturation(x, saturation)
        else:
            x = adjust_hue(x, hue_shift)
    return x


CPU_PIECE_BYTES = 4 << 20  # apply_jitter's working set per piece on the CPU
ADJUSTMENTS = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)  # op ids 0..3


class JitterDraw(NamedTuple):
    """One ColorJitter draw per sample (all shapes lead with N, tensors on the CPU)."""

    apply: torch.Tensor  # (N,) bool: False = this sample is left as is (probability epsilon)
    factors: torch.Tensor  # (4, N): brightness, contrast, saturation factors, hue shift
    order: torch.Tensor  # (N, 4) long: the op ids (ADJUSTMENTS) in the order they are applied


def draw_jitter(
    n: int, generator: torch.Generator, strength: float = 0.3, hue: float = 0.3, epsilon: float = 0.1
) -> JitterDraw:
    """``n`` independent draws of torchvision's ``ColorJitter(strength, strength, strength, hue)``."""
    draws = torch.rand(5, n, generator=generator)
    order = torch.rand(n, 4, generator=generator).argsort(dim=1)  # a uniform random permutation each
    factors = torch.cat([1 - strength + 2 * strength * draws[1:4], -hue + 2 * hue * draws[4:]])
    return JitterDraw(draws[0] > epsilon, factors, order)


def apply_jitter(x: torch.Tensor, draw: JitterDraw) -> torch.Tensor:
    """Sample i of ``x`` (N, ..., 3, H, W) gets draw i's adjustments, in its own order.

    No loop over samples: for each position and adjustment, the samples that take that adjustment
    there are selected, adjusted with their own factors and written back. On the CPU they go in
    pieces of about ``CPU_PIECE_BYTES`` (2-3x faster than whole groups or one pass over the whole
    batch, measured at 64 and 128 px: the temporaries stay in cache and off fresh pages); on a GPU
    in whole groups (fewer kernel launches).
    """
    if not bool(draw.apply.any()):
        return x
    piece = x.shape[0]
    if x.device.type == "cpu":
        piece = max(1, CPU_PIECE_BYTES // max(1, x[0].numel() * x.element_size()))
    out = x.clone()
    for position in range(4):
        takes = draw.order[:, position]
        for op, adjust in enumerate(ADJUSTMENTS):
            chosen = torch.nonzero(draw.apply & (takes == op)).squeeze(1)
            for index in chosen.split(piece) if chosen.numel() else ():
                on_device = index.to(x.device)
                adjusted = adjust(out.index_select(0, on_device), draw.factors[op, index])
                out.index_copy_(0, on_device, adjusted)
    return out


def color_jitter_per_sample(
    x: torch.Tensor,
    generator: torch.Generator,
    strength: float = 0.3,
    hue: float = 0.3,
    epsilon: float = 0.1,
) -> torch.Tensor:
    """LIBERO's ``BatchWiseImgColorJitterAug`` on ``x`` (N, ..., 3, H, W) in [0, 1] ("sample" mode)."""
    return apply_jitter(x, draw_jitter(x.shape[0], generator, strength, hue, epsilon))


COLOR_JITTER_MODES = ("sample", "batch", "off")


def random_translate(x: torch.Tensor, translation: int, generator: torch.Generator) -> torch.Tensor:
    """Replicate-pad ``translation // 2`` px per side, crop back at one random offset per sample.

    ``x``: (N, C, H, W) where C stacks every camera and time step of a sample.
    """
    pad = translation // 2
    if pad == 0:
        return x
    n, _, height, width = x.shape
    padded = torch.nn.functional.pad(x, (pad,) * 4, mode="replicate")
    # robomimic's CropRandomizer (LIBERO's TranslationAug): offset floor(2 pad U) in {0, .., 2 pad - 1}
    offsets = torch.randint(0, 2 * pad, (2, n), generator=generator).to(x.device)
    rows = offsets[0][:, None] + torch.arange(height, device=x.device)[None]  # (N, H)
    cols = offsets[1][:, None] + torch.arange(width, device=x.device)[None]  # (N, W)
    batch_index = torch.arange(n, device=x.device)[:, None, None]
    cropped = padded[batch_index, :, rows[:, :, None], cols[:, None, :]]  # (N, H, W, C)
    return cropped.permute(0, 3, 1, 2)


class Augmenter:
    """LIBERO's train-time augmentation of a policy batch; seeded, its state checkpointable."""

    def __init__(self, seed: int, translation: int = 8, enabled: bool = True, color_jitter: str = "sample"):
        if color_jitter not in COLOR_JITTER_MODES:
            raise ValueError(f"color_jitter={color_jitter!r}; choose from {', '.join(COLOR_JITTER_MODES)}")
        self.translation, self.enabled, self.color_jitter = translation, enabled, color_jitter
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = dict(batch)
        if not self.enabled:
            return out
        cameras = [batch[key] for key in CAMERA_KEYS]  # each (N, L, 3, H, W) float in [0, 1]
        n, seq_len = cameras[0].shape[:2]
        stacked = torch.cat(cameras, dim=1)  # (N, 2L, 3, H, W), as LIBERO's DataAugGroup
        if self.color_jitter == "sample":
            stacked = color_jitter_per_sample(stacked, self.generator)
        elif self.color_jitter == "batch":
            stacked = color_jitter(stacked, self.generator)
        flat = stacked.reshape(n, -1, *stacked.shape[-2:])
        flat = random_translate(flat, self.translation, self.generator)
        stacked = flat.reshape(stacked.shape)
        for key, part in zip(CAMERA_KEYS, stacked.split(seq_len, dim=1)):
            out[key] = part
        return out

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
