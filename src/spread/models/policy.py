"""ResNet-T: LIBERO's ``BCTransformerPolicy`` (FiLM ResNet image tokens + temporal transformer + GMM).

Per time step the policy builds five tokens ``[language, joint, gripper, agentview, eye_in_hand]``
of size ``embed_dim``, adds a sinusoidal encoding of the step index, runs a transformer that is
causal over time steps (the tokens of one step see each other and every earlier step), and reads
the action distribution off token 0 of each step. See docs/policy.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import distributions as D
from torch import nn

from spread.models.gmm import Generators, GMMHead, mlp, sample_gmm
from spread.models.policy_folder import StandAlonePolicy
from spread.models.resnet import FiLMResNetEncoder

MODALITIES = ("agentview", "eye_in_hand", "language", "joint", "gripper")
CAMERAS = ("agentview", "eye_in_hand")
# Order of the tokens of one step, as in LIBERO (language first: the action is read there).
TOKEN_ORDER = ("language", "joint", "gripper", "agentview", "eye_in_hand")
EVAL_NOISE_CHOICES = ("full", "low")


class PolicyBatchError(ValueError):
    """A batch given to the policy lacks a key or has the wrong shape, dtype or values."""


@dataclass
class PolicyConfig:
    """Every size of ResNet-T. Input sizes (joint_dim ... action_dim) come from the data."""

    joint_dim: int
    gripper_dim: int
    text_dim: int
    image_size: int
    action_dim: int = 7
    embed_dim: int = 64
    trunk_widths: tuple[int, int] = (64, 128)
    film: bool = True
    language_layers: int = 1
    language_hidden: int = 128
    extra_layers: int = 0
    extra_hidden: int = 128
    num_layers: int = 4
    num_heads: int = 6
    head_dim: int = 64
    mlp_dim: int = 256
    dropout: float = 0.1
    gmm_modes: int = 5
    gmm_hidden: int = 1024
    gmm_layers: int = 2
    gmm_min_std: float = 1e-4
    seq_len: int = 10
    pos_inv_freq_factor: float = 10.0
    eval_noise: str = "full"
    preset: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        self.trunk_widths = tuple(int(w) for w in self.trunk_widths)
        positive = (
            "joint_dim gripper_dim text_dim image_size action_dim embed_dim language_layers "
            "language_hidden extra_hidden num_layers num_heads head_dim mlp_dim gmm_modes gmm_hidden seq_len"
        ).split()
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"PolicyConfig.{name} must be a positive integer, got {value!r}")
        for name in ("extra_layers", "gmm_layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"PolicyConfig.{name} must be a non-negative integer, got {value!r}")
        if len(self.trunk_widths) != 2 or min(self.trunk_widths) < 1:
            raise ValueError(
                f"PolicyConfig.trunk_widths must be two positive channel counts, got {self.trunk_widths}"
            )
        if self.embed_dim % 2:
            raise ValueError(
                f"PolicyConfig.embed_dim must be even (embed/2 spatial keypoints), got {self.embed_dim}"
            )
        if self.image_size < 8:
            raise ValueError(
                f"PolicyConfig.image_size must be >= 8 (the trunk downsamples 8x), got {self.image_size}"
            )
        if not isinstance(self.film, bool):
            raise ValueError(f"PolicyConfig.film must be True or False, got {self.film!r}")
        for name in ("dropout", "gmm_min_std", "pos_inv_freq_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"PolicyConfig.{name} must be a number, got {value!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"PolicyConfig.dropout must be in [0, 1), got {self.dropout}")
        if not (self.gmm_min_std > 0 and math.isfinite(self.gmm_min_std)):
            raise ValueError(f"PolicyConfig.gmm_min_std must be a positive number, got {self.gmm_min_std}")
        if not (self.pos_inv_freq_factor > 1 and math.isfinite(self.pos_inv_freq_factor)):
            raise ValueError(f"PolicyConfig.pos_inv_freq_factor must be > 1, got {self.pos_inv_freq_factor}")
        if self.eval_noise not in EVAL_NOISE_CHOICES:
            raise ValueError(
                f"PolicyConfig.eval_noise must be one of {EVAL_NOISE_CHOICES}, got {self.eval_noise!r}"
            )

    @classmethod
    def paper(cls, joint_dim: int, gripper_dim: int, text_dim: int, image_size: int = 128, **overrides):
        """LIBERO's ``bc_transformer_policy`` sizes (the ResNet-T of the LIBERO and SPREAD papers)."""
        return cls(joint_dim, gripper_dim, text_dim, image_size, **{"preset": "paper", **overrides})

    @classmethod
    def small(cls, joint_dim: int, gripper_dim: int, text_dim: int, image_size: int = 64, **overrides):
        """Same structure, narrow enough for CPU training (see docs/policy.md for its step time)."""
        sizes = dict(
            trunk_widths=(8, 16),
            language_hidden=64,
            extra_hidden=64,
            num_layers=2,
            num_heads=2,
            head_dim=16,
            mlp_dim=64,
            gmm_hidden=128,
            preset="small",
        )
        return cls(joint_dim, gripper_dim, text_dim, image_size, **{**sizes, **overrides})

    @classmethod
    def tiny(cls, joint_dim: int, gripper_dim: int, text_dim: int, image_size: int = 32, **overrides):
        """The same structure at toy width: for smoke runs and tests, which check plumbing, not skill."""
        sizes = dict(
            embed_dim=16,
            trunk_widths=(4, 8),
            language_hidden=16,
            extra_hidden=16,
            num_layers=1,
            num_heads=2,
            head_dim=8,
            mlp_dim=32,
            gmm_hidden=32,
            gmm_modes=2,
            preset="tiny",
        )
        return cls.small(joint_dim, gripper_dim, text_dim, image_size, **{**sizes, **overrides})

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["trunk_widths"] = list(self.trunk_widths)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        check_config_keys(cls, data)
        return cls(**data)


