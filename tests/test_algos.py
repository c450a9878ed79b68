"""Each method's parts on a tiny policy: loss terms, replay, EWC Fisher, PackNet masks, SPREAD(0) == ER."""

import copy

import numpy as np
import pytest
import torch

from spread.algos import TrainContext, build_method, method_names
from spread.algos.parts import (
    TEACHER_MODES,
    FeatureDistillation,
    PolicyDistillation,
    Teacher,
    set_teacher_mode,
)
from spread.data.dataset import SequenceDataset, to_policy_batch
from spread.losses import feature_l2_distillation, latents_to_matrix, subspace_distillation
from spread.models import ResNetTPolicy
from spread.training.config import AlgoConfig, ConfigError, apply_overrides, make_preset, resolve_config
from spread.training.step import train_step
from spread.training.trainer import build_policy_config

torch.set_num_threads(1)
SEQ, SIZE, EMB = 3, 16, 6


def make_dataset(seed: int, n_demos: int = 2, length: int = 5) -> SequenceDataset:
    rng = np.random.default_rng(seed)
    demos = [
        {
            "actions": rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            "agentview_rgb": rng.integers(0, 255, (length, SIZE, SIZE, 3), dtype=np.uint8),
            "eye_in_hand_rgb": rng.integers(0, 255, (length, SIZE, SIZE, 3), dtype=np.uint8),
            "joint_states": rng.normal(size=(length, 7)).astype(np.float32),
            "gripper_states": rng.normal(size=(length, 2)).astype(np.float32),
        }
        for _ in range(n_demos)
    ]
    return SequenceDataset(demos, torch.from_numpy(rng.normal(size=EMB).astype(np.float32)), seq_len=SEQ)


def make_setup(algo: str, overrides=()):
    cfg = apply_overrides(make_preset("smoke", "tabletop_object", algo), [f"data.seq_len={SEQ}", *overrides])
    cfg.data.image_size = SIZE
    torch.manual_seed(0)
    policy = ResNetTPolicy(build_policy_config(cfg, 7, 2, EMB))
    method = build_method(cfg.algo)
    datasets = [make_dataset(1), make_dataset(2)]
    ctx = TrainContext(policy=policy, algo=cfg.algo, device=torch.device("cpu"), seed=0)
    ctx.task_datasets = [[datasets[0]], [datasets[1]]]
    return cfg, policy, method, ctx


def batches_of(ctx, n=2, size=4):
    dataset = ctx.task_datasets[ctx.stage][0]
    return [to_policy_batch(dataset.gather(torch.arange(i * size, (i + 1) * size)), "cpu") for i in range(n)]


def train_steps(policy, method, ctx, optimizer, n_steps=2):
    """The trainer's step (spread.training.step), without augmentation, on fixed windows."""
    dataset = ctx.task_datasets[ctx.stage][0]
    for i in range(n_steps):
        raw = method.extend_batch(dataset.gather(torch.arange(i * 3, i * 3 + 3)), ctx)
        terms, _ = train_step(policy, method, ctx, to_policy_batch(raw, "cpu"), optimizer)
        ctx.step += 1
    return terms


def run_two_stages(algo: str, overrides=()):
    cfg, policy, method, ctx = make_setup(algo, overrides)
    ctx.stage_batches = lambda: batches_of(ctx)
    log = []
    for stage in (0, 1):
        ctx.stage = stage
        optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=1e-4)
        method.start_task(ctx)
        torch.manual_seed(10 + stage)
        log.append(train_steps(policy, method, ctx, optimizer))
        method.end_task(ctx)
    return policy, method, ctx, log


@pytest.mark.parametrize(
    "algo, stage1_terms",
    [
        ("sequential", {"bc"}),
        ("er", {"bc"}),
        ("ewc", {"bc", "ewc"}),
        ("packnet", {"bc"}),
        ("m2distill", {"bc", "distill/image", "distill/text", "distill/extra", "distill/policy"}),
        ("spread", {"bc", "distill/image", "distill/text", "distill/extra", "distill/policy"}),
    ],
)
def test_each_method_adds_its_named_terms_after_the_first_task(algo, stage1_terms):
    policy, method, ctx, log = run_two_stages(algo)
    assert set(log[0]) == {"bc"}  # nothing to protect yet
    assert set(log[1]) == stage1_terms
    assert all(torch.isfinite(v) for v in log[1].values())


