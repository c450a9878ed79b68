"""SPREAD: replay + subspace distillation of every modality + confidence-guided policy distillation.

``algo.distill_kind=l2`` swaps Eq. 2 for raw L2 (the paper's ablation); each weight can be 0.
"""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.er import replay_part
from spread.algos.m2distill import distillation_parts
from spread.algos.settings import DistillationSettings, ReplaySettings, SpreadSettings


@register("spread", settings=(ReplaySettings, DistillationSettings, SpreadSettings))
def build(cfg: AlgoSettings) -> Method:
    return Method("spread", [replay_part(cfg), *distillation_parts(cfg, cfg.distill_kind, cfg.top_fraction)])
