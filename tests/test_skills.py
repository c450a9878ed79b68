"""Skill discovery, the hierarchical policy's targets and the BUDS / LOTUS methods (spread/skills/)."""

import numpy as np
import pytest
import torch

from spread.skills.clustering import Segment, SkillLibrary
from spread.skills.segmentation import agglomerate, segments_at
from spread.skills.windows import TaskSegments, meta_frames, skill_windows


def piecewise(lengths, dim=16, noise=0.05, seed=0, means=None):
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(len(lengths), dim)) if means is None else means
    parts = [np.repeat(m[None], n, 0) for m, n in zip(means, lengths)]
    return np.concatenate(parts) + noise * rng.normal(size=(sum(lengths), dim))


def test_segmentation_recovers_the_known_boundaries():
    tree = agglomerate(piecewise([40, 50, 30]), step=10, footprint_mode="global_pooling", dist_mode="cos")
    top = segments_at(tree, 1)
    assert len(top) == 2 and top[0][1] in (40, 90)  # the root splits at a true boundary
    finer = segments_at(tree, 3)
    boundaries = {end for _, end in finer[:-1]}
    assert {40, 90} <= boundaries
    assert finer[0][0] == 0 and finer[-1][1] == 119
    assert all(a[1] == b[0] for a, b in zip(finer[:-1], finer[1:]))  # adjacent, sharing a frame


def library_of_two_skills(rng):
    """Tasks 0 and 1: skill 0 around direction e0, skill 1 around e1, six segments each per task."""
    library = SkillLibrary()
    base = np.eye(8)
    for task in (0, 1):
        points = [base[k] + 0.05 * rng.normal(size=8) for k in (0, 1) for _ in range(6)]
        library.add(np.stack(points), [0] * 6 + [1] * 6, task=task)
    return library, base


def test_a_repeated_segment_joins_the_skill_it_repeats():
    library, base = library_of_two_skills(np.random.default_rng(1))
    assert library.assign(base[1] + 0.02, task=2) == 1
    assert library.assign(base[0] + 0.02, task=2) == 0
    assert library.n_skills == 2


def test_a_clearly_new_segment_opens_a_new_skill():
    library, base = library_of_two_skills(np.random.default_rng(2))
    # farther from every skill than that skill's per-task centres are from each other
    assert library.assign(base[5], task=2) == 2
    assert library.n_skills == 3


class FakeDataset:
    def __init__(self, lengths):
        self.demo_lengths = lengths


def test_meta_controller_targets_follow_the_segment_and_the_horizon():
    # one demo of 12 frames: skill 0 on frames 0..5, skill 1 on 5..11 (frame 5 is shared)
    task = TaskSegments(FakeDataset([12]), [[Segment(0, 0, 5, 0), Segment(0, 5, 11, 1)]])
    frames, skills, goals = meta_frames(task, horizon=3)
    assert frames.tolist() == list(range(12))
    assert skills.tolist() == [0] * 5 + [1] * 7  # the boundary frame belongs to the earlier segment
    assert goals.tolist() == [3, 4, 5, 5, 5, 8, 9, 10, 11, 11, 11, 11]  # t + 3, capped at the end
    rows, subgoals = skill_windows(task, skill=1, seq_len=4, horizon=3)
    assert rows[0].tolist() == [5, 6, 7, 8] and rows[-1].tolist() == [11, 11, 11, 11]
    assert subgoals.tolist() == [11, 11, 11, 11, 11, 11, 11]  # last real step + 3, capped
    rows0, subgoals0 = skill_windows(task, skill=0, seq_len=2, horizon=1)
    assert subgoals0.tolist() == [2, 3, 4, 5, 5, 5]


def test_meta_controller_loss_has_lotus_terms_and_masks_unknown_skills():
    from spread.models.policy import PolicyConfig
    from spread.skills.policies import MetaController

    torch.manual_seed(0)
    meta = MetaController(PolicyConfig.tiny(7, 2, 8, image_size=32, seq_len=3))
    meta.set_skills(2)
    batch = {
        "agentview_rgb": torch.rand(4, 3, 3, 32, 32),
        "joint_states": torch.zeros(4, 3, 7),
        "task_emb": torch.randn(4, 8),
        "skill_id": torch.randint(0, 2, (4, 3)),
        "subgoal_target": torch.randn(4, 3, 16),
    }
    losses = meta.losses(batch)
    assert set(losses) == {"skill_id", "subgoal", "kl"}
    skill, embedding = meta.predict(batch, torch.Generator().manual_seed(0))
    assert skill.max() < 2 and embedding.shape == (4, 16)


def test_dinov2_features_on_a_small_random_model():
    transformers = pytest.importorskip("transformers")
    from spread.skills.features import Dinov2Features

    config = transformers.Dinov2Config(
        hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14
    )
    torch.manual_seed(0)
    model = transformers.Dinov2Model(config)
    demo = {
        key: torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
        for key in ("agentview_rgb", "eye_in_hand_rgb")
    }
    corner = Dinov2Features(model, sizes=(56, 28), pooling="corner")(demo)
    mean = Dinov2Features(model, sizes=(56, 28), pooling="mean")(demo)
    assert corner.shape == mean.shape == (3, 64)
    assert not np.allclose(corner, mean)