def test_replay_doubles_the_batch_with_old_windows():
    _, _, method, ctx = make_setup("er", ["algo.replay_batch_size=5"])
    batch = ctx.task_datasets[0][0].gather(torch.arange(3))
    assert method.extend_batch(batch, ctx)["actions"].shape[0] == 3  # no memory before the first task ends
    method.start_task(ctx)
    method.end_task(ctx)
    ctx.stage = 1
    mixed = method.extend_batch(ctx.task_datasets[1][0].gather(torch.arange(3)), ctx)
    assert mixed["actions"].shape[0] == 3 + 5
    old_actions = ctx.task_datasets[0][0].frames["actions"]
    for row in mixed["actions"][3:, 0]:  # every replayed window comes from task 0
        assert (old_actions == row).all(dim=1).any()


def test_spread_with_all_weights_zero_equals_er():
    zero = ["algo.lambda_image=0", "algo.lambda_text=0", "algo.lambda_extra=0", "algo.lambda_policy=0"]
    zero.append("algo.memory_selection=first")  # ER's (under `paper` SPREAD's own is uniform)
    spread_policy, _, _, spread_log = run_two_stages("spread", zero)
    er_policy, _, _, er_log = run_two_stages("er")
    assert set(spread_log[1]) == {"bc"}
    for (name, a), (_, b) in zip(spread_policy.state_dict().items(), er_policy.state_dict().items()):
        assert torch.equal(a, b), name


def teacher_of(ctx, policy, noise: float) -> Teacher:
    """A frozen teacher of the policy as it is, then the policy (the student) moved by ``noise``."""
    teacher = Teacher()
    teacher.end_task(ctx)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(noise * torch.randn_like(p))
    return teacher


def test_feature_distillation_matches_the_loss_functions():
    _, policy, _, ctx = make_setup("spread")
    batch = batches_of(ctx, n=1, size=4)[0]
    teacher = teacher_of(ctx, policy, 0.01)
    output = policy(batch)
    weights = {"distill/image": 2.0, "distill/text": 3.0, "distill/extra": 5.0}
    for kind in ("subspace", "l2"):
        terms = FeatureDistillation(teacher, kind, 4, weights).loss_terms(batch, output, ctx)
        with torch.no_grad():
            t_lat = teacher.model(batch).latents

        def dist(m, kind=kind, t_lat=t_lat):
            t, s = latents_to_matrix(t_lat[m]), latents_to_matrix(output.latents[m])
            return feature_l2_distillation(t, s) if kind == "l2" else subspace_distillation(t, s, 4)

        torch.testing.assert_close(terms["distill/image"], 2.0 * (dist("agentview") + dist("eye_in_hand")))
        torch.testing.assert_close(terms["distill/text"], 3.0 * dist("language"))
        torch.testing.assert_close(terms["distill/extra"], 5.0 * (dist("joint") + dist("gripper")))


def test_distill_on_replay_compares_teacher_and_student_on_the_replayed_windows_only():
    _, policy, method, ctx = make_setup("spread", ["algo.replay_batch_size=5", "algo.distill_on=replay"])
    method.start_task(ctx)
    method.end_task(ctx)  # task 0 remembered; the teacher is the policy as it is
    ctx.stage, ctx.step = 1, 1
    batch = to_policy_batch(method.extend_batch(ctx.task_datasets[1][0].gather(torch.arange(3)), ctx), "cpu")
    assert ctx.replay_start == 3 and len(batch["actions"]) == 8
    teacher = next(p for p in method.parts if isinstance(p, Teacher))
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    output = policy(batch)
    teacher_out, student_out = teacher.outputs(batch, output, ctx)
    replayed = {k: v[3:] for k, v in batch.items()}
    with torch.no_grad():
        expected = teacher.model(replayed)
    torch.testing.assert_close(teacher_out.latents["agentview"], expected.latents["agentview"])
    torch.testing.assert_close(student_out.latents["joint"], output.latents["joint"][3:])
    torch.testing.assert_close(
        student_out.dist.log_prob(batch["actions"][3:]), output.dist.log_prob(batch["actions"])[3:]
    )
    terms = FeatureDistillation(teacher, "subspace", 4, {"distill/text": 1.0}).loss_terms(batch, output, ctx)
    t, s = latents_to_matrix(expected.latents["language"]), latents_to_matrix(output.latents["language"][3:])
    torch.testing.assert_close(terms["distill/text"], subspace_distillation(t, s, 4))
    teacher.distill_on = "batch"
    ctx.step += 1  # a new step: the teacher's cached forward is of the replayed windows
    on_batch = FeatureDistillation(teacher, "subspace", 4, {"distill/text": 1.0}).loss_terms(
        batch, output, ctx
    )
    assert not torch.allclose(on_batch["distill/text"], terms["distill/text"])
    teacher.distill_on, ctx.replay_start = "replay", None
    with pytest.raises(RuntimeError, match="no replayed windows"):
        teacher.outputs(batch, output, ctx)
    with pytest.raises(
        ConfigError, match="algo.distill_on='current' is not valid; choose from batch, replay"
    ):
        resolve_config("tabletop_object", "spread", 0, "smoke", ["algo.distill_on=current"])
    with pytest.raises(ValueError, match="distill_on 'current'; choose from batch, replay"):
        Teacher("eval", "current")  # a part built by hand is checked against the same Literal