def check_config_keys(cls: type, data: Mapping[str, Any]) -> None:
    """A saved config's keys against its dataclass ``cls``: a ValueError naming the unknown keys, or
    the required ones (no default) it lacks."""
    fields = dataclasses.fields(cls)
    known = {f.name for f in fields}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}; known keys: {sorted(known)}")
    missing = sorted({f.name for f in fields if f.default is dataclasses.MISSING} - set(data))
    if missing:
        raise ValueError(f"{cls.__name__} is missing required keys {missing}")


class PolicyOutput(NamedTuple):
    dist: D.Distribution  # batch shape (N, L), event shape (action_dim,)
    latents: dict[str, torch.Tensor]  # MODALITIES -> (N, L, embed_dim), tokens before the transformer


class SinusoidalTimeEncoding(nn.Module):
    """LIBERO's temporal encoding: ``[sin(t f_i), cos(t f_i)]`` with ``f_i = factor^(-2i/D)``."""

    def __init__(self, dim: int, inv_freq_factor: float):
        super().__init__()
        inv_freq = 1.0 / inv_freq_factor ** (torch.arange(0, dim, 2).float() / dim)
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def forward(self, num_steps: int) -> torch.Tensor:
        angles = torch.arange(num_steps, device=self.inv_freq.device).float()[:, None] * self.inv_freq
        return torch.cat([angles.sin(), angles.cos()], dim=-1)  # (L, D)


def drop_path(x: torch.Tensor, prob: float, training: bool) -> torch.Tensor:
    """Stochastic depth: drop a residual branch for whole samples, rescaling the kept ones."""
    if prob == 0.0 or not training:
        return x
    keep = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(1.0 - prob)
    return x * keep / (1.0 - prob)


