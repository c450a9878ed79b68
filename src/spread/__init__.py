"""SPREAD: Subspace Representation Distillation for Lifelong Imitation Learning.

The package is laid out along the data flow (see docs/architecture.md):
benchmarks -> data -> training (one loop) + algos (composable parts) + losses -> evaluation
-> metrics -> report.
"""

__version__ = "0.1.0"

from spread import gym_registration as _gym_registration  # noqa: E402

# `gymnasium.make("spread/tabletop_goal-v0", task=3)` after `import spread` (docs/data_and_evaluation.md)
_gym_registration.install()