def test_subspace_rank_is_capped_by_the_samples_of_a_short_batch():
    """A batch with fewer samples (N*L) than the rank distils the top-(N*L) subspace instead of failing."""
    _, policy, _, ctx = make_setup("spread")
    batch = {k: v[:1] for k, v in batches_of(ctx, n=1, size=4)[0].items()}
    teacher = Teacher()
    teacher.end_task(ctx)
    output = policy(batch)
    n, length, dim = output.latents["agentview"].shape
    rank = n * length + 1
    assert rank <= dim, "the setup must have N*L < D for this test"
    terms = FeatureDistillation(teacher, "subspace", rank, {"distill/image": 1.0}).loss_terms(
        batch, output, ctx
    )
    with torch.no_grad():
        t_lat = teacher.model(batch).latents
    expected = sum(
        subspace_distillation(latents_to_matrix(t_lat[m]), latents_to_matrix(output.latents[m]), n * length)
        for m in ("agentview", "eye_in_hand")
    )
    torch.testing.assert_close(terms["distill/image"], expected)


def test_ewc_online_fisher_matches_a_manual_computation():
    cfg, policy, method, ctx = make_setup("ewc")
    fixed = {0: batches_of(ctx), 1: None}
    ctx.stage_batches = lambda: fixed[ctx.stage]

    def manual_fisher():
        total = None
        for batch in fixed[ctx.stage]:
            policy.zero_grad()
            policy(batch).dist.log_prob(batch["actions"]).mean().backward()
            sq = torch.cat([p.grad.reshape(-1) for p in policy.parameters()]).square()
            total = sq if total is None else total + sq
        return total / len(fixed[ctx.stage])

    policy.train()
    torch.manual_seed(5)
    first = manual_fisher()
    selected = {k: v.clone() for k, v in policy.state_dict().items()}
    torch.manual_seed(5)  # dropout draws identical to the manual pass
    method.end_task(ctx)
    ewc = method.parts[0]
    torch.testing.assert_close(ewc.fisher, first)
    # the train-mode pass leaves the policy as selected, BatchNorm running statistics included
    after = policy.state_dict()
    assert any("running_var" in k for k in after)
    for key, value in selected.items():
        assert torch.equal(after[key], value), key
    anchor = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])
    torch.testing.assert_close(ewc.anchor, anchor)
    ctx.stage = 1
    fixed[1] = batches_of(ctx)
    torch.manual_seed(6)
    second = manual_fisher()
    torch.manual_seed(6)
    method.end_task(ctx)
    torch.testing.assert_close(ewc.fisher, cfg.algo.ewc_gamma * first + second)
    # the penalty is lambda * sum F (theta - theta*)^2 and vanishes at the anchor
    terms = method.loss_terms({}, None, ctx)
    assert float(terms["ewc"].detach()) == pytest.approx(0.0, abs=1e-12)
    with torch.no_grad():
        next(policy.parameters()).add_(0.1)
    assert float(method.loss_terms({}, None, ctx)["ewc"].detach()) > 0


