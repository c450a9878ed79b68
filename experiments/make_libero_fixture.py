"""Write tests/fixtures/libero_resnet_t.pt: outputs of LIBERO's own BCTransformerPolicy on seeded weights.

    /path/to/ref/python experiments/make_libero_fixture.py --libero /path/to/LIBERO [--out FILE]

Run it with a Python that has what LIBERO's model code imports (torch, torchvision, robomimic 0.2.0
with --no-deps plus tqdm/termcolor/matplotlib for its imports, einops, easydict, numpy, pyyaml),
not with the project's venv; ``--libero`` is a LIBERO source tree (``git archive`` of
Lifelong-Robot-Learning/LIBERO; only ``libero/lifelong`` and ``libero/configs`` are used). Nothing
of LIBERO is copied: its modules are imported from that path, and the weights come from
``spread.models.libero_compat.seeded_state_dict`` (imported from this checkout's src/).

The policy is built from LIBERO's yaml configs (``configs/policy/bc_transformer_policy.yaml`` and
the defaults it names) with small sizes (``SMALL``), filled with ``seeded_state_dict`` and run in
eval mode on a stored random batch: the fixture keeps the five tokens of ``spatial_encode``, the
token-0 output of ``temporal_encode``, the mixture's parameters and ``log_prob(actions)``. It also
keeps the key -> shape list, fixed buffers and parameter count of the paper-size model (text 768,
128x128 images) and that model's outputs on a batch drawn from a seed (stored as a fingerprint).
tests/test_libero_compat.py checks ResNetTPolicy against all of it.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import warnings
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "tests" / "fixtures" / "libero_resnet_t.pt"
# The LIBERO commit the stored fixture was made from (used when --libero is not a git checkout).
LIBERO_COMMIT = "8f1084e3132a39270c3a13ebe37270a43ece2a01"

# Overrides of LIBERO's bc_transformer_policy defaults for the small fixture model.
SMALL = {
    "image_size": 32,
    "text_dim": 8,
    "policy": {
        "embed_size": 16,
        "transformer_num_layers": 2,
        "transformer_num_heads": 2,
        "transformer_head_output_size": 8,
        "transformer_mlp_hidden_size": 32,
        "language_encoder": {"network_kwargs": {"hidden_size": 16, "num_layers": 2}},
        "policy_head": {"network_kwargs": {"hidden_size": 32, "num_layers": 2, "num_modes": 5}},
    },
}
PAPER = {"image_size": 128, "text_dim": 768, "policy": {}}


def merge(base: dict, overrides: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) else value
    return out


def libero_cfg(libero: Path, sizes: dict) -> dict:
    """LIBERO's policy and data configs (yaml, defaults resolved as hydra would) with ``sizes`` applied."""
    import yaml

    root = libero / "libero" / "configs"
    policy = yaml.safe_load((root / "policy" / "bc_transformer_policy.yaml").read_text())
    for entry in policy.pop("defaults"):
        ((target, filename),) = entry.items()
        group, _, name = target.partition("@")
        policy[name or group] = yaml.safe_load((root / "policy" / group / filename).read_text())
    policy = merge(policy, sizes["policy"])
    policy["language_encoder"]["network_kwargs"]["input_size"] = sizes["text_dim"]
    data = yaml.safe_load((root / "data" / "default.yaml").read_text())
    return {"device": "cpu", "policy": policy, "data": data}


def shape_meta(image_size: int) -> dict:
    image = (3, image_size, image_size)
    # rgb keys first, in LIBERO's obs.modality order: the encoders list follows this dict's order.
    shapes = {"agentview_rgb": image, "eye_in_hand_rgb": image, "gripper_states": (2,), "joint_states": (7,)}
    return {"all_shapes": shapes, "ac_dim": 7}


def build(libero: Path, sizes: dict):
    from easydict import EasyDict
    from libero.lifelong.models.bc_transformer_policy import BCTransformerPolicy

    cfg = libero_cfg(libero, sizes)
    with warnings.catch_warnings():  # torchvision's `pretrained` and meshgrid's indexing warnings
        warnings.simplefilter("ignore", UserWarning)
        model = BCTransformerPolicy(EasyDict(copy.deepcopy(cfg)), shape_meta(sizes["image_size"]))
    return model.eval(), cfg


