"""LIBERO's BCTransformerPolicy weights load into ResNetTPolicy and give LIBERO's outputs.

The reference numbers come from LIBERO's own code (tests/fixtures/libero_resnet_t.pt, written by
experiments/make_libero_fixture.py); the weights are redrawn here by ``seeded_state_dict``.
"""

import importlib.util
from pathlib import Path

import pytest
import torch

from spread.models.libero_compat import (
    libero_key_map,
    load_libero_state_dict,
    policy_config_from_libero,
    seeded_state_dict,
    state_fingerprint,
)
from spread.models.policy import TOKEN_ORDER, ResNetTPolicy

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "libero_resnet_t.pt"
REGENERATE = "regenerate it: see docs/policy.md, 'Loading LIBERO weights'"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, weights_only=True)


def libero_state(entry: dict, seed: int) -> dict[str, torch.Tensor]:
    """The state dict LIBERO's model held when the fixture was made."""
    state = seeded_state_dict(entry["shapes"], seed)
    state.update(entry["fixed_buffers"])
    assert state_fingerprint(state) == entry["weights_fingerprint"], (
        "seeded_state_dict no longer draws the fixture's weights (torch's random stream changed?): "
        + REGENERATE
    )
    return state


def build(entry: dict, seed: int) -> ResNetTPolicy:
    config = policy_config_from_libero(entry["libero_cfg"], image_size=entry["image_size"])
    policy = ResNetTPolicy(config)
    load_libero_state_dict(policy, libero_state(entry, seed))
    return policy.eval()


@torch.no_grad()
def outputs(policy: ResNetTPolicy, batch: dict) -> dict[str, torch.Tensor]:
    inputs = {k: v for k, v in batch.items() if k != "actions"}
    tokens = policy.encode_tokens(inputs)
    dist = policy(inputs).dist
    normal = dist.component_distribution.base_dist
    return {
        "tokens": torch.stack([tokens[name] for name in TOKEN_ORDER], dim=2),
        "temporal": policy.temporal(tokens),
        "means": normal.loc,
        "stds": normal.scale,
        "logits": dist.mixture_distribution.logits,
        "log_probs": dist.log_prob(batch["actions"]),
    }


def max_diffs(ours: dict, theirs: dict) -> dict[str, float]:
    return {k: (ours[k] - theirs[k]).abs().max().item() for k in theirs}


def assert_matches(ours: dict, theirs: dict) -> None:
    for key in theirs:
        assert ours[key].shape == theirs[key].shape, key
    diffs = max_diffs(ours, theirs)
    # float32 through a ResNet and a transformer: the fixture's machine and this one round apart by
    # up to ~2e-5 (AVX2 against AVX-512 kernels); a wrong map moves these by 1e-2 and more
    assert diffs["tokens"] < 1e-4 and diffs["temporal"] < 1e-4, diffs
    assert diffs["means"] < 1e-4 and diffs["stds"] < 1e-4 and diffs["logits"] < 1e-4, diffs
    rel = ((ours["log_probs"] - theirs["log_probs"]).abs() / theirs["log_probs"].abs().clamp_min(1)).max()
    assert rel < 1e-3, (rel, diffs)


def test_fixture_is_small_and_records_its_origin(fixture):
    assert FIXTURE.stat().st_size < 300 * 1024
    assert fixture["libero_commit"].startswith("8f1084e")
    assert {"torch", "torchvision", "robomimic"} <= set(fixture["versions"])


def test_small_model_matches_libero(fixture):
    entry = fixture["small"]
    policy = build(entry, fixture["seed"])
    assert sum(p.numel() for p in policy.parameters()) == entry["num_parameters"]
    ours = outputs(policy, entry["batch"])
    assert_matches(ours, entry["outputs"])