def test_packnet_prunes_and_keeps_old_weights_fixed():
    cfg, policy, method, ctx = make_setup("packnet", ["algo.post_prune_epochs=0"])
    part = method.parts[0]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-2, weight_decay=0.1)
    biases_before = {n: p.detach().clone() for n, p in policy.named_parameters() if n.endswith("bias")}
    running_before = {n: b.clone() for n, b in policy.named_buffers() if "running" in n}
    assert running_before, "the tiny policy has BatchNorm layers"
    method.start_task(ctx)
    train_steps(policy, method, ctx, optimizer)
    method.end_task(ctx)
    modules = dict(policy.named_modules())
    for name, mask in part.masks.items():
        owned = int((mask == 1).sum()) + int((mask == 0).sum())
        if owned >= 20:
            assert abs(int((mask == 0).sum()) / owned - cfg.algo.prune_fraction) < 0.1, name
        assert (modules[name].weight[mask == 0] == 0).all()
    after_prune = {name: modules[name].weight.detach().clone() for name in part.masks}
    ctx.stage = 1
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-2, weight_decay=0.1)
    method.start_task(ctx)
    policy.train()  # as the loop does at every epoch, then it tells the parts
    method.after_train_mode(ctx)
    train_steps(policy, method, ctx, optimizer, n_steps=3)
    changed = False
    for name, mask in part.masks.items():
        weight = modules[name].weight
        assert torch.equal(weight[mask == 1], after_prune[name][mask == 1]), name  # task 0's weights
        changed |= not torch.equal(weight[mask == 2], after_prune[name][mask == 2])
    assert changed  # the freed weights learn task 1
    for name, buffer in policy.named_buffers():
        if name in running_before:
            assert torch.equal(buffer, running_before[name]), name  # norm layers never train (LIBERO)
    for name, p in policy.named_parameters():
        if name in biases_before and name.rsplit(".", 1)[0] in part.masks:
            assert torch.equal(p, biases_before[name]), name  # LIBERO never trains biases
    # task 0 is served with task 1's weights hidden
    masked = method.eval_policy(policy, 0, ctx)
    masked_modules = dict(masked.named_modules())
    for name, mask in part.masks.items():
        assert (masked_modules[name].weight[mask == 2] == 0).all()
        assert torch.equal(masked_modules[name].weight[mask == 1], after_prune[name][mask == 1])
    assert method.eval_policy(policy, 1, ctx) is policy


