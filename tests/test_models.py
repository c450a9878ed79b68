"""ResNet-T policy: shapes, causality, FiLM, GMM math against float64 references, validation."""

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from spread.models import MODALITIES, PolicyBatchError, PolicyConfig, PolicyOutput, ResNetTPolicy
from spread.models.gmm import GMMHead, sample_gmm
from spread.models.policy import SinusoidalTimeEncoding, TransformerLayer, step_causal_mask
from spread.models.resnet import FiLM, FiLMResNetEncoder, SpatialSoftmax

torch.set_num_threads(1)

JOINT, GRIPPER, TEXT = 7, 2, 16


def tiny_config(**overrides) -> PolicyConfig:
    return PolicyConfig.small(JOINT, GRIPPER, TEXT, **{"image_size": 16, **overrides})


def make_batch(config: PolicyConfig, n: int = 2, length: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    s = config.image_size
    return {
        "agentview_rgb": torch.rand(n, length, 3, s, s, generator=g),
        "eye_in_hand_rgb": torch.rand(n, length, 3, s, s, generator=g),
        "joint_states": torch.randn(n, length, config.joint_dim, generator=g),
        "gripper_states": torch.randn(n, length, config.gripper_dim, generator=g),
        "task_emb": torch.randn(n, config.text_dim, generator=g),
    }


@pytest.fixture
def policy() -> ResNetTPolicy:
    torch.manual_seed(0)
    return ResNetTPolicy(tiny_config())


def gmm_params(dist):
    normal = dist.component_distribution.base_dist
    return normal.loc, normal.scale, dist.mixture_distribution.logits


# -- shapes and the contract ------------------------------------------------------------------


def test_forward_shapes_and_latents(policy):
    batch = make_batch(policy.config, n=2, length=3)
    out = policy(batch)
    assert isinstance(out, PolicyOutput)
    assert tuple(out.dist.batch_shape) == (2, 3)
    assert tuple(out.dist.event_shape) == (7,)
    assert set(out.latents) == set(MODALITIES)
    for name in MODALITIES:
        assert out.latents[name].shape == (2, 3, policy.config.embed_dim), name
    assert MODALITIES == ("agentview", "eye_in_hand", "language", "joint", "gripper")
    # Latents are the encoders' outputs before the transformer.
    torch.testing.assert_close(out.latents["joint"], policy.joint_encoder(batch["joint_states"]))
    torch.testing.assert_close(out.latents["language"][:, 0], out.latents["language"][:, 2])


def test_single_step_window_and_too_long_window(policy):
    out = policy(make_batch(policy.config, n=1, length=1))
    assert tuple(out.dist.batch_shape) == (1, 1)
    with pytest.raises(PolicyBatchError, match="seq_len"):
        policy(make_batch(policy.config, n=1, length=policy.config.seq_len + 1))


def test_causal_over_time_steps(policy):
    policy.eval()  # dropout off; BatchNorm in train mode mixes statistics across the batch and time
    batch = make_batch(policy.config, n=2, length=4)
    changed = {k: v.clone() for k, v in batch.items()}
    for key in ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states"):
        changed[key][:, 2:] = torch.rand_like(changed[key][:, 2:])
    with torch.no_grad():
        before = gmm_params(policy(batch).dist)
        after = gmm_params(policy(changed).dist)
    for a, b in zip(before, after):
        torch.testing.assert_close(a[:, :2], b[:, :2], rtol=0, atol=1e-6)
        assert not torch.allclose(a[:, 2:], b[:, 2:], atol=1e-6)


def test_tokens_of_one_step_see_each_other_and_the_past():
    mask = step_causal_mask(3, 2, torch.device("cpu"))
    expected = torch.tensor(
        [
            [1, 1, 0, 0, 0, 0],
            [1, 1, 0, 0, 0, 0],
            [1, 1, 1, 1, 0, 0],
            [1, 1, 1, 1, 0, 0],
            [1, 1, 1, 1, 1, 1],
            [1, 1, 1, 1, 1, 1],
        ],
        dtype=torch.bool,
    )
    assert torch.equal(mask, expected)


def test_film_conditions_image_latents_on_task_embedding(policy):
    policy.eval()
    batch = make_batch(policy.config)
    other = dict(batch, task_emb=torch.randn_like(batch["task_emb"]))
    with torch.no_grad():
        a, b = policy(batch).latents, policy(other).latents
    for cam in ("agentview", "eye_in_hand"):
        assert (a[cam] - b[cam]).abs().max() > 1e-4, cam
    # Without FiLM the image tokens do not depend on the instruction at all.
    torch.manual_seed(0)
    plain = ResNetTPolicy(tiny_config(film=False)).eval()
    with torch.no_grad():
        torch.testing.assert_close(plain(batch).latents["agentview"], plain(other).latents["agentview"])


def test_log_prob_finite_and_gradients_reach_every_parameter(policy):
    policy.train()
    batch = make_batch(policy.config, n=4, length=3)
    actions = torch.rand(4, 3, 7) * 2 - 1
    loss = -policy(batch).dist.log_prob(actions).mean()
    assert torch.isfinite(loss)
    loss.backward()
    groups = {}
    for name, param in policy.named_parameters():
        assert param.grad is not None, f"no gradient reaches {name}"
        assert torch.isfinite(param.grad).all(), name
        group = name.split(".")[0]
        groups[group] = groups.get(group, 0.0) + param.grad.abs().sum().item()
    expected = {"image_encoders", "language_encoder", "joint_encoder", "gripper_encoder", "layers", "head"}
    assert set(groups) == expected
    assert all(total > 0 for total in groups.values()), groups


def test_policy_learns_a_fixed_batch():
    torch.manual_seed(0)
    policy = ResNetTPolicy(tiny_config(dropout=0.0))
    batch = make_batch(policy.config, n=4, length=2)
    actions = torch.rand(4, 2, 7) * 1.6 - 0.8
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    losses = []
    for _ in range(25):
        loss = -policy(batch).dist.log_prob(actions).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 1.0, losses


# -- acting -----------------------------------------------------------------------------------


def test_act_shape_reproducible_and_keeps_training_mode(policy):
    policy.train()
    batch = make_batch(policy.config, n=3, length=2)
    a1 = policy.act(batch, generator=torch.Generator().manual_seed(5))
    a2 = policy.act(batch, generator=torch.Generator().manual_seed(5))
    assert a1.shape == (3, 7)
    assert policy.training
    torch.testing.assert_close(a1, a2)
    tokens = policy.eval().encode_tokens(batch)
    a3 = policy.act_from_tokens(tokens, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a1, a3)


def test_per_row_generators_make_each_row_independent_of_its_batch(policy):
    """With one generator per row, a row's action is what it gets alone: batching cannot change it."""
    policy.eval()
    batch = make_batch(policy.config, n=3, length=2)
    together = policy.act(batch, generator=[torch.Generator().manual_seed(s) for s in (7, 8, 9)])
    for row, s in enumerate((7, 8, 9)):
        alone = policy.act({k: v[row : row + 1] for k, v in batch.items()}, torch.Generator().manual_seed(s))
        torch.testing.assert_close(together[row : row + 1], alone, atol=1e-5, rtol=1e-5)
    # a row's stream moves on only with that row's draws
    shared = policy.act(batch, generator=torch.Generator().manual_seed(7))
    assert not torch.allclose(shared[1:], together[1:])
    with pytest.raises(ValueError, match="one generator per row.*N = 2.*batch shape is \\(3,\\)"):
        policy.act(batch, generator=[torch.Generator(), torch.Generator()])


def test_act_uses_only_the_last_step_distribution(policy):
    policy.eval()
    batch = make_batch(policy.config, n=2, length=3)
    with torch.no_grad():
        last = policy(batch).dist.component_distribution.base_dist.loc[:, -1]  # (N, K, 7)
    low = ResNetTPolicy(tiny_config(eval_noise="low"))
    low.load_state_dict(policy.state_dict())
    action = low.act(batch, generator=torch.Generator().manual_seed(1))
    # Low-noise evaluation (robomimic): every sample sits on one of the last step's mode means.
    distance = (last - action[:, None, :]).abs().amax(-1).amin(-1)
    assert (distance < 1e-3).all(), distance


# -- validation -------------------------------------------------------------------------------


def _drop(key):
    return lambda b: {k: v for k, v in b.items() if k != key}


def _set(key, fn):
    return lambda b: dict(b, **{key: fn(b[key])})


def _nan(x):
    x = x.clone()
    x.view(-1)[0] = float("nan")
    return x


@pytest.mark.parametrize(
    "corrupt, key",
    [
        (_drop("agentview_rgb"), "agentview_rgb"),
        (_drop("task_emb"), "task_emb"),
        (_set("joint_states", lambda x: x[:, :, :5]), "joint_states"),
        (_set("joint_states", lambda x: x[:, 0]), "joint_states"),
        (_set("gripper_states", lambda x: x[:1]), "gripper_states"),
        (_set("eye_in_hand_rgb", lambda x: x[..., :8, :8]), "eye_in_hand_rgb"),
        (_set("agentview_rgb", lambda x: x[:, :, 0]), "agentview_rgb"),
        (_set("task_emb", lambda x: x[:, :3]), "task_emb"),
        (_set("agentview_rgb", lambda x: (x * 255).to(torch.uint8)), "agentview_rgb"),
        (_set("task_emb", lambda x: x.numpy()), "task_emb"),
    ],
)
def test_bad_batch_errors_name_the_key(policy, corrupt, key):
    with pytest.raises(PolicyBatchError, match=key):
        policy(corrupt(make_batch(policy.config)))
    with pytest.raises(PolicyBatchError, match=key):
        policy.check_batch(corrupt(make_batch(policy.config)))


@pytest.mark.parametrize(
    "corrupt, key",
    [
        (_set("gripper_states", _nan), "gripper_states"),
        (_set("agentview_rgb", _nan), "agentview_rgb"),
        (_set("eye_in_hand_rgb", lambda x: x * 255), "eye_in_hand_rgb"),
    ],
)
def test_bad_values_are_named_by_check_batch_not_read_by_forward(policy, corrupt, key):
    """Values are checked where data enters; forward reads none (each would be a GPU sync)."""
    batch = corrupt(make_batch(policy.config))
    with pytest.raises(PolicyBatchError, match=key):
        policy.check_batch(batch)
    policy(batch)  # shapes are right: no error, whatever the values
    policy.check_batch(make_batch(policy.config))


def test_batch_must_be_a_mapping(policy):
    with pytest.raises(PolicyBatchError, match="dict"):
        policy([1, 2, 3])


@pytest.mark.parametrize(
    "overrides, word",
    [
        ({"embed_dim": 0}, "embed_dim"),
        ({"embed_dim": 63}, "even"),
        ({"num_heads": -1}, "num_heads"),
        ({"seq_len": 2.5}, "seq_len"),
        ({"gmm_modes": True}, "gmm_modes"),
        ({"gmm_layers": -1}, "gmm_layers"),
        ({"dropout": 1.0}, "dropout"),
        ({"gmm_min_std": 0.0}, "gmm_min_std"),
        ({"gmm_min_std": float("nan")}, "gmm_min_std"),
        ({"image_size": 4}, "image_size"),
        ({"trunk_widths": (8,)}, "trunk_widths"),
        ({"eval_noise": "greedy"}, "eval_noise"),
        ({"pos_inv_freq_factor": 1.0}, "pos_inv_freq_factor"),
        ({"dropout": "0.1"}, "dropout"),
        ({"film": "yes"}, "film"),
    ],
)
def test_config_validation(overrides, word):
    with pytest.raises(ValueError, match=word):
        tiny_config(**overrides)


def test_config_round_trips_through_json_and_rejects_unknown_keys():
    config = tiny_config()
    restored = PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert restored == config and restored.trunk_widths == config.trunk_widths
    with pytest.raises(ValueError, match="embed_size"):
        PolicyConfig.from_dict({**config.to_dict(), "embed_size": 64})
    with pytest.raises(ValueError, match="text_dim"):
        PolicyConfig.from_dict({k: v for k, v in config.to_dict().items() if k != "text_dim"})


def test_paper_preset_has_libero_sizes_and_runs():
    config = PolicyConfig.paper(JOINT, GRIPPER, 768)
    libero = dict(
        image_size=128, embed_dim=64, num_layers=4, num_heads=6, head_dim=64, mlp_dim=256, dropout=0.1,
        gmm_modes=5, gmm_hidden=1024, gmm_layers=2, seq_len=10, trunk_widths=(64, 128), gmm_min_std=1e-4,
    )  # fmt: skip
    for key, value in libero.items():
        assert getattr(config, key) == value, key
    torch.manual_seed(0)
    policy = ResNetTPolicy(config)
    trunk = policy.image_encoders["agentview"]
    trunk_params = sum(p.numel() for m in (trunk.stem, trunk.blocks) for p in m.parameters())
    assert trunk_params == 683_072  # torchvision resnet18: conv1+bn1 9,536 + layer1 147,968 + layer2 525,568
    out = policy(make_batch(config, n=1, length=2))
    assert tuple(out.dist.batch_shape) == (1, 2)
    assert policy.act(make_batch(config, n=1, length=2)).shape == (1, 7)


def test_paper_policy_has_libero_parameter_count_per_module():
    """LIBERO's BCTransformerPolicy with a 768-d text input (bc_transformer_policy.yaml), counted there."""
    policy = ResNetTPolicy(PolicyConfig.paper(JOINT, GRIPPER, 768))
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    libero = {
        "agentview encoder": (policy.image_encoders["agentview"], 1_281_952),
        "eye_in_hand encoder": (policy.image_encoders["eye_in_hand"], 1_281_952),
        "language encoder": (policy.language_encoder, 49_216),
        "extra tokens (joint + gripper)": (
            nn.ModuleList([policy.joint_encoder, policy.gripper_encoder]),
            704,
        ),
        "temporal transformer": (policy.layers, 526_848),
        "GMM head": (policy.head, 2_242_635),
    }
    for name, (module, expected) in libero.items():
        assert count(module) == expected, name
    assert count(policy) == 5_383_307
    # the head's trunk is three linear layers (in -> 1024 -> 1024 -> 1024), ReLU after the first two
    linears = [m for m in policy.head.shared if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(64, 1024), (1024, 1024), (1024, 1024)]
    assert isinstance(policy.head.shared[-1], nn.Linear)


def test_only_the_resnet_layers_take_torchvision_init():
    """LIBERO's keypoint conv, FiLM and projection layers are built outside torchvision: default init."""
    torch.manual_seed(0)
    encoder = ResNetTPolicy(PolicyConfig.paper(JOINT, GRIPPER, 768)).image_encoders["agentview"]
    for layer in (encoder.spatial_softmax.keypoint_conv, encoder.films[0].proj, encoder.projection):
        fan_in = layer.weight[0].numel()
        assert layer.weight.abs().max() <= 1 / math.sqrt(fan_in)  # kaiming_uniform(a=sqrt(5)) bound
    stem_conv = encoder.stem[0]  # kaiming_normal(fan_out): std sqrt(2 / (64 * 7 * 7))
    assert stem_conv.weight.std().item() == pytest.approx(math.sqrt(2 / (64 * 49)), rel=0.05)


def test_small_preset_keeps_the_structure():
    config = PolicyConfig.small(JOINT, GRIPPER, 384)
    assert config.image_size == 64 and config.embed_dim == 64 and config.seq_len == 10
    out = ResNetTPolicy(config)(make_batch(config, n=1, length=2))
    assert tuple(out.dist.batch_shape) == (1, 2)


def test_tiny_preset_keeps_the_structure():
    config = PolicyConfig.tiny(JOINT, GRIPPER, 384)
    assert config.preset == "tiny" and config.image_size == 32 and config.embed_dim == 16
    out = ResNetTPolicy(config)(make_batch(config, n=1, length=2))
    assert tuple(out.dist.batch_shape) == (1, 2) and out.latents["agentview"].shape == (1, 2, 16)


# -- the parts against float64 references ----------------------------------------------------


def _np(t):
    return t.detach().double().numpy()


def test_gmm_head_matches_float64_reference():
    torch.manual_seed(1)
    head = GMMHead(input_dim=6, action_dim=3, num_modes=4, hidden_dim=10, num_layers=2, min_std=1e-4)
    x = torch.randn(5, 6)
    actions = torch.rand(5, 3) * 2 - 1
    log_prob = head(x).log_prob(actions)

    # LIBERO's trunk for num_layers=2: Linear ReLU Linear ReLU Linear (no activation after the last)
    lin1, lin2, lin3 = head.shared[0], head.shared[2], head.shared[4]
    h = np.maximum(_np(x) @ _np(lin1.weight).T + _np(lin1.bias), 0)
    h = np.maximum(h @ _np(lin2.weight).T + _np(lin2.bias), 0)
    h = h @ _np(lin3.weight).T + _np(lin3.bias)
    means = np.tanh(h @ _np(head.mean_layer.weight).T + _np(head.mean_layer.bias)).reshape(5, 4, 3)
    raw = h @ _np(head.scale_layer.weight).T + _np(head.scale_layer.bias)
    scales = np.log1p(np.exp(raw)).reshape(5, 4, 3) + 1e-4
    logits = h @ _np(head.logits_layer.weight).T + _np(head.logits_layer.bias)
    log_w = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    a = _np(actions)[:, None, :]
    log_normal = -0.5 * ((a - means) / scales) ** 2 - np.log(scales) - 0.5 * math.log(2 * math.pi)
    joint = log_w + log_normal.sum(-1)
    peak = joint.max(-1, keepdims=True)
    reference = (peak + np.log(np.exp(joint - peak).sum(-1, keepdims=True)))[:, 0]
    np.testing.assert_allclose(_np(log_prob), reference, rtol=1e-5, atol=1e-5)


def test_gmm_scale_floor_keeps_log_prob_finite():
    head = GMMHead(input_dim=4, action_dim=7, num_modes=5, hidden_dim=8, num_layers=2, min_std=1e-4)
    with torch.no_grad():
        head.scale_layer.weight.zero_()
        head.scale_layer.bias.fill_(-1e4)  # softplus underflows to exactly 0
    dist = head(torch.randn(3, 4))
    scales = dist.component_distribution.base_dist.scale
    assert torch.all(scales >= 1e-4) and torch.allclose(scales, torch.full_like(scales, 1e-4))
    assert torch.isfinite(dist.log_prob(torch.zeros(3, 7))).all()
    assert torch.all(dist.component_distribution.base_dist.loc.abs() <= 1)


def test_sample_gmm_matches_mixture_moments():
    loc = torch.tensor([[[-0.5, 0.2], [0.6, -0.3]]])  # (1, K=2, A=2)
    scale = torch.tensor([[[0.1, 0.2], [0.3, 0.05]]])
    logits = torch.log(torch.tensor([[0.3, 0.7]]))
    dist = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(loc, scale), 1),
    )
    big = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits.expand(20000, 2)),
        torch.distributions.Independent(torch.distributions.Normal(loc.expand(20000, 2, 2), scale), 1),
    )
    samples = _np(sample_gmm(big, torch.Generator().manual_seed(0)))
    w, m, s = np.array([0.3, 0.7]), _np(loc[0]), _np(scale[0])
    mean = (w[:, None] * m).sum(0)
    var = (w[:, None] * (s**2 + m**2)).sum(0) - mean**2
    stderr = np.sqrt(var / len(samples))
    assert np.all(np.abs(samples.mean(0) - mean) < 4 * stderr)
    np.testing.assert_allclose(samples.var(0), var, rtol=0.05)
    assert sample_gmm(dist).shape == (1, 2)