def test_paper_model_matches_libero(fixture):
    """The paper-size model (text 768, 128x128) on a batch redrawn from the fixture's seed."""
    entry = fixture["paper"]
    policy = build(entry, fixture["seed"])
    assert sum(p.numel() for p in policy.parameters()) == entry["num_parameters"] == 5_383_307
    b, t = entry["batch_shape"]
    make = load_script("make_libero_fixture")
    generator = torch.Generator().manual_seed(fixture["batch_seed"])
    batch = make.draw_batch(generator, b, t, entry["image_size"], entry["text_dim"])
    assert state_fingerprint(batch) == entry["batch_fingerprint"], f"batch draw changed: {REGENERATE}"
    assert_matches(outputs(policy, batch), entry["outputs"])


def test_paper_key_set_is_libero_s(fixture):
    entry = fixture["paper"]
    config = policy_config_from_libero(entry["libero_cfg"], image_size=128)
    assert (config.text_dim, config.embed_dim, config.num_layers, config.gmm_hidden) == (768, 64, 4, 1024)
    policy = ResNetTPolicy(config)
    mapping = libero_key_map(policy)
    ours = policy.state_dict()
    assert len(entry["shapes"]) == entry["num_keys"] == 213
    # every key but the 4 spatial-softmax grids, inv_freq and the 2 proprio_mlp aliases is loaded
    assert len(mapping) == len(ours) == 206
    for libero_key, our_key in mapping.items():
        assert list(ours[our_key].shape) == entry["shapes"][libero_key], libero_key
    assert sorted(set(entry["shapes"]) - set(mapping)) == sorted(
        [f"encoders.{i}.projection_layer.spatial_softmax.pos_{a}" for i in (0, 1) for a in "xy"]
        + ["temporal_position_encoding_fn.inv_freq"]
        + [f"extra_encoder.proprio_mlp.0.{p}" for p in ("weight", "bias")]
    )


def test_loaded_values_land_where_the_map_says(fixture):
    entry = fixture["small"]
    state = libero_state(entry, fixture["seed"])
    policy = build(entry, fixture["seed"])
    ours = policy.state_dict()
    for libero_key, our_key in libero_key_map(policy).items():
        assert torch.equal(ours[our_key], state[libero_key]), libero_key
    assert torch.equal(
        policy.image_encoders["eye_in_hand"].films[3].proj.weight, state["encoders.1.lang_proj4.weight"]
    )
    assert torch.equal(policy.gripper_encoder[0].weight, state["extra_encoder.proprio_mlp.0.weight"])


@pytest.mark.parametrize("break_it", ["swap_cameras", "swap_keypoint_axes"])
def test_fixture_detects_a_broken_map(fixture, break_it):
    """The comparison is sensitive: a camera swap or the other keypoint convention fails it."""
    entry = fixture["small"]
    state = libero_state(entry, fixture["seed"])
    policy = ResNetTPolicy(policy_config_from_libero(entry["libero_cfg"], image_size=entry["image_size"]))
    if break_it == "swap_cameras":
        swap = {"encoders.0.": "encoders.1.", "encoders.1.": "encoders.0."}
        state = {
            next((swap[p] + k[len(p) :] for p in swap if k.startswith(p)), k): v for k, v in state.items()
        }
    load_libero_state_dict(policy, state)
    if break_it == "swap_keypoint_axes":
        for encoder in policy.image_encoders.values():
            sm = encoder.spatial_softmax
            sm.pos_x, sm.pos_y = sm.pos_y.clone(), sm.pos_x.clone()
    diffs = max_diffs(outputs(policy.eval(), entry["batch"]), entry["outputs"])
    assert diffs["tokens"] > 1e-2 and diffs["log_probs"] > 1e-2, diffs


@pytest.fixture
def small_state(fixture):
    return libero_state(fixture["small"], fixture["seed"])


@pytest.fixture
def small_policy(fixture):
    entry = fixture["small"]
    return ResNetTPolicy(policy_config_from_libero(entry["libero_cfg"], image_size=entry["image_size"]))


