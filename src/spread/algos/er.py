"""Experience replay (ER): every batch is the current batch plus a batch of remembered old windows.

This file is the template for a new method: compose parts, register a builder with the settings
groups it reads.
"""

from spread.algos.base import AlgoSettings, Method, register
from spread.algos.parts import Replay
from spread.algos.settings import ReplaySettings


def replay_part(cfg: AlgoSettings) -> Replay:
    return Replay(cfg.n_memories, cfg.memory_selection, cfg.replay_batch_size)


@register("er", settings=(ReplaySettings,))
def build(cfg: AlgoSettings) -> Method:
    return Method("er", [replay_part(cfg)])