@pytest.mark.parametrize("height, width", [(4, 4), (4, 5)])
def test_spatial_softmax_matches_libero_grid(height, width):
    """LIBERO's grid: meshgrid(linspace(W), linspace(H)) in ij indexing, flattened against (H, W)."""
    torch.manual_seed(2)
    layer = SpatialSoftmax(in_channels=3, height=height, width=width, num_keypoints=3)  # identity conv
    x = torch.randn(2, 3, height, width)
    out = _np(layer(x))
    grid_x, grid_y = np.meshgrid(np.linspace(-1, 1, width), np.linspace(-1, 1, height), indexing="ij")
    for b in range(2):
        for k in range(3):
            heat = np.exp(_np(x)[b, k].astype(np.float64))
            heat = (heat / heat.sum()).reshape(-1)
            assert out[b, k] == pytest.approx((heat * grid_x.reshape(-1)).sum(), abs=1e-6)
            assert out[b, 3 + k] == pytest.approx((heat * grid_y.reshape(-1)).sum(), abs=1e-6)
            if height == width:  # on a square map LIBERO's "x" is the row coordinate
                rows = np.linspace(-1, 1, height)[:, None] * np.ones((1, width))
                assert out[b, k] == pytest.approx((heat * rows.reshape(-1)).sum(), abs=1e-6)


