"""Multitask: every task's data at once in one stage, evaluated on all (the joint-training upper bound)."""

from spread.algos.base import AlgoSettings, Method, register


@register("multitask")
def build(cfg: AlgoSettings) -> Method:
    return Method("multitask", [], joint_all_tasks=True)
