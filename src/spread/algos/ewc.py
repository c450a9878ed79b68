"""Online EWC (LIBERO's ewc.py: lambda 50000, gamma 0.9)."""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.parts import OnlineEWC
from spread.algos.settings import EWCSettings


@register("ewc", settings=(EWCSettings,))
def build(cfg: AlgoSettings) -> Method:
    return Method("ewc", [OnlineEWC(cfg.ewc_lambda, cfg.ewc_gamma)])