def test_film_matches_reference():
    torch.manual_seed(3)
    film = FiLM(condition_dim=4, channels=2)
    h, cond = torch.randn(3, 2, 2, 2), torch.randn(3, 4)
    proj = _np(cond) @ _np(film.proj.weight).T + _np(film.proj.bias)
    beta, gamma = proj[:, :2, None, None], proj[:, 2:, None, None]
    np.testing.assert_allclose(_np(film(h, cond)), (1 + gamma) * _np(h) + beta, rtol=1e-5, atol=1e-6)


def test_encoder_output_size_for_odd_images():
    encoder = FiLMResNetEncoder(image_size=20, out_dim=10, condition_dim=4, widths=(4, 8))
    assert encoder.feature_shape == (8, 3, 3)  # 20 -> 10 -> 5 -> 3
    assert encoder(torch.rand(2, 3, 20, 20), torch.randn(2, 4)).shape == (2, 10)
    with pytest.raises(ValueError, match="condition"):
        encoder(torch.rand(2, 3, 20, 20))


def test_sinusoidal_time_encoding_matches_formula():
    enc = _np(SinusoidalTimeEncoding(6, 10.0)(4))
    inv = 1.0 / 10.0 ** (np.arange(0, 6, 2) / 6)
    angles = np.arange(4)[:, None] * inv[None, :]
    np.testing.assert_allclose(enc, np.concatenate([np.sin(angles), np.cos(angles)], 1), atol=1e-6)


