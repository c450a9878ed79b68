"""Per-step features of a demonstration, the input of skill discovery.

Pluggable like the text encoders (spread.models.text): ``get_step_features(name)``.

  ``pixels`` (default, offline): each camera average-pooled to a ``grid x grid`` colour image
            (4 x 4 x 3 = 48 numbers, in [0, 1]) and, with ``proprio``, the joint and gripper states.
            A deviation from LOTUS, which embeds both cameras with DINOv2 ViT-B/14: its weights come
            from a hub that is not reachable here, and the trained policy's own trunk is not a
            fixed feature (it changes with every task, so the library's old footprints would not
            be comparable with the new task's).
  ``dinov2`` (``pip install spread[hf]``): LOTUS's ``dinov2_repr.py``: the last layer's patch tokens of
            each camera at 448 and 224 px (ImageNet normalisation), each grid resized bilinearly
            (align_corners) to the larger grid and averaged; then LOTUS resizes that grid to 1 x 1
            by nearest neighbour, which keeps the top-left patch (``pooling="corner"``, the default,
            as its code runs); ``pooling="mean"`` averages every patch instead. Agentview and
            eye-in-hand are concatenated (2 x 768 for ViT-B); no proprioception, as LOTUS's
            ``dinov2_agentview_eye_in_hand`` modality.
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.228, 0.224, 0.225)  # LOTUS's color_normalize (0.228, not torchvision's 0.229)


class StepFeatures(Protocol):
    name: str

    def __call__(self, demo: dict[str, torch.Tensor]) -> np.ndarray:
        """``demo``: agentview_rgb / eye_in_hand_rgb uint8 (T, 3, H, W), joint_states, gripper_states
        (T, D); returns (T, F) float features."""


class PooledPixelFeatures:
    """Both cameras average-pooled to ``grid x grid``, plus (optionally) the proprioception."""

    name = "pixels"

    def __init__(self, grid: int = 4, proprio: bool = True):
        self.grid, self.proprio = grid, proprio

    def __call__(self, demo: dict[str, torch.Tensor]) -> np.ndarray:
        parts = []
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
            images = demo[key].float().div(255.0)
            parts.append(torch.nn.functional.adaptive_avg_pool2d(images, self.grid).flatten(1))
        if self.proprio:
            parts += [demo["joint_states"].float(), demo["gripper_states"].float()]
        return torch.cat(parts, dim=1).cpu().numpy()


class Dinov2Features:
    """DINOv2 patch features of both cameras through ``transformers.Dinov2Model``."""

    name = "dinov2"

    def __init__(
        self,
        model,
        sizes: tuple[int, ...] = (448, 224),
        pooling: Literal["corner", "mean"] = "corner",
        batch_size: int = 100,
    ):
        if pooling not in ("corner", "mean"):
            raise ValueError(f"unknown pooling {pooling!r}; choose from corner, mean")
        self.model = model.eval()
        self.sizes, self.pooling, self.batch_size = tuple(sizes), pooling, batch_size
        self.patch = int(model.config.patch_size)

    @classmethod
    def from_pretrained(cls, name: str = "facebook/dinov2-base", **kwargs) -> Dinov2Features:
        try:
            from transformers import Dinov2Model
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ImportError("DINOv2 features need transformers: pip install 'spread[hf]'") from exc
        return cls(Dinov2Model.from_pretrained(name), **kwargs)

    @torch.no_grad()
    def _grid(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, C, g, g): the sizes' patch grids averaged on the largest."""
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        largest = max(self.sizes) // self.patch
        grids = []
        for size in self.sizes:
            x = torch.nn.functional.interpolate(images, (size, size), mode="bilinear", align_corners=False)
            tokens = self.model(pixel_values=(x - mean) / std).last_hidden_state[:, 1:]  # no CLS
            side = size // self.patch
            grid = tokens.transpose(1, 2).reshape(len(images), -1, side, side)
            grids.append(
                torch.nn.functional.interpolate(grid, (largest, largest), mode="bilinear", align_corners=True)
            )
        return torch.stack(grids).mean(0)

    def _camera(self, frames: torch.Tensor) -> torch.Tensor:
        out = []
        for chunk in frames.split(self.batch_size):
            grid = self._grid(chunk.float().div(255.0))
            out.append(grid[:, :, 0, 0] if self.pooling == "corner" else grid.mean((2, 3)))
        return torch.cat(out)

    def __call__(self, demo: dict[str, torch.Tensor]) -> np.ndarray:
        cams = [self._camera(demo[key].cpu()) for key in ("agentview_rgb", "eye_in_hand_rgb")]
        return torch.cat(cams, dim=1).numpy().astype(np.float32)


STEP_FEATURES = ("pixels", "dinov2")


def get_step_features(name: str = "pixels") -> StepFeatures:
    if name == "pixels":
        return PooledPixelFeatures()
    if name == "dinov2":
        return Dinov2Features.from_pretrained()
    raise ValueError(f"unknown step features {name!r}; choose from {', '.join(STEP_FEATURES)}")


def demo_frames(dataset, demo: int) -> dict[str, torch.Tensor]:
    """One demonstration's frames of a ``SequenceDataset`` (uint8 images, float states, actions)."""
    start = sum(dataset.demo_lengths[:demo])
    rows = slice(start, start + dataset.demo_lengths[demo])
    return {key: value[rows] for key, value in dataset.frames.items()}
