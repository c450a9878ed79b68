"""Skill discovery and skill-based hierarchical policies: BUDS and LOTUS as LOTUS's code runs them.

  features.py       per-step features of a demonstration (pooled pixels + proprioception offline,
                    DINOv2 through ``transformers``)
  segmentation.py   bottom-up hierarchical agglomeration of adjacent segments of one demonstration
  clustering.py     segments clustered into skills (spectral, BUDS) and LOTUS's incremental rule
  windows.py        training windows inside segments, subgoal frames and the meta-controller's targets
  policies.py       the sub-skill policies, the meta-controller and the hierarchical policy

The training-loop part behind ``--algo lotus`` and ``--algo buds`` is ``algos/skill_hierarchy.py``:
this package knows nothing of the trainer's hooks.

See docs/training.md, "BUDS and LOTUS".
"""