def _same_tree(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_tree(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(_same_tree, a, b))
    return a == b


@pytest.mark.parametrize("algo", ["er", "ewc", "packnet", "spread"])
def test_method_state_round_trips(algo):
    policy, method, ctx, _ = run_two_stages(algo)
    state = method.state_dict()
    _, fresh_policy, fresh, ctx2 = make_setup(algo)
    fresh_policy.load_state_dict(policy.state_dict())
    ctx2.stage = ctx.stage
    fresh.load_state_dict(state, ctx2)
    assert _same_tree(fresh.state_dict(), state)
    # and it acts the same: the next stage's batch and loss terms are those of the original
    torch.manual_seed(3)
    batch = fresh.extend_batch(ctx2.task_datasets[1][0].gather(torch.arange(3)), ctx2)
    torch.manual_seed(3)
    expected = method.extend_batch(ctx.task_datasets[1][0].gather(torch.arange(3)), ctx)
    assert _same_tree(batch, expected)
    policy_batch = to_policy_batch(batch, "cpu")
    policy.eval(), fresh_policy.eval()
    torch.manual_seed(4)
    got = fresh.loss_terms(policy_batch, fresh_policy(policy_batch), ctx2)
    torch.manual_seed(4)
    want = method.loss_terms(policy_batch, policy(policy_batch), ctx)
    assert got.keys() == want.keys()
    assert all(torch.allclose(got[k], want[k]) for k in want), {k: (got[k], want[k]) for k in want}


def test_an_unknown_method_is_refused():
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        cfg = make_preset("smoke", "tabletop_object", "er")
        cfg.algo.name = "nope"
        build_method(cfg.algo)


def test_every_module_of_the_algos_package_is_a_registered_method():
    """A new method is one file in spread/algos: discovery needs no list edited elsewhere."""
    from pathlib import Path

    import spread.algos
    from spread.algos.base import _NOT_METHODS, method_names
    from spread.training import config

    files = {p.stem for p in Path(spread.algos.__path__[0]).glob("*.py")} - {"__init__", *_NOT_METHODS}
    assert _NOT_METHODS <= {p.stem for p in Path(spread.algos.__path__[0]).glob("*.py")}  # no stale name
    assert set(method_names()) == files
    assert set(config.algo_names()) == files
    with pytest.raises(config.ConfigError, match="algo.name"):
        config.validate(config.make_preset("smoke", "tabletop_object", "no_such_method"))


def test_only_packnet_adapts_the_policy_at_evaluation():
    """Tools that evaluate a saved policy (spread eval, report videos, probe_policy) refuse such a
    method; BUDS and LOTUS act through one hierarchical policy for every task, which is what they save."""
    adapting = {name for name in method_names() if build_method(AlgoConfig(name=name)).adapts_policy_per_task}
    assert adapting == {"packnet"}
    acting = {name for name in method_names() if not build_method(AlgoConfig(name=name)).trains_policy}
    assert acting == {"lotus", "buds"}


def test_feature_reduction_mean_divides_eq2_by_every_element():
    _, policy, _, ctx = make_setup("spread")
    batch = batches_of(ctx, n=1, size=4)[0]
    teacher = teacher_of(ctx, policy, 0.01)
    output = policy(batch)
    n, length, dim = output.latents["agentview"].shape
    weights = {"distill/image": 2.0, "distill/extra": 3.0}
    for kind in ("subspace", "l2"):
        summed = FeatureDistillation(teacher, kind, 4, weights, "sum").loss_terms(batch, output, ctx)
        mean = FeatureDistillation(teacher, kind, 4, weights, "mean").loss_terms(batch, output, ctx)
        for name in weights:
            torch.testing.assert_close(mean[name], summed[name] / (dim * n * length))
    with pytest.raises(ValueError, match="reduction"):
        FeatureDistillation(teacher, "subspace", 4, weights, "avg")


def test_policy_reduction_sum_adds_the_per_state_kl_over_the_batch():
    _, policy, _, ctx = make_setup("spread")
    batch = batches_of(ctx, n=1, size=4)[0]
    teacher = teacher_of(ctx, policy, 0.05)
    output = policy(batch)
    states = output.dist.batch_shape.numel()
    values = {}
    for reduction in ("mean", "sum"):
        torch.manual_seed(3)  # the same teacher samples for both
        part = PolicyDistillation(teacher, 1.0, 6, 0.5, reduction)
        values[reduction] = part.loss_terms(batch, output, ctx)["distill/policy"]
    torch.testing.assert_close(values["sum"], values["mean"] * states)


def test_teacher_train_stats_sees_the_features_a_train_mode_student_sees():
    """The floor: an eval-mode teacher differs from a train-mode twin of its weights; train_stats does not."""
    _, policy, _, ctx = make_setup("spread")
    policy.train()
    for _ in range(3):  # move BatchNorm's running statistics away from their initial values
        policy(batches_of(ctx, n=1, size=4)[0])
    batch = batches_of(ctx, n=1, size=4)[0]
    teachers = {mode: Teacher(mode) for mode in TEACHER_MODES}
    for teacher in teachers.values():
        teacher.end_task(ctx)
    running = {k: v.clone() for k, v in teachers["train_stats"].model.state_dict().items() if "running" in k}
    policy.eval()  # no dropout on the reference either: the comparison is about BatchNorm alone
    for module in policy.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.train()
    with torch.no_grad():
        student = policy(batch).latents["agentview"]
        output = policy(batch)
        by_mode = {
            mode: t.outputs(batch, output, ctx)[0].latents["agentview"] for mode, t in teachers.items()
        }
    torch.testing.assert_close(by_mode["train_stats"], student)
    assert (by_mode["eval"] - student).abs().max() > 1e-3
    for key, value in teachers["train_stats"].model.state_dict().items():
        if "running" in key:
            assert torch.equal(value, running[key]), f"the teacher's {key} moved"
    assert not teachers["train_stats"].model.layers[0].training  # dropout off
    with pytest.raises(ValueError, match="teacher mode"):
        set_teacher_mode(copy.deepcopy(policy), "train")
    with pytest.raises(ValueError, match="teacher mode"):
        Teacher("train")


def test_distillation_settings_reach_the_parts():
    cfg = apply_overrides(
        make_preset("smoke", "tabletop_object", "spread"),
        [
            "algo.feature_reduction=mean",
            "algo.policy_reduction=sum",
            "algo.teacher_mode=train_stats",
            "algo.distill_on=replay",
        ],
    )
    parts = {type(p).__name__: p for p in build_method(cfg.algo).parts}
    assert parts["FeatureDistillation"].reduction == "mean"
    assert parts["PolicyDistillation"].reduction == "sum"
    assert parts["Teacher"].mode == "train_stats"
    assert parts["Teacher"].distill_on == "replay"
