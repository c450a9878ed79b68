"""LOTUS's hierarchical policy: sub-skill policies, a meta-controller, and the two acting together.

``SubskillPolicy`` (LOTUS's ``BCTransformerSkillPolicy``, goal_modality BUDS): ResNet-T sized as the
run's policy, without language and without FiLM; its per-step tokens are joint, gripper, agentview,
eye-in-hand and a subgoal token, the subgoal agentview image through the skill's own image encoder
(in training) or the meta-controller's subgoal embedding (when acting). Deviation: the action is read
off the subgoal token (it takes ResNet-T's language slot) where LOTUS reads it off its first token.

``MetaController`` (LOTUS's ``MetaCVAETransformerPolicy``): agentview (FiLM on the task embedding)
and language tokens per step, the temporal transformer, the agentview token's output ``z``; a
skill head ``z -> 20 logits`` masked to the library's skills, and a conditional VAE over the subgoal
embedding: posterior ``(z, target) -> (mu, logvar)`` (latent 64), decoder ``(z, sample) ->
embedding``. Loss = cross-entropy + MSE + 0.01 * 400 * KL, as LOTUS's code, whose cross-entropy takes
the softmax probabilities as logits (kept: it is what its code trains). Acting, it samples the
latent from N(0, I) and takes the most likely skill.

``HierarchicalPolicy.act`` calls the meta-controller every ``meta_every`` (LOTUS: 5) steps of an
episode and restarts the chosen skill's history when the skill changes, as LOTUS's ``get_action``.
Its ``HierarchicalConfig`` (the run's ResNet-T sizes, the number of skills, the meta-controller's
sizes and ``meta_every``) rebuilds it, so it saves and loads as a policy folder as ResNet-T does
(``save_pretrained`` / ``from_pretrained``, ``spread.models.pretrained``).
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from spread.models.gmm import sample_gmm
from spread.models.policy import CAMERAS, PolicyConfig, ResNetTPolicy, check_config_keys
from spread.models.policy_folder import StandAlonePolicy
from spread.models.resnet import FiLMResNetEncoder

MAX_SKILLS = 20  # LOTUS's MaskingLayer(max_subtasks_num=20)


class SubskillPolicy(nn.Module):
    """One skill's ResNet-T policy conditioned on a subgoal instead of language."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        c = dataclasses.replace(config, film=False, text_dim=1)
        self.config = c
        self.body = ResNetTPolicy(c)
        del self.body.language_encoder  # the subgoal token takes the language slot
        self.subgoal_encoder = FiLMResNetEncoder(c.image_size, c.embed_dim, 0, c.trunk_widths)

    def subgoal_embedding(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) subgoal images in [0, 1] -> (N, embed_dim): what the meta-controller predicts."""
        return self.subgoal_encoder(images)

    def _action_tokens(self, batch: dict, subgoal: torch.Tensor) -> torch.Tensor:
        n, length = batch["joint_states"].shape[:2]
        tokens = {}
        for cam in CAMERAS:
            images = batch[f"{cam}_rgb"].flatten(0, 1)
            tokens[cam] = self.body.image_encoders[cam](images).view(n, length, -1)
        tokens["joint"] = self.body.joint_encoder(batch["joint_states"])
        tokens["gripper"] = self.body.gripper_encoder(batch["gripper_states"])
        tokens["language"] = subgoal[:, None, :].expand(n, length, -1)
        return self.body.temporal(tokens)

    def dist(self, batch: dict, subgoal: torch.Tensor):
        """Action distribution (N, L) of observation windows given one subgoal embedding per window."""
        return self.body.head(self._action_tokens(batch, subgoal))

    def forward(self, batch: dict):
        return self.dist(batch, self.subgoal_embedding(batch["subgoal_rgb"]))

    @torch.no_grad()
    def act(self, batch: dict, subgoal: torch.Tensor, generator=None) -> torch.Tensor:
        """Action (N, A) at the windows' last step, sampled as ResNet-T acts."""
        action_token = self._action_tokens(batch, subgoal)[:, -1]
        return sample_gmm(self.body.head(action_token, low_noise=self.config.eval_noise == "low"), generator)


def _leaky_mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for index, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(fan_in, fan_out))
        if index < len(sizes) - 2:
            layers.append(nn.LeakyReLU())
    return nn.Sequential(*layers)


