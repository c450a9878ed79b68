"""BUDS (Zhu et al., 2022) as LOTUS's baseline: LOTUS's pipeline with each task's skills discovered
on its own demonstrations (no continual skill library), the same replay (spread/skills/)."""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.settings import SkillSettings
from spread.algos.skill_hierarchy import SkillHierarchy


@register("buds", settings=(SkillSettings,))
def build(cfg: AlgoSettings) -> Method:
    return Method("buds", [SkillHierarchy(cfg, continual=False)])
