"""LOTUS (Wan et al., ICRA 2024) as its code runs: a continual skill library, sub-skill policies and
a meta-controller over the lifelong stream, with replay of old demonstrations (spread/skills/)."""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.settings import SkillSettings
from spread.algos.skill_hierarchy import SkillHierarchy


@register("lotus", settings=(SkillSettings,))
def build(cfg: AlgoSettings) -> Method:
    return Method("lotus", [SkillHierarchy(cfg, continual=True)])