class MetaController(nn.Module):
    """Picks a skill and a subgoal embedding from the agentview history and the instruction."""

    def __init__(
        self,
        config: PolicyConfig,
        latent_dim: int = 64,
        layer_dims: tuple[int, int] = (300, 400),
        kl_coeff: float = 0.01,
    ):
        super().__init__()
        c = config
        self.config, self.latent_dim, self.kl_coeff = c, latent_dim, kl_coeff
        trunk = ResNetTPolicy(dataclasses.replace(c, film=True))
        self.image_encoder = trunk.image_encoders["agentview"]
        self.language_encoder = trunk.language_encoder
        self.time_encoding = trunk.time_encoding
        self.layers = trunk.layers
        e, d = c.embed_dim, c.embed_dim  # the subgoal embedding is a skill encoder's output
        self.posterior = _leaky_mlp([e + d, 256, 256, 2 * latent_dim])
        self.skill_head = _leaky_mlp([e, *layer_dims, MAX_SKILLS])
        self.embedding_head = _leaky_mlp([e + latent_dim, *layer_dims, d])
        self.register_buffer("n_skills", torch.tensor(0))
        # the count on the host too, so a training step reads nothing back from the device;
        # a loaded state sets it again
        self.skill_count = 0
        self.register_load_state_dict_post_hook(lambda module, _: module._count_from_buffer())

    def _count_from_buffer(self) -> None:
        self.skill_count = int(self.n_skills)

    def set_skills(self, n_skills: int) -> None:
        if not 0 < n_skills <= MAX_SKILLS:
            raise ValueError(f"the meta-controller chooses among 1..{MAX_SKILLS} skills, got {n_skills}")
        self.n_skills.fill_(n_skills)
        self.skill_count = n_skills

    def state(self, batch: dict) -> torch.Tensor:
        """(N, L, E): the transformer's output at each step's agentview token."""
        n, length = batch["joint_states"].shape[:2]
        task_emb = batch["task_emb"]
        images = batch["agentview_rgb"].flatten(0, 1)
        image = self.image_encoder(images, task_emb.repeat_interleave(length, dim=0)).view(n, length, -1)
        language = self.language_encoder(task_emb)[:, None, :].expand(n, length, -1)
        x = torch.stack([image, language], dim=2) + self.time_encoding(length)[None, :, None, :]
        x = x.reshape(n, length * 2, -1)
        step = torch.arange(length, device=x.device).repeat_interleave(2)
        allowed = step[None, :] <= step[:, None]
        for layer in self.layers:
            x = layer(x, allowed)
        return x.view(n, length, 2, -1)[:, :, 0]

    def skill_probs(self, z: torch.Tensor) -> torch.Tensor:
        logits = self.skill_head(z)
        valid = torch.arange(MAX_SKILLS, device=z.device) < self.n_skills
        return torch.softmax(logits.masked_fill(~valid, -1e10), dim=-1)

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        """LOTUS's meta losses; the batch has per-step ``skill_id`` (N, L), ``subgoal_target`` (N, L, D)."""
        z = self.state(batch).flatten(0, 1)
        target = batch["subgoal_target"].flatten(0, 1)
        mu, logvar = self.posterior(torch.cat([z, target], dim=-1)).chunk(2, dim=-1)
        sample = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        embedding = self.embedding_head(torch.cat([z, sample], dim=-1))
        probs = self.skill_probs(z)[:, : self.skill_count]
        # LOTUS applies CrossEntropyLoss to the softmax output (a softmax of probabilities): kept
        ce = nn.functional.cross_entropy(probs, batch["skill_id"].flatten().long())
        mse = nn.functional.mse_loss(embedding, target)
        kl = -self.kl_coeff * 400 * (0.5 * (1 + logvar - logvar.exp() - mu.pow(2)).sum(-1)).mean()
        return {"skill_id": ce, "subgoal": mse, "kl": kl}

    @torch.no_grad()
    def predict(self, batch: dict, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(skill (N,), subgoal embedding (N, D)) at the windows' last step, the latent from N(0, I)."""
        z = self.state(batch)[:, -1]
        noise = torch.randn(len(z), self.latent_dim, generator=generator).to(z.device)
        skill = self.skill_probs(z).argmax(-1)
        return skill, self.embedding_head(torch.cat([z, noise], dim=-1))


@dataclass
class HierarchicalConfig:
    """Every size of a ``HierarchicalPolicy``: what its policy folder's ``policy`` section holds."""

    base: PolicyConfig  # the run's ResNet-T: each sub-skill's (without language and FiLM), the meta's trunk
    n_skills: int = 0  # sub-skills built; the trainer's part builds none and adds each it discovers
    meta_every: int = 5  # LOTUS: the meta-controller decides every 5 steps of an episode
    meta_latent_dim: int = 64
    meta_layer_dims: tuple[int, int] = (300, 400)
    meta_kl_coeff: float = 0.01

    def __post_init__(self) -> None:
        if not isinstance(self.base, PolicyConfig):
            raise ValueError(
                f"HierarchicalConfig.base must be a PolicyConfig, got {type(self.base).__name__}"
            )
        self.meta_layer_dims = tuple(self.meta_layer_dims)
        counts = {
            "n_skills": (self.n_skills, 0),
            "meta_every": (self.meta_every, 1),
            "meta_latent_dim": (self.meta_latent_dim, 1),
        }
        for name, (value, low) in counts.items():
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value:
                raise ValueError(f"HierarchicalConfig.{name} must be an integer >= {low}, got {value!r}")
        if self.n_skills > MAX_SKILLS:
            raise ValueError(f"HierarchicalConfig.n_skills must be at most {MAX_SKILLS}, got {self.n_skills}")
        dims = self.meta_layer_dims
        if len(dims) != 2 or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in dims):
            raise ValueError(f"HierarchicalConfig.meta_layer_dims must be two positive sizes, got {dims}")
        kl = self.meta_kl_coeff
        if isinstance(kl, bool) or not isinstance(kl, int | float) or not math.isfinite(kl) or kl < 0:
            raise ValueError(f"HierarchicalConfig.meta_kl_coeff must be a number >= 0, got {kl!r}")

    # what a policy folder, a PolicyRunner and `spread eval` read of any policy's config
    @property
    def seq_len(self) -> int:
        return self.base.seq_len

    @property
    def image_size(self) -> int:
        return self.base.image_size

    @property
    def joint_dim(self) -> int:
        return self.base.joint_dim

    @property
    def gripper_dim(self) -> int:
        return self.base.gripper_dim

    @property
    def text_dim(self) -> int:
        return self.base.text_dim

    @property
    def action_dim(self) -> int:
        return self.base.action_dim

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["base"] = self.base.to_dict()
        data["meta_layer_dims"] = list(self.meta_layer_dims)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> HierarchicalConfig:
        check_config_keys(cls, data)
        if not isinstance(data["base"], Mapping):
            raise ValueError("HierarchicalConfig's 'base' must be the sub-skills' PolicyConfig (an object)")
        return cls(**{**data, "base": PolicyConfig.from_dict(data["base"])})


