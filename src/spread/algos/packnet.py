"""PackNet (LIBERO's packnet.py: prune 75 % of each task's weights, then finetune the rest)."""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.parts import PackNet
from spread.algos.settings import PackNetSettings


@register("packnet", settings=(PackNetSettings,))
def build(cfg: AlgoSettings) -> Method:
    return Method("packnet", [PackNet(cfg.prune_fraction, cfg.post_prune_epochs)])