@pytest.mark.parametrize("algo", ["lotus", "buds"])
def test_smoke_run_end_to_end(algo, tmp_path, monkeypatch):
    from spread.training import run_training
    from spread.training.run_logging import RunLogger

    bars = []  # each skill's epochs are a progress bar of the run (minutes each at `long`)
    progress = RunLogger.progress
    record = lambda self, iterable, desc: bars.append(desc) or progress(self, iterable, desc)  # noqa: E731
    monkeypatch.setattr(RunLogger, "progress", record)
    results = run_training(
        "tabletop_object", algo, 0, tmp_path / algo, "smoke",
        ["algo.skill_epochs=1", "algo.skill_steps_per_epoch=1", "device.num_threads=1",
         f"data.demo_dir={tmp_path / 'demos'}"],
    )  # fmt: skip
    assert results["status"] == "complete"
    assert results["success_matrix"][1][0] is not None
    assert {"lotus/skill_id", "lotus/subgoal", "lotus/kl"} <= set(results["losses"]["1"])
    assert any(desc.startswith("skill ") and " of " in desc for desc in bars)


def test_model_selection_keeps_the_meta_controller_of_the_epoch_it_selects(tmp_path, monkeypatch):
    """The meta-controller is the model a LOTUS stage trains: the trainer's model selection keeps
    it with each candidate epoch and restores the selected one, and no BC step touches the flat
    policy the trainer built."""
    from spread.algos.skill_hierarchy import SkillHierarchy
    from spread.training import run_training
    from spread.training.trainer import Trainer

    at_eval, at_end = {}, {}
    select = Trainer._selection_eval

    def scored(self, stage, epoch, record, phase=0):
        meta = self.method.parts[0].meta
        at_eval[stage, epoch] = {k: v.clone() for k, v in meta.state_dict().items()}
        score = select(self, stage, epoch, record, phase)
        return {0: 0.0, 1: 1.0}.get(epoch, 0.5) if stage == 1 else score  # stage 1 selects epoch 1

    end = SkillHierarchy.end_task

    def ended(self, ctx):
        at_end[ctx.stage] = {k: v.clone() for k, v in self.meta.state_dict().items()}
        end(self, ctx)

    monkeypatch.setattr(Trainer, "_selection_eval", scored)
    monkeypatch.setattr(SkillHierarchy, "end_task", ended)
    results = run_training(
        "tabletop_object", "lotus", 0, tmp_path / "lotus", "smoke",
        ["algo.skill_epochs=1", "algo.skill_steps_per_epoch=1", "device.num_threads=1", "train.n_epochs=3",
         f"data.demo_dir={tmp_path / 'demos'}"],
    )  # fmt: skip
    assert results["best_epochs"][1] == 1
    same = [all(torch.equal(at_end[1][k], v) for k, v in at_eval[1, e].items()) for e in (1, 2, 3)]
    assert same == [True, False, False]  # epoch 1's meta-controller, not the last one trained
    assert "bc" not in results["losses"]["1"]  # no behaviour-cloning step on the flat policy


def test_a_lotus_run_stopped_inside_a_stage_resumes_to_the_same_results(tmp_path, monkeypatch):
    """A stop request inside stage 1 (its skills trained, its meta-controller part way): the same
    command resumes from the checkpoint and ends where an uninterrupted run ends."""
    import signal

    from spread.training import run_training
    from spread.training.guards import TrainingInterrupted
    from spread.training.trainer import Trainer

    overrides = [
        "algo.skill_epochs=1", "algo.skill_steps_per_epoch=1", "device.num_threads=1", "train.n_epochs=3",
        f"data.demo_dir={tmp_path / 'demos'}",
    ]  # fmt: skip
    straight = run_training("tabletop_object", "lotus", 0, tmp_path / "straight", "smoke", overrides)
    build = Trainer.build

    def build_then_stop(self):  # a SIGTERM as its handler records it, at stage 1's third step
        build(self)
        after_step, calls = self.method.after_step, []

        def counted(ctx):
            after_step(ctx)
            calls.extend([1] if ctx.stage == 1 else [])
            if len(calls) == 3:
                self.stop.signum = signal.SIGTERM

        self.method.after_step = counted

    out = tmp_path / "stopped"
    with monkeypatch.context() as patch:
        patch.setattr(Trainer, "build", build_then_stop)
        with pytest.raises(TrainingInterrupted, match="of stage 1"):
            run_training("tabletop_object", "lotus", 0, out, "smoke", overrides)
    resumed = run_training("tabletop_object", "lotus", 0, out, "smoke", overrides)
    assert resumed["timings"]["resumed"] == 1
    same = {k: v for k, v in resumed.items() if k != "timings"}
    assert same == {k: v for k, v in straight.items() if k != "timings"}
