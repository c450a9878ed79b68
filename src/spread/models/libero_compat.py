"""Load the weights of LIBERO's ``BCTransformerPolicy`` ("ResNet-T") into :class:`ResNetTPolicy`.

``ResNetTPolicy`` has LIBERO's structure module for module; only the names differ. A LIBERO
checkpoint (``torch.load(path)["state_dict"]``, as ``libero.lifelong.utils.torch_save_model``
writes it) loads with::

    policy = ResNetTPolicy(PolicyConfig.paper(joint_dim=7, gripper_dim=2, text_dim=768))
    load_libero_state_dict(policy, torch.load(path, map_location="cpu")["state_dict"])

LIBERO's state dict has 7 entries more than ours, none of them loaded:

- ``encoders.N.projection_layer.spatial_softmax.pos_x`` / ``pos_y`` and
  ``temporal_position_encoding_fn.inv_freq``: fixed grids LIBERO registers as buffers. They are
  compared with ours (``FIXED_BUFFER_ATOL``) and refused if they differ.
- ``extra_encoder.proprio_mlp.*``: ``ExtraModalityTokens`` keeps its last proprio MLP (the gripper's)
  as an attribute, so the same tensors appear a second time under that name. They must equal
  ``extra_encoder.encoders.<last>.*``.

LIBERO's ``encoders`` list follows its shape_meta's rgb keys, ``agentview_rgb`` then
``eye_in_hand_rgb`` (``CAMERAS``); ``extra_encoder.encoders`` is joint then gripper. Everything
else is checked strictly: a missing, unexpected or mis-shaped key raises ``ValueError`` naming it.
The equality of outputs is tested against a fixture made by LIBERO's own code
(``experiments/make_libero_fixture.py``, ``tests/test_libero_compat.py``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import torch

from spread.models.policy import CAMERAS, PolicyConfig, ResNetTPolicy

# Fixed buffers of LIBERO's state dict (compared with ours, never loaded), by key suffix.
FIXED_BUFFER_SUFFIXES = (".pos_x", ".pos_y", ".inv_freq")
FIXED_BUFFER_ATOL = 1e-6
# ``ExtraModalityTokens.proprio_mlp``: an alias of the last of ``extra_encoder.encoders``.
PROPRIO_ALIAS = "extra_encoder.proprio_mlp."
_EXTRA_RE = re.compile(r"^extra_encoder\.encoders\.(\d+)\.(.*)$")

_CAMERA_INDEX = {cam: index for index, cam in enumerate(CAMERAS)}

# (our key pattern, LIBERO replacement), tried in order; the first match wins.
_RULES: tuple[tuple[str, str], ...] = (
    (r"^stem\.(.*)$", r"resnet18_base.\1"),
    (r"^blocks\.(\d)\.shortcut\.(.*)$", r"block_{\1}.downsample.\2"),
    (r"^blocks\.(\d)\.(.*)$", r"block_{\1}.\2"),
    (r"^films\.(\d)\.proj\.(.*)$", r"lang_proj{\1}.\2"),
    (r"^spatial_softmax\.keypoint_conv\.(.*)$", r"projection_layer.spatial_softmax._spatial_conv.\1"),
    (r"^projection\.(.*)$", r"projection_layer.projection.\1"),
)
_TOP_RULES: tuple[tuple[str, str], ...] = (
    (r"^language_encoder\.(.*)$", r"language_encoder.projection.\1"),
    (r"^joint_encoder\.(.*)$", r"extra_encoder.encoders.0.\1"),
    (r"^gripper_encoder\.(.*)$", r"extra_encoder.encoders.1.\1"),
    (r"^layers\.(\d+)\.attn_norm\.(.*)$", r"temporal_transformer.layers.\1.0.norm.\2"),
    (r"^layers\.(\d+)\.qkv\.(.*)$", r"temporal_transformer.layers.\1.1.qkv.\2"),
    (r"^layers\.(\d+)\.attn_out\.(.*)$", r"temporal_transformer.layers.\1.1.output_layer.\2"),
    (r"^layers\.(\d+)\.mlp_norm\.(.*)$", r"temporal_transformer.layers.\1.2.norm.\2"),
    (r"^layers\.(\d+)\.mlp\.(.*)$", r"temporal_transformer.layers.\1.3.net.\2"),
    (r"^head\.shared\.(.*)$", r"policy_head.share.\1"),
    (r"^head\.scale_layer\.(.*)$", r"policy_head.logstd_layer.\1"),
    (r"^head\.(mean_layer|logits_layer)\.(.*)$", r"policy_head.\1.\2"),
)


def _apply(rules: tuple[tuple[str, str], ...], key: str) -> str | None:
    for pattern, replacement in rules:
        match = re.match(pattern, key)
        if match:
            # LIBERO numbers its BasicBlocks and FiLM projections from 1: block_{i} -> block_{i+1}.
            out = match.expand(replacement)
            return re.sub(r"\{(\d+)\}", lambda m: str(int(m.group(1)) + 1), out)
    return None


def _check_supported(policy: ResNetTPolicy) -> None:
    c = policy.config
    if c.extra_layers != 0:
        # LIBERO's ExtraModalityTokens MLP has no ReLU after its first layer; ours does.
        raise ValueError(
            f"LIBERO weights need PolicyConfig.extra_layers=0 (LIBERO's default), got {c.extra_layers}: "
            "LIBERO's deeper proprio MLPs place their ReLUs differently"
        )
    if c.embed_dim % 2:
        raise ValueError(f"LIBERO weights need an even embed_dim, got {c.embed_dim}")


def policy_config_from_libero(
    cfg: Mapping[str, Any], image_size: int, joint_dim: int = 7, gripper_dim: int = 2, action_dim: int = 7
) -> PolicyConfig:
    """Our ``PolicyConfig`` for a LIBERO config (``cfg`` with ``policy`` and ``data``, as hydra builds it).

    Refuses (``ValueError``) the LIBERO choices ResNet-T does not implement: another image encoder,
    language encoder, head or position encoding, ``remove_layer_num != 4``, ``no_stride``, a learnt
    position-encoding factor, an ``exp`` scale activation, ``ee`` states or deeper proprio MLPs.
    """
    p, data = cfg["policy"], cfg["data"]
    image, lang = p["image_encoder"], p["language_encoder"]
    head, pos = p["policy_head"], p["temporal_position_encoding"]
    checks = {
        "image_encoder.network": (image["network"], "ResnetEncoder"),
        "image_encoder.remove_layer_num": (image["network_kwargs"].get("remove_layer_num"), 4),
        "image_encoder.no_stride": (bool(image["network_kwargs"].get("no_stride", False)), False),
        "language_encoder.network": (lang["network"], "MLPEncoder"),
        "policy_head.network": (head["network"], "GMMHead"),
        "policy_head.activation": (head["network_kwargs"].get("activation", "softplus"), "softplus"),
        "temporal_position_encoding.network": (pos["network"], "SinusoidalPositionEncoding"),
        "temporal_position_encoding.factor_ratio": (pos["network_kwargs"].get("factor_ratio"), None),
        "data.use_joint": (bool(data["use_joint"]), True),
        "data.use_gripper": (bool(data["use_gripper"]), True),
        "data.use_ee": (bool(data["use_ee"]), False),
        "extra_num_layers": (p["extra_num_layers"], 0),
    }
    wrong = [f"{name}={got!r} (need {want!r})" for name, (got, want) in checks.items() if got != want]
    if wrong:
        raise ValueError("LIBERO config not supported by ResNetTPolicy: " + ", ".join(wrong))
    return PolicyConfig(
        joint_dim=joint_dim,
        gripper_dim=gripper_dim,
        text_dim=int(lang["network_kwargs"]["input_size"]),
        image_size=int(image_size),
        action_dim=action_dim,
        embed_dim=int(p["embed_size"]),
        film=image["network_kwargs"].get("language_fusion", "film") != "none",
        language_layers=int(lang["network_kwargs"]["num_layers"]),
        language_hidden=int(lang["network_kwargs"]["hidden_size"]),
        extra_layers=0,
        extra_hidden=int(p["extra_hidden_size"]),
        num_layers=int(p["transformer_num_layers"]),
        num_heads=int(p["transformer_num_heads"]),
        head_dim=int(p["transformer_head_output_size"]),
        mlp_dim=int(p["transformer_mlp_hidden_size"]),
        dropout=float(p["transformer_dropout"]),
        gmm_modes=int(head["network_kwargs"]["num_modes"]),
        gmm_hidden=int(head["network_kwargs"]["hidden_size"]),
        gmm_layers=int(head["network_kwargs"]["num_layers"]),
        gmm_min_std=float(head["network_kwargs"]["min_std"]),
        seq_len=int(p["transformer_max_seq_len"]),
        pos_inv_freq_factor=float(pos["network_kwargs"]["inv_freq_factor"]),
        eval_noise="low" if head["network_kwargs"].get("low_eval_noise", False) else "full",
    )


def libero_key_map(policy: ResNetTPolicy) -> dict[str, str]:
    """``{LIBERO key: our key}`` for every entry of ``policy.state_dict()`` (all are loaded)."""
    _check_supported(policy)
    mapping: dict[str, str] = {}
    for ours in policy.state_dict():
        libero = None
        if ours.startswith("image_encoders."):
            _, cam, rest = ours.split(".", 2)
            inner = _apply(_RULES, rest)
            if inner is not None and cam in _CAMERA_INDEX:
                libero = f"encoders.{_CAMERA_INDEX[cam]}.{inner}"
        else:
            libero = _apply(_TOP_RULES, ours)
        if libero is None:
            raise ValueError(f"no LIBERO name for our parameter {ours!r} (libero_compat is out of date)")
        if libero in mapping:
            raise ValueError(f"LIBERO key {libero!r} mapped twice ({mapping[libero]!r}, {ours!r})")
        mapping[libero] = ours
    return mapping


def _fixed_buffers(policy: ResNetTPolicy) -> dict[str, torch.Tensor]:
    """Our values of LIBERO's fixed buffers, under LIBERO's keys and in LIBERO's shapes."""
    out = {}
    for cam in CAMERAS:
        softmax = policy.image_encoders[cam].spatial_softmax
        prefix = f"encoders.{_CAMERA_INDEX[cam]}.projection_layer.spatial_softmax."
        out[prefix + "pos_x"] = softmax.pos_x.reshape(1, -1)
        out[prefix + "pos_y"] = softmax.pos_y.reshape(1, -1)
    out["temporal_position_encoding_fn.inv_freq"] = policy.time_encoding.inv_freq
    return out


