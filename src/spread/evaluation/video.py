"""Rollout videos (agentview frames from ``EvalResult.videos``) for reports."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

# films render the agentview camera at this size whatever the policy sees (32 px in `quick`)
VIDEO_SIZE = 128


def save_video(frames: np.ndarray, path: str | os.PathLike, fps: int = 20) -> Path:
    """Write (T, H, W, 3) uint8 frames as an mp4 (or gif, by the suffix) and return the path."""
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(
            f"frames must be a non-empty uint8 (T, H, W, 3) array; got {frames.dtype} {frames.shape}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1.0 / fps)
    else:
        # macro_block_size=1: keep small (e.g. 64x64) frames at their size instead of resizing
        imageio.mimsave(path, list(frames), fps=fps, macro_block_size=1)
    return path