def refused(policy, state, *needles):
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(ValueError) as info:
        load_libero_state_dict(policy, state)
    for needle in needles:
        assert needle in str(info.value), str(info.value)
    after = policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "a refused state dict changed the policy"


def test_refuses_a_missing_key(small_policy, small_state):
    del small_state["policy_head.logstd_layer.bias"]
    refused(small_policy, small_state, "missing", "policy_head.logstd_layer.bias")


def test_refuses_an_unexpected_key(small_policy, small_state):
    small_state["temporal_position_encoding_fn.factor"] = torch.ones(1)
    refused(small_policy, small_state, "unexpected", "temporal_position_encoding_fn.factor")


def test_refuses_a_misshaped_key(small_policy, small_state):
    small_state["encoders.1.lang_proj2.weight"] = torch.zeros(128, 9)
    refused(small_policy, small_state, "mis-shaped", "encoders.1.lang_proj2.weight", "(128, 9)", "(128, 8)")


def test_refuses_a_different_grid_or_alias(small_policy, small_state):
    bad = dict(small_state)
    key = "encoders.0.projection_layer.spatial_softmax.pos_x"
    bad[key] = bad[key].flip(-1)
    refused(small_policy, bad, key, "differs")
    bad = dict(small_state)
    bad["extra_encoder.proprio_mlp.0.bias"] = bad["extra_encoder.proprio_mlp.0.bias"] + 1
    refused(small_policy, bad, "extra_encoder.proprio_mlp.0.bias", "extra_encoder.encoders.1.0.bias")


def test_refuses_a_checkpoint_dict_and_other_sizes(fixture, small_policy, small_state):
    refused(small_policy, {"state_dict": small_state, "cfg": None}, "checkpoint['state_dict']")
    paper = libero_state(fixture["paper"], fixture["seed"])
    refused(small_policy, paper, "mis-shaped", "unexpected", "temporal_transformer.layers.3")


def test_unsupported_libero_configs_are_refused(fixture):
    cfg = fixture["small"]["libero_cfg"]
    bad = {**cfg, "policy": {**cfg["policy"], "extra_num_layers": 1}}
    with pytest.raises(ValueError, match="extra_num_layers"):
        policy_config_from_libero(bad, image_size=32)
    head = cfg["policy"]["policy_head"]
    bad = {**cfg, "policy": {**cfg["policy"], "policy_head": {**head, "network": "DeterministicHead"}}}
    with pytest.raises(ValueError, match="policy_head.network"):
        policy_config_from_libero(bad, image_size=32)


def test_seeded_state_dict_rule():
    shapes = {
        "a.weight": (4, 3, 2, 2),
        "a.bias": (4,),
        "bn.weight": (4,),
        "bn.running_mean": (4,),
        "bn.running_var": (4,),
        "bn.num_batches_tracked": (),
        "sm.pos_x": (1, 4),
        "extra_encoder.encoders.0.0.weight": (5, 7),
        "extra_encoder.encoders.1.0.weight": (5, 2),
        "extra_encoder.proprio_mlp.0.weight": (5, 2),
    }
    one, two = seeded_state_dict(shapes, 3), seeded_state_dict(shapes, 3)
    assert set(one) == set(shapes) - {"sm.pos_x"}
    assert all(torch.equal(one[k], two[k]) for k in one)
    assert not torch.equal(one["a.weight"], seeded_state_dict(shapes, 4)["a.weight"])
    assert torch.equal(one["extra_encoder.proprio_mlp.0.weight"], one["extra_encoder.encoders.1.0.weight"])
    assert one["bn.num_batches_tracked"].dtype == torch.int64 and one["bn.num_batches_tracked"] == 0
    assert ((one["bn.running_var"] >= 0.5) & (one["bn.running_var"] < 1.5)).all()
    with pytest.raises(ValueError, match="no rule"):
        seeded_state_dict({"x.scale": (2,)}, 0)