class TransformerLayer(nn.Module):
    """Pre-norm block as LIBERO's ``TransformerDecoder`` layer (qkv without bias, GELU MLP).

    LIBERO applies stochastic depth (probability = dropout) to the MLP branch only; kept.
    """

    def __init__(self, dim: int, num_heads: int, head_dim: int, mlp_dim: int, dropout: float):
        super().__init__()
        self.num_heads, self.head_dim, self.dropout = num_heads, head_dim, dropout
        self.attn_norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * num_heads * head_dim, bias=False)
        self.attn_out = nn.Sequential(nn.Linear(num_heads * head_dim, dim), nn.Dropout(dropout))
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(mlp_dim, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        batch, tokens, _ = x.shape
        qkv = self.qkv(self.attn_norm(x)).view(batch, tokens, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, T, head_dim)
        attended = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
        x = x + self.attn_out(attended.transpose(1, 2).reshape(batch, tokens, -1))
        return x + drop_path(self.mlp(self.mlp_norm(x)), self.dropout, self.training)


def step_causal_mask(num_steps: int, tokens_per_step: int, device: torch.device) -> torch.Tensor:
    """Boolean ``(L*M, L*M)`` mask, True where a token may attend: same or earlier time step."""
    step = torch.arange(num_steps, device=device).repeat_interleave(tokens_per_step)
    return step[None, :] <= step[:, None]


class ResNetTPolicy(StandAlonePolicy, nn.Module):
    """The ResNet-T GMM policy. ``policy(batch) -> PolicyOutput``; ``policy.act(batch) -> (N, A)``;
    ``save_pretrained`` / ``from_pretrained``: a folder that stands alone (spread.models.policy_folder)."""

    config_class = PolicyConfig  # what a saved folder's "policy" section is read into

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        c = config
        film_dim = c.text_dim if c.film else 0
        # FiLM is conditioned on the raw frozen sentence embedding, as in LIBERO (langs=task_emb).
        self.image_encoders = nn.ModuleDict(
            {cam: FiLMResNetEncoder(c.image_size, c.embed_dim, film_dim, c.trunk_widths) for cam in CAMERAS}
        )
        self.language_encoder = mlp(
            [c.text_dim] + [c.language_hidden] * (c.language_layers - 1) + [c.embed_dim]
        )
        extra_sizes = [c.extra_hidden] * c.extra_layers
        self.joint_encoder = mlp([c.joint_dim, *extra_sizes, c.embed_dim])
        self.gripper_encoder = mlp([c.gripper_dim, *extra_sizes, c.embed_dim])
        self.time_encoding = SinusoidalTimeEncoding(c.embed_dim, c.pos_inv_freq_factor)
        self.layers = nn.ModuleList(
            TransformerLayer(c.embed_dim, c.num_heads, c.head_dim, c.mlp_dim, c.dropout)
            for _ in range(c.num_layers)
        )
        self.head = GMMHead(c.embed_dim, c.action_dim, c.gmm_modes, c.gmm_hidden, c.gmm_layers, c.gmm_min_std)

    # -- validation ---------------------------------------------------------------------------
    def check_batch(self, batch: Mapping[str, torch.Tensor]) -> tuple[int, int]:
        """Check a batch's keys, shapes, dtypes and values; return ``(N, L)``. Raises PolicyBatchError.

        ``forward`` checks everything but the values, which would cost a host-device
        synchronisation per tensor on a GPU: values are checked where data enters (demo loading,
        the environment's observations). Call this on a batch you build yourself.
        """
        n, length = self._check_layout(batch)
        for key in ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "task_emb"):
            # One pass for both checks: aminmax propagates NaN and exposes infinities.
            lo, hi = (float(v) for v in torch.aminmax(batch[key]))
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise PolicyBatchError(f"batch[{key!r}] contains NaN or infinite values")
            # A wide margin lets augmentation overshoot slightly; 0-255 pixels are caught.
            if key.endswith("_rgb") and (lo < -0.5 or hi > 1.5):
                raise PolicyBatchError(
                    f"batch[{key!r}] must hold pixels in [0, 1] (got range [{lo:.3g}, {hi:.3g}]); "
                    "divide uint8 images by 255"
                )
        return n, length

    def _check_layout(self, batch: Mapping[str, torch.Tensor]) -> tuple[int, int]:
        """Keys, types, dtypes and shapes (no values: nothing here reads the device); ``(N, L)``."""
        c = self.config
        if not isinstance(batch, Mapping):
            raise PolicyBatchError(f"policy batch must be a dict of tensors, got {type(batch).__name__}")
        required = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "task_emb")
        missing = [key for key in required if key not in batch]
        if missing:
            raise PolicyBatchError(f"policy batch is missing key(s) {missing}; it has {sorted(batch)}")
        for key in required:
            if not isinstance(batch[key], torch.Tensor):
                raise PolicyBatchError(
                    f"batch[{key!r}] must be a torch.Tensor, got {type(batch[key]).__name__}"
                )
            if not batch[key].is_floating_point():
                raise PolicyBatchError(f"batch[{key!r}] must be floating point, got {batch[key].dtype}")
        ref = batch["joint_states"]
        if ref.ndim != 3:
            raise PolicyBatchError(
                f"batch['joint_states'] must be (N, L, {c.joint_dim}), got {tuple(ref.shape)}"
            )
        n, length = ref.shape[:2]
        if length < 1 or n < 1:
            raise PolicyBatchError(
                f"batch['joint_states'] has an empty batch or time axis: {tuple(ref.shape)}"
            )
        if length > c.seq_len:
            raise PolicyBatchError(f"sequence length {length} exceeds PolicyConfig.seq_len={c.seq_len}")
        expected = {
            "joint_states": (n, length, c.joint_dim),
            "gripper_states": (n, length, c.gripper_dim),
            "task_emb": (n, c.text_dim),
            "agentview_rgb": (n, length, 3, c.image_size, c.image_size),
            "eye_in_hand_rgb": (n, length, 3, c.image_size, c.image_size),
        }
        for key, shape in expected.items():
            got = tuple(batch[key].shape)
            if got != shape:
                layout = (
                    "(N, E)"
                    if key == "task_emb"
                    else "(N, L, 3, H, W)"
                    if key.endswith("_rgb")
                    else "(N, L, D)"
                )
                raise PolicyBatchError(f"batch[{key!r}] must have shape {shape} {layout}, got {got}")
        return n, length

    # -- forward ------------------------------------------------------------------------------
    def encode_tokens(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-modality tokens ``(N, L, D)`` before the temporal transformer (what SPREAD distils)."""
        n, length = self._check_layout(batch)
        task_emb = batch["task_emb"]
        condition = task_emb.repeat_interleave(length, dim=0)  # one row per image, (N*L, E)
        tokens = {}
        for cam in CAMERAS:
            images = batch[f"{cam}_rgb"].flatten(0, 1)
            tokens[cam] = self.image_encoders[cam](images, condition).view(n, length, -1)
        # contiguous: consumers may view() or modify latents in place
        tokens["language"] = self.language_encoder(task_emb)[:, None, :].expand(n, length, -1).contiguous()
        tokens["joint"] = self.joint_encoder(batch["joint_states"])
        tokens["gripper"] = self.gripper_encoder(batch["gripper_states"])
        return tokens

    def temporal(self, tokens: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Transformer over the stacked tokens; returns the action token of every step ``(N, L, D)``."""
        x = torch.stack([tokens[name] for name in TOKEN_ORDER], dim=2)  # (N, L, M, D)
        n, length, per_step, dim = x.shape
        if length > self.config.seq_len:
            raise PolicyBatchError(
                f"sequence length {length} exceeds PolicyConfig.seq_len={self.config.seq_len}"
            )
        x = x + self.time_encoding(length)[None, :, None, :]
        x = x.reshape(n, length * per_step, dim)
        allowed = step_causal_mask(length, per_step, x.device)
        for layer in self.layers:
            x = layer(x, allowed)
        return x.view(n, length, per_step, dim)[:, :, 0]

    def forward(self, batch: Mapping[str, torch.Tensor]) -> PolicyOutput:
        tokens = self.encode_tokens(batch)
        dist = self.head(self.temporal(tokens))
        return PolicyOutput(dist, {name: tokens[name] for name in MODALITIES})

    def eval_mode(self):
        """``with policy.eval_mode():`` every module in eval mode, each one's own mode after
        (what ``PolicyRunner`` acts in; the module-level ``eval_mode``)."""
        return eval_mode(self)

    @torch.no_grad()
    def act_from_tokens(
        self, tokens: Mapping[str, torch.Tensor], generator: Generators = None
    ) -> torch.Tensor:
        """Action ``(N, A)`` for the last step from cached ``encode_tokens`` output (eval mode).

        Lets a rollout encode each new frame once and keep a window of tokens, as LIBERO's
        ``latent_queue`` does; exact because BatchNorm uses running statistics in eval mode.
        """
        with eval_mode(self):
            action_token = self.temporal(tokens)[:, -1]
            dist = self.head(action_token, low_noise=self.config.eval_noise == "low")
            return sample_gmm(dist, generator)

    @torch.no_grad()
    def act(self, batch: Mapping[str, torch.Tensor], generator: Generators = None) -> torch.Tensor:
        """Action ``(N, A)`` for the last time step, sampled as LIBERO evaluates (see docs/policy.md)."""
        with eval_mode(self):
            return self.act_from_tokens(self.encode_tokens(batch), generator)


@contextlib.contextmanager
def eval_mode(module: nn.Module):
    """Every submodule of ``module`` in eval mode inside the block, each one's own mode after it.

    ``policy.train(was_training)`` would set every submodule to the policy's mode, undoing one a
    method froze in eval (a BatchNorm); and a rollout enters this at every step, where only the
    modules that train are touched (0.2 ms a step on the small policy against 1.2 for
    ``eval()`` + ``train()``).
    """
    training = [m for m in module.modules() if m.training]
    for m in training:
        m.training = False
    try:
        yield module
    finally:
        for m in training:
            m.training = True


def time_train_step(config: PolicyConfig, batch_size: int, repeats: int = 5, teacher: bool = False) -> float:
    """Median seconds of one AdamW step (forward, -log_prob, backward, update) on random data.

    ``teacher``: each step also runs a frozen eval-mode twin's no-grad forward on the batch, as
    the distillation methods do.
    """
    import statistics
    import time

    policy = ResNetTPolicy(config).train()
    frozen = ResNetTPolicy(config).eval() if teacher else None
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4, weight_decay=1e-4)
    s, length = config.image_size, config.seq_len
    batch = {
        "agentview_rgb": torch.rand(batch_size, length, 3, s, s),
        "eye_in_hand_rgb": torch.rand(batch_size, length, 3, s, s),
        "joint_states": torch.randn(batch_size, length, config.joint_dim),
        "gripper_states": torch.randn(batch_size, length, config.gripper_dim),
        "task_emb": torch.randn(batch_size, config.text_dim),
    }
    actions = torch.rand(batch_size, length, config.action_dim) * 2 - 1
    times = []
    for _ in range(repeats + 1):  # the first step warms up the allocator
        start = time.perf_counter()
        if frozen is not None:
            with torch.no_grad():
                frozen(batch)
        loss = -policy(batch).dist.log_prob(actions).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main(argv: list[str] | None = None) -> None:
    """Print parameter counts and the train-step time of a preset (figures for docs/policy.md)."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=("small", "paper"), default="small")
    parser.add_argument("--text-dim", type=int, default=384, help="384 = minilm, 768 = bert, 512 = clip")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = getattr(PolicyConfig, args.preset)(joint_dim=7, gripper_dim=2, text_dim=args.text_dim)
    model = ResNetTPolicy(cfg)
    parts = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    print(f"preset={args.preset} text_dim={args.text_dim} params={sum(parts.values()):,} {parts}")
    seconds = time_train_step(cfg, args.batch_size, args.repeats)
    print(
        f"train step: batch {args.batch_size} x seq {cfg.seq_len}, {cfg.image_size}x{cfg.image_size} images, "
        f"{args.threads} thread(s): {seconds:.3f} s (median of {args.repeats})"
    )


if __name__ == "__main__":
    main()