def fill(model, seed: int) -> dict[str, list[int]]:
    """Load ``seeded_state_dict`` into a LIBERO model; return its key -> shape list."""
    from spread.models.libero_compat import FIXED_BUFFER_SUFFIXES, seeded_state_dict

    shapes = {key: list(value.shape) for key, value in model.state_dict().items()}
    drawn = seeded_state_dict(shapes, seed)
    missing, unexpected = model.load_state_dict(drawn, strict=False)
    assert not unexpected, unexpected
    assert all(key.endswith(FIXED_BUFFER_SUFFIXES) for key in missing), missing
    return shapes


def fixed_buffers(model) -> dict[str, torch.Tensor]:
    from spread.models.libero_compat import FIXED_BUFFER_SUFFIXES

    return {k: v.clone() for k, v in model.state_dict().items() if k.endswith(FIXED_BUFFER_SUFFIXES)}


def draw_batch(generator: torch.Generator, b: int, t: int, image_size: int, text_dim: int) -> dict:
    """The batch in our layout (flat dict), drawn in a fixed order from ``generator``."""
    s = image_size
    return {
        "agentview_rgb": torch.rand(b, t, 3, s, s, generator=generator),
        "eye_in_hand_rgb": torch.rand(b, t, 3, s, s, generator=generator),
        "joint_states": torch.randn(b, t, 7, generator=generator),
        "gripper_states": torch.randn(b, t, 2, generator=generator),
        "task_emb": torch.randn(b, text_dim, generator=generator),
        "actions": torch.rand(b, t, 7, generator=generator) * 1.8 - 0.9,
    }


@torch.no_grad()
def run(model, batch: dict) -> dict[str, torch.Tensor]:
    obs = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states")
    data = {"obs": {key: batch[key] for key in obs}, "task_emb": batch["task_emb"]}
    tokens = model.spatial_encode(data)  # (B, T, 5, E): language, joint, gripper, agentview, eye_in_hand
    temporal = model.temporal_encode(tokens)  # (B, T, E)
    dist = model(data)
    normal = dist.component_distribution.base_dist
    return {
        "tokens": tokens,
        "temporal": temporal,
        "means": normal.loc,
        "stds": normal.scale,
        "logits": dist.mixture_distribution.logits,
        "log_probs": dist.log_prob(batch["actions"]),
    }


def libero_commit(libero: Path, given: str) -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(libero), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return given


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--libero", type=Path, required=True, help="LIBERO source tree")
    parser.add_argument("--libero-commit", default=LIBERO_COMMIT, help="recorded if --libero has no .git")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--seed", type=int, default=0, help="weights seed; batches use seed + 1")
    args = parser.parse_args(argv)
    sys.path[:0] = [str(args.libero.resolve()), str(REPO / "src")]
    torch.set_num_threads(1)

    import robomimic
    import torchvision

    from spread.models.libero_compat import state_fingerprint

    fixture: dict = {
        "format": 1,
        "libero_commit": libero_commit(args.libero, args.libero_commit),
        "versions": {
            "torch": str(torch.__version__),
            "torchvision": str(torchvision.__version__),
            "robomimic": str(robomimic.__version__),
            "python": sys.version.split()[0],
        },
        "seed": args.seed,
        "batch_seed": args.seed + 1,
    }
    for name, sizes, (b, t), keep_batch in (("small", SMALL, (2, 3), True), ("paper", PAPER, (1, 2), False)):
        model, cfg = build(args.libero, sizes)
        shapes = fill(model, args.seed)
        batch = draw_batch(
            torch.Generator().manual_seed(args.seed + 1), b, t, sizes["image_size"], sizes["text_dim"]
        )
        entry = {
            "libero_cfg": json.loads(json.dumps(cfg)),
            "image_size": sizes["image_size"],
            "text_dim": sizes["text_dim"],
            "batch_shape": [b, t],
            "shapes": shapes,
            "num_keys": len(shapes),
            "num_parameters": sum(p.numel() for p in model.parameters()),
            "fixed_buffers": fixed_buffers(model),
            "weights_fingerprint": state_fingerprint(model.state_dict()),
            "batch_fingerprint": state_fingerprint(batch),
            "outputs": run(model, batch),
        }
        if keep_batch:
            entry["batch"] = batch
        fixture[name] = entry
        print(
            f"{name}: {entry['num_keys']} keys, {entry['num_parameters']:,} parameters, "
            f"log_probs {entry['outputs']['log_probs'].flatten().tolist()}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(fixture, args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