def _unused_keypoint_convs(policy: ResNetTPolicy) -> dict[str, tuple]:
    """LIBERO always builds ``_spatial_conv`` but skips it when keypoints == channels; we do not build it."""
    out = {}
    for cam in CAMERAS:
        encoder = policy.image_encoders[cam]
        if isinstance(encoder.spatial_softmax.keypoint_conv, torch.nn.Identity):
            prefix = f"encoders.{_CAMERA_INDEX[cam]}.projection_layer.spatial_softmax._spatial_conv."
            k, c = encoder.spatial_softmax.num_keypoints, encoder.feature_shape[0]
            out[prefix + "weight"] = (k, c, 1, 1)
            out[prefix + "bias"] = (k,)
    return out


def _listing(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_libero_state_dict(policy: ResNetTPolicy, state: Mapping[str, torch.Tensor]) -> None:
    """Load a ``BCTransformerPolicy`` state dict into ``policy`` (strict; see the module doc).

    Raises ``ValueError`` naming every missing, unexpected or mis-shaped key, a fixed buffer whose
    values differ from ours, or a ``proprio_mlp`` alias that differs from the encoder it aliases.
    Nothing is loaded unless everything checks.
    """
    if not isinstance(state, Mapping):
        raise ValueError(f"expected a state dict (a mapping of tensors), got {type(state).__name__}")
    if "state_dict" in state and not isinstance(state["state_dict"], torch.Tensor):
        raise ValueError("got a LIBERO checkpoint dict: pass checkpoint['state_dict']")
    mapping = libero_key_map(policy)
    ours = policy.state_dict()
    fixed = _fixed_buffers(policy)
    ignored = _unused_keypoint_convs(policy)
    extra_keys = [key for key in mapping if _EXTRA_RE.match(key)]
    last_extra = max(int(_EXTRA_RE.match(key).group(1)) for key in extra_keys)
    aliases = {
        PROPRIO_ALIAS + m.group(2): key
        for key in extra_keys
        if (m := _EXTRA_RE.match(key)) and int(m.group(1)) == last_extra
    }

    expected_shapes = {key: tuple(ours[ours_key].shape) for key, ours_key in mapping.items()}
    expected_shapes.update({key: tuple(value.shape) for key, value in fixed.items()})
    expected_shapes.update({alias: expected_shapes[target] for alias, target in aliases.items()})
    expected_shapes.update(ignored)

    missing = sorted(set(expected_shapes) - set(state))
    unexpected = sorted(set(state) - set(expected_shapes))
    not_tensor = sorted(
        k for k in set(state) & set(expected_shapes) if not isinstance(state[k], torch.Tensor)
    )
    misshaped = sorted(
        f"{k}: got {tuple(state[k].shape)}, expected {expected_shapes[k]}"
        for k in set(state) & set(expected_shapes)
        if isinstance(state[k], torch.Tensor) and tuple(state[k].shape) != expected_shapes[k]
    )
    problems = []
    if missing:
        problems.append(f"missing LIBERO key(s): {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected key(s): {_listing(unexpected)}")
    if not_tensor:
        problems.append(f"non-tensor value(s): {_listing(not_tensor)}")
    if misshaped:
        problems.append(f"mis-shaped key(s): {_listing(misshaped)}")
    if problems:
        raise ValueError(
            "not a state dict of LIBERO's BCTransformerPolicy for this PolicyConfig: " + "; ".join(problems)
        )

    for key, value in fixed.items():
        theirs = state[key].detach().to("cpu", torch.float64)
        diff = (theirs - value.detach().to("cpu", torch.float64)).abs().max().item()
        if not diff <= FIXED_BUFFER_ATOL:
            raise ValueError(
                f"LIBERO buffer {key!r} differs from ours by {diff:.3g} (> {FIXED_BUFFER_ATOL}): "
                "a different spatial-softmax grid or position encoding"
            )
    for alias, target in aliases.items():
        if not torch.equal(state[alias].detach().cpu(), state[target].detach().cpu()):
            raise ValueError(f"{alias!r} must alias {target!r} (LIBERO shares them) but their values differ")

    converted = {ours_key: state[libero_key] for libero_key, ours_key in mapping.items()}
    policy.load_state_dict(converted, strict=True)


def seeded_state_dict(shapes: Mapping[str, tuple[int, ...]], seed: int) -> dict[str, torch.Tensor]:
    """Deterministic LIBERO-keyed weights, so that a test fixture need not store them.

    The rule (float32, one ``torch.Generator().manual_seed(seed)``, keys in sorted order):

    - keys ending in ``.pos_x``, ``.pos_y``, ``.inv_freq`` (fixed buffers) are left out, draw nothing;
    - ``extra_encoder.proprio_mlp.*`` (LIBERO's alias) draws nothing and gets a copy of
      ``extra_encoder.encoders.<last>.*``;
    - ``*.num_batches_tracked``: ``0`` (int64), draws nothing;
    - ``*.running_mean``: ``0.1 * randn``; ``*.running_var``: ``uniform[0.5, 1.5)``;
    - other 1-D ``*.weight`` (BatchNorm / LayerNorm scales): ``1 + 0.1 * randn``;
    - ``*.bias``: ``0.1 * randn``;
    - other ``*.weight``: ``randn * gain / sqrt(fan_in)`` with ``fan_in = prod(shape[1:])`` and
      ``gain = sqrt(2)`` for conv kernels (4-D), 1 otherwise; this keeps activations O(1) so that
      every layer's output depends visibly on its input (a good test, not a good policy).
    """
    generator = torch.Generator().manual_seed(int(seed))
    out: dict[str, torch.Tensor] = {}
    aliases = []
    for key in sorted(shapes):
        shape = tuple(int(s) for s in shapes[key])
        if key.endswith(FIXED_BUFFER_SUFFIXES):
            continue
        if key.startswith(PROPRIO_ALIAS):
            aliases.append(key)
            continue
        if key.endswith(".num_batches_tracked"):
            out[key] = torch.zeros(shape, dtype=torch.int64)
        elif key.endswith(".running_mean"):
            out[key] = 0.1 * torch.randn(shape, generator=generator)
        elif key.endswith(".running_var"):
            out[key] = 0.5 + torch.rand(shape, generator=generator)
        elif key.endswith(".weight") and len(shape) == 1:
            out[key] = 1.0 + 0.1 * torch.randn(shape, generator=generator)
        elif key.endswith(".bias"):
            out[key] = 0.1 * torch.randn(shape, generator=generator)
        elif key.endswith(".weight"):
            gain = math.sqrt(2.0) if len(shape) == 4 else 1.0
            out[key] = torch.randn(shape, generator=generator) * (gain / math.sqrt(math.prod(shape[1:])))
        else:
            raise ValueError(f"seeded_state_dict has no rule for key {key!r}")
    if aliases:
        indices = [int(m.group(1)) for key in out if (m := _EXTRA_RE.match(key))]
        if not indices:
            raise ValueError("extra_encoder.proprio_mlp.* given without extra_encoder.encoders.*")
        for key in aliases:
            target = f"extra_encoder.encoders.{max(indices)}.{key[len(PROPRIO_ALIAS) :]}"
            if target not in out:
                raise ValueError(f"{key!r} aliases {target!r}, which is not among the shapes")
            out[key] = out[target].clone()
    return out


def state_fingerprint(state: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the keys (sorted) and raw bytes of ``state``: detects a changed random stream."""
    import hashlib

    digest = hashlib.sha256()
    for key in sorted(state):
        tensor = state[key].detach().cpu().contiguous()
        digest.update(key.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()
