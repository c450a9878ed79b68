"""Sequential fine-tuning: behaviour cloning on each task in turn, nothing else (the lower bound)."""

from spread.algos.base import AlgoSettings, Method, register


@register("sequential")
def build(cfg: AlgoSettings) -> Method:
    return Method("sequential", [])