def test_transformer_layer_matches_float64_reference():
    torch.manual_seed(4)
    layer = TransformerLayer(dim=8, num_heads=2, head_dim=3, mlp_dim=5, dropout=0.1).eval()
    x = torch.randn(2, 4, 8)
    allowed = step_causal_mask(2, 2, torch.device("cpu"))
    out = _np(layer(x, allowed))

    def layer_norm(v, norm):
        mu, var = v.mean(-1, keepdims=True), v.var(-1, keepdims=True)
        return (v - mu) / np.sqrt(var + norm.eps) * _np(norm.weight) + _np(norm.bias)

    xv = _np(x)
    qkv = (layer_norm(xv, layer.attn_norm) @ _np(layer.qkv.weight).T).reshape(2, 4, 3, 2, 3)
    q, k, v = (qkv[:, :, i].transpose(0, 2, 1, 3) for i in range(3))  # (B, heads, T, d)
    scores = q @ k.transpose(0, 1, 3, 2) / math.sqrt(3)
    scores = np.where(allowed.numpy(), scores, -np.inf)
    weights = np.exp(scores - scores.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    attended = (weights @ v).transpose(0, 2, 1, 3).reshape(2, 4, 6)
    lin = layer.attn_out[0]
    xv = xv + attended @ _np(lin.weight).T + _np(lin.bias)
    fc1, fc2 = layer.mlp[0], layer.mlp[3]
    hidden = layer_norm(xv, layer.mlp_norm) @ _np(fc1.weight).T + _np(fc1.bias)
    hidden = 0.5 * hidden * (1 + np.vectorize(math.erf)(hidden / math.sqrt(2)))  # exact GELU
    reference = xv + hidden @ _np(fc2.weight).T + _np(fc2.bias)
    np.testing.assert_allclose(out, reference, rtol=1e-4, atol=1e-5)


def test_state_dict_round_trip_rebuilds_the_same_policy(policy):
    policy.eval()
    assert not any(k.endswith(("pos_x", "pos_y", "inv_freq")) for k in policy.state_dict())  # derived
    copy = ResNetTPolicy(PolicyConfig.from_dict(policy.config.to_dict()))
    copy.load_state_dict(policy.state_dict())
    batch = make_batch(policy.config)
    with torch.no_grad():
        for a, b in zip(gmm_params(policy(batch).dist), gmm_params(copy.eval()(batch).dist)):
            torch.testing.assert_close(a, b)
