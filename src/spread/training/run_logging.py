"""A run's scalars (TensorBoard by default, wandb on request) and progress bars."""

from __future__ import annotations

from pathlib import Path

from spread.training.config import ConfigError, RunConfig


class RunLogger:
    """TensorBoard (default) and wandb (when asked) scalars; tqdm progress bars."""

    def __init__(self, cfg: RunConfig, out: Path):
        self.cfg = cfg
        self.tb = None
        self.wandb = None
        if cfg.log.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"))
        if cfg.log.wandb:
            try:
                import wandb
            except ImportError:
                raise ConfigError(
                    "log.wandb=true needs the wandb package: pip install 'spread-lil[wandb]'"
                ) from None
            self.wandb = wandb.init(project=cfg.log.wandb_project, config=cfg.to_dict(), dir=str(out))

    def scalar(self, name: str, value: float, epoch: int, stage: int) -> None:
        step = stage * 10_000 + epoch
        if self.tb is not None:
            self.tb.add_scalar(name, value, step)
        if self.wandb is not None:
            self.wandb.log({name: value, "stage": stage, "epoch": epoch})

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