@dataclass
class _Episode:
    step: int = 0
    skill: int = -1
    skill_start: int = 0
    subgoal: torch.Tensor | None = None


class HierarchicalPolicy(StandAlonePolicy, nn.Module):
    """``act(batch, generator, episodes)`` as a flat policy: the meta-controller picks, a sub-skill acts."""

    config_class = HierarchicalConfig  # what a saved folder's "policy" section is read into
    MAX_EPISODES = 1024  # per-episode states kept (an evaluation runs tens of episodes)

    def __init__(self, config: HierarchicalConfig):
        super().__init__()
        c = config
        # the meta-controller first: a part's run draws its initial weights before any skill's
        meta = MetaController(c.base, c.meta_latent_dim, c.meta_layer_dims, c.meta_kl_coeff)
        self.skills = nn.ModuleList(SubskillPolicy(c.base) for _ in range(c.n_skills))
        self.meta = meta
        self._config = c
        self._episodes: OrderedDict = OrderedDict()

    @property
    def config(self) -> HierarchicalConfig:
        """The config that rebuilds this policy, with the skills it holds now."""
        return dataclasses.replace(self._config, n_skills=len(self.skills))

    @property
    def meta_every(self) -> int:
        return self._config.meta_every

    def reset(self) -> None:
        """Forget every episode (``PolicyRunner.reset`` calls this before an evaluation)."""
        self._episodes.clear()

    def _episode(self, key) -> _Episode:
        # without a key (a caller that does not say which episode a row is) every call starts afresh
        if key is None:
            return _Episode()
        if key not in self._episodes:
            self._episodes[key] = _Episode()
            while len(self._episodes) > self.MAX_EPISODES:
                self._episodes.popitem(last=False)
        return self._episodes[key]

    @torch.no_grad()
    def act(self, batch: dict, generator=None, episodes=None) -> torch.Tensor:
        """Actions (N, A) at the windows' last step; ``episodes``: one key per row, the same for
        every step of an episode (``PolicyRunner`` gives them), which keeps the episode's skill."""
        n = batch["joint_states"].shape[0]
        generators = list(generator) if isinstance(generator, list | tuple) else [generator] * n
        keys = list(episodes) if episodes is not None else [None] * n
        actions = []
        for row in range(n):
            gen = generators[row]
            episode = self._episode(keys[row])
            window = {key: value[row : row + 1] for key, value in batch.items()}
            if episode.step % self.meta_every == 0 or episode.subgoal is None:
                skill, subgoal = self.meta.predict(window, gen)
                if int(skill) != episode.skill:
                    episode.skill, episode.skill_start = int(skill), episode.step
                episode.subgoal = subgoal
            keep = min(window["joint_states"].shape[1], episode.step - episode.skill_start + 1)
            recent = {
                key: (value if key == "task_emb" else value[:, -keep:]) for key, value in window.items()
            }
            actions.append(self.skills[episode.skill].act(recent, episode.subgoal, gen))
            episode.step += 1
        return torch.cat(actions)
