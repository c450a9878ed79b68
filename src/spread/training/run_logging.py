"""A run's log (TensorBoard by default, wandb on request) on one step axis, and its progress bars.

Every entry is logged at the run's *global step*: the optimizer steps taken since the run began
(``TrainContext.step``, which checkpoints and first-stage snapshots keep), so the stages follow one
another on one axis. ``progress/stage`` marks the step where each stage starts. Nothing is opened
before the first entry; a resumed run first says where it resumes (``resume``) and what the
interrupted process logged after that checkpoint is hidden (TensorBoard's ``purge_step``), since
it is logged again. The tags: docs/training.md, "Logs".
"""

from __future__ import annotations

import io
import uuid
from pathlib import Path

import numpy as np

from spread.training.config import ConfigError, RunConfig

WANDB_ID_FILE = Path("wandb") / "spread_run_id"  # one wandb run across a run's resumes


class RunLogger:
    """TensorBoard (default) and wandb (when asked) entries; tqdm progress bars."""

    def __init__(self, cfg: RunConfig, out: Path):
        self.cfg, self.out = cfg, Path(out)
        self.tb = None
        self.wandb = None  # the wandb run
        self._wandb_module = None
        self._opened = False
        self._purge_step: int | None = None
        self.first_new_step = 0  # steps below it an earlier attempt of this run logged and kept
        if cfg.log.wandb:
            try:
                import wandb
            except ImportError:
                raise ConfigError(
                    "log.wandb=true needs the wandb package: pip install 'spread-lil[wandb]'"
                ) from None
            self._wandb_module = wandb

    @property
    def enabled(self) -> bool:
        """Whether anything is logged (callers skip work, e.g. drawing a figure, when not)."""
        return self.cfg.log.tensorboard or self.cfg.log.wandb

    def resume(self, step: int | None) -> None:
        """Before the first entry: the global step of the checkpoint the run resumes from, or None
        for a run that starts afresh (then anything an earlier, crashed attempt logged is hidden)."""
        self._purge_step = self.first_new_step = 0 if step is None else step + 1

    def _open(self) -> None:
        if self._opened:
            return
        self._opened = True
        if self.cfg.log.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(self.out / "tb"), purge_step=self._purge_step)
        if self._wandb_module is not None:
            id_file = self.out / WANDB_ID_FILE
            if id_file.is_file():
                run_id = id_file.read_text().strip()
            else:
                run_id = uuid.uuid4().hex[:16]
                id_file.parent.mkdir(parents=True, exist_ok=True)
                id_file.write_text(run_id + "\n")
            self.wandb = self._wandb_module.init(
                project=self.cfg.log.wandb_project,
                config=self.cfg.to_dict(),
                dir=str(self.out),
                id=run_id,
                resume="allow",
            )
            # our step rides along as a metric: wandb's own step must only grow, and a resumed
            # run logs its last epoch's steps again
            self.wandb.define_metric("global_step")
            self.wandb.define_metric("*", step_metric="global_step")

    def _wandb_log(self, entries: dict, step: int) -> None:
        self.wandb.log({**entries, "global_step": int(step)})

    def scalar(self, name: str, value: float, step: int) -> None:
        self.scalars({name: value}, step)

    def scalars(self, entries: dict[str, float], step: int) -> None:
        if not self.enabled or not entries:
            return
        self._open()
        if self.tb is not None:
            for name, value in entries.items():
                self.tb.add_scalar(name, float(value), int(step))
        if self.wandb is not None:
            self._wandb_log({name: float(value) for name, value in entries.items()}, step)

    def text(self, name: str, value: str, step: int) -> None:
        if not self.enabled:
            return
        self._open()
        if self.tb is not None:
            self.tb.add_text(name, value, int(step))
        if self.wandb is not None:
            self.wandb.summary[name] = value

    def image(self, name: str, image: np.ndarray, step: int) -> None:
        """An (H, W, 3) uint8 image."""
        if not self.enabled:
            return
        self._open()
        if self.tb is not None:
            self.tb.add_image(name, image, int(step), dataformats="HWC")
        if self.wandb is not None:
            self._wandb_log({name: self._wandb_module.Image(image)}, step)

    def success_matrix(self, matrix: list[list[float | None]], step: int) -> None:
        """The success matrix so far as an image (rows: after stage; columns: task; blank: not yet)."""
        if self.enabled:
            self.image("success_matrix", matrix_image(matrix), step)

    def video(self, name: str, frames: np.ndarray, path: Path, step: int, fps: int = 20) -> None:
        """A rollout, (T, H, W, 3) uint8, already written to ``path``: in TensorBoard an animated
        GIF (its ``add_video`` needs moviepy < 2, which we do not depend on) and the file's path
        as text; in wandb the file."""
        if not self.enabled:
            return
        self._open()
        if self.tb is not None:
            from tensorboard.compat.proto.summary_pb2 import Summary

            height, width = frames.shape[1:3]
            gif = Summary.Image(
                height=height, width=width, colorspace=3, encoded_image_string=gif_bytes(frames, fps)
            )
            # what add_video writes, with the GIF made here
            self.tb._get_file_writer().add_summary(
                Summary(value=[Summary.Value(tag=name, image=gif)]), int(step)
            )
            self.tb.add_text(name, str(path), int(step))
        if self.wandb is not None:
            self._wandb_log({name: self._wandb_module.Video(str(path))}, step)

    def progress(self, iterable, desc: str):
        if not self.cfg.log.progress:
            return iterable
        from tqdm.auto import tqdm

        return tqdm(iterable, desc=desc, leave=False)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def gif_bytes(frames: np.ndarray, fps: int = 20) -> bytes:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in np.asarray(frames, dtype=np.uint8)]
    buffer = io.BytesIO()
    images[0].save(
        buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
    )
    return buffer.getvalue()


def matrix_image(matrix: list[list[float | None]]) -> np.ndarray:
    """The success matrix drawn with its values, as an (H, W, 3) uint8 array (no pyplot: no GUI)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    values = np.array([[np.nan if v is None else v for v in row] for row in matrix], dtype=float)
    n = len(values)
    figure = Figure(figsize=(1.6 + 0.45 * n, 1.3 + 0.45 * n), dpi=100)
    canvas = FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    axes.imshow(values, vmin=0.0, vmax=1.0, cmap="viridis")
    for row in range(n):
        for column in range(n):
            if not np.isnan(values[row, column]):
                value = values[row, column]
                color = "black" if value > 0.6 else "white"
                axes.text(column, row, f"{value:.2f}", ha="center", va="center", fontsize=7, color=color)
    axes.set_xticks(range(n))
    axes.set_yticks(range(n))
    axes.set_xlabel("task evaluated")
    axes.set_ylabel("after learning task")
    figure.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
