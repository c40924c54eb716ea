"""
PPO and DDPG with the paper's networks, the pixel baselines, and the agent folder that ``sb3-wm train`` writes.

World-model agents read the 288-d observation [z, h] through a Linear(288 -> 512) + ReLU features extractor;
pixel baselines read 2 stacked 64x64 grayscale frames through the VAE encoder's 4 conv layers -> 512 + ReLU.
Both share the heads: actor 256, 256; critic 1024, 1024 (the DDPG critic embeds the action in 512 units
first). The configs are dataclasses whose defaults are the paper's settings; ``train/agents/*.yaml``
override them (see :func:`load_config`).

Agent folder (self-describing; :func:`load_agent` rebuilds the agent from it)::

    agent.json          algorithm, observation mode, world model (path, sha256), config, seeds, versions, env id
    model.zip           last SB3 model (PPO/DDPG)          | controller.npz  last CMA-ES distribution mean
    best_model.zip      model-selection winner (PPO/DDPG)  | best_model.npz  model-selection winner (CMA-ES)
    episodes.csv        every training episode's return (PPO/DDPG)
    generations.csv     best, mean, worst return and sigma per generation (CMA-ES)
    selection.csv       model-selection evaluations (fixed seeds)
    best_candidate.npz  best single candidate of any generation, on its generation's tracks (CMA-ES)
    es_state.pkl        pickled CMA-ES state, for resuming (CMA-ES)
    replay_buffer.pkl   with save_replay_buffer: the replay buffer of the last checkpoint (DDPG)
    tb/                 TensorBoard logs
    eval.json           written by ``sb3-wm evaluate``
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import types
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import cv2
import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.td3.policies import Actor, TD3Policy
from torch import nn

from sb3_worldmodel.checkpoint import atomic_write, file_sha256, read_yaml
from sb3_worldmodel.envs import make_car_racing, resolve_env_id
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.vae import encoder_layers
from sb3_worldmodel.world_model import Preprocessing

if typing.TYPE_CHECKING:
    from sb3_worldmodel.evaluate import BackendConfig

ALGOS = ("cmaes", "ppo", "ddpg")
OBS_WORLD_MODEL = "world_model"
OBS_PIXELS = "pixels"
AGENT_FILE = "agent.json"
AGENT_FORMAT = "sb3-worldmodel-agent"
AGENT_FORMAT_VERSION = 1
MODEL_FILES = {
    "cmaes": {"last": "controller.npz", "best": "best_model.npz"},
    "ppo": {"last": "model.zip", "best": "best_model.zip"},
    "ddpg": {"last": "model.zip", "best": "best_model.zip"},
}

# Episode seed ranges, kept disjoint so that no evaluation track was ever seen in training or selection:
#   [0, 900_000)             data collection (`sb3-wm collect --seed S` uses S, S+1, ...)
#   [900_000, 1_000_000)     model selection during training (the same eval_episodes seeds at every check)
#   [1_000_000, 2_000_000)   final evaluation (`sb3-wm evaluate`: S .. S+N-1, S = 1_000_000 by default)
#   [2_000_000, 2**31)       training episodes (SB3 env seeds; CMA-ES generation seeds)
SELECTION_SEED = 900_000
EVAL_SEED = 1_000_000
TRAIN_SEED_BASE = 2_000_000
SEED_LIMIT = 2**31


class WorldModelChangedWarning(UserWarning):
    """The world-model file differs from the one the agent was trained with."""


# --- environments ---------------------------------------------------------------------------------------------
def env_id(fast: bool = True) -> str:
    """Gym id of the CarRacing-v3 flavour the agents run on (the fast, pixel-identical one by default)."""
    return resolve_env_id(fast)


def make_raw_env(fast: bool = True, render_mode: str | None = None, max_episode_steps: int | None = None) -> gym.Env:
    """
    A CarRacing-v3 env with raw 96x96x3 frames.

    :param fast: the fast pixel-identical CarRacing (:mod:`sb3_worldmodel.envs`) instead of gymnasium's
    :param render_mode: ``"rgb_array"`` for videos
    :param max_episode_steps: cut episodes after this many steps (None: the env's 1000)
    """
    kwargs: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    return make_car_racing(fast=fast, render_mode=render_mode, **kwargs)


class GrayscaleFrame(gym.ObservationWrapper):
    """
    96x96x3 frame -> ``image_size`` x ``image_size`` grayscale uint8 frame: the world model's
    :class:`~sb3_worldmodel.world_model.Preprocessing` resize, then RGB -> gray.

    :param env: an env with RGB uint8 frames
    :param preprocessing: the resize (and optional crop) applied before the grayscale conversion
    """

    def __init__(self, env: gym.Env, preprocessing: Preprocessing | None = None) -> None:
        super().__init__(env)
        self.preprocessing = preprocessing or Preprocessing()
        size = self.preprocessing.image_size
        self.observation_space = spaces.Box(0, 255, (size, size), np.uint8)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(self.preprocessing(observation), cv2.COLOR_RGB2GRAY)


def wrap_pixels(env: gym.Env, image_size: int = 64, frame_stack: int = 2, interpolation: str = "area") -> gym.Env:
    """The pixel baselines' observation: ``frame_stack`` stacked grayscale frames, (frame_stack, size, size) uint8."""
    preprocessing = Preprocessing(image_size=image_size, interpolation=interpolation)
    return gym.wrappers.FrameStackObservation(GrayscaleFrame(env, preprocessing), frame_stack)


# --- networks -------------------------------------------------------------------------------------------------
class WorldModelExtractor(BaseFeaturesExtractor):
    """
    The paper's single layer in front of both heads: Linear(288 -> features_dim) + ReLU.

    :param observation_space: the world model's Box observation [z, h]
    :param features_dim: output size (512 in the paper)
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 512) -> None:
        super().__init__(observation_space, features_dim)
        self.linear = nn.Sequential(nn.Linear(int(np.prod(observation_space.shape)), features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(observations.flatten(1))


class PixelEncoderCNN(BaseFeaturesExtractor):
    """
    The pixel baselines' convolutional component: the VAE encoder's 4 conv layers (32, 64, 128, 256
    channels, kernel 4, stride 2, ReLU) -> Linear -> features_dim + ReLU.

    :param observation_space: channel-first uint8 images (SB3 scales them to [0, 1])
    :param features_dim: output size (512 in the paper)
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 512) -> None:
        super().__init__(observation_space, features_dim)
        assert len(observation_space.shape) == 3, (
            f"PixelEncoderCNN needs (channels, height, width) images, got shape {observation_space.shape}; "
            "wrap the env with sb3_worldmodel.agents.wrap_pixels"
        )
        channels = observation_space.shape[0]
        self.cnn = encoder_layers(channels)
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations))


def _mlp(input_dim: int, net_arch: list[int], activation_fn: type[nn.Module]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for width in net_arch:
        layers += [nn.Linear(input_dim, width), activation_fn()]
        input_dim = width
    return nn.Sequential(*layers), input_dim


class GaussianActor(Actor):
    """
    The paper's DDPG actor: hidden layers -> mu and sigma (3 each); it acts with tanh(mu + eps sigma),
    eps ~ N(0, I), and with tanh(mu) when deterministic. The actor loss differentiates through the sample
    (reparameterisation), so sigma is learnt too.

    :param stochastic: act with mu + eps sigma when not deterministic (False: a stock DDPG actor, tanh(mu))
    :param log_std_bounds: clamp of log sigma
    """

    def __init__(
        self,
        *args,
        stochastic: bool = True,
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.stochastic = stochastic
        self.log_std_bounds = tuple(log_std_bounds)
        action_dim = int(np.prod(self.action_space.shape))
        self.latent_pi, latent_dim = _mlp(self.features_dim, self.net_arch, self.activation_fn)
        self.mu = nn.Linear(latent_dim, action_dim)  # replaces the stock Actor's tanh MLP
        self.log_std = nn.Linear(latent_dim, action_dim)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(stochastic=self.stochastic, log_std_bounds=self.log_std_bounds)
        return data

    def forward(self, obs: torch.Tensor, deterministic: bool | None = None) -> torch.Tensor:
        """
        :param deterministic: None: sample in training mode (the actor loss), mu in eval mode (target actor)
        :return: actions in [-1, 1] (SB3 rescales them to the action space)
        """
        if deterministic is None:
            deterministic = not self.training
        latent = self.latent_pi(self.extract_features(obs, self.features_extractor))
        pre_tanh = self.mu(latent)
        if self.stochastic and not deterministic:
            std = self.log_std(latent).clamp(*self.log_std_bounds).exp()
            pre_tanh = pre_tanh + torch.randn_like(pre_tanh) * std
        return torch.tanh(pre_tanh)

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self(observation, deterministic=deterministic)


class ActionEmbeddingCritic(ContinuousCritic):
    """
    The paper's DDPG critic: the action passes through Linear(action_dim -> action_embed_dim) + ReLU before
    it is concatenated with the state features, then 1024, 1024 -> Q.

    :param action_embed_dim: size of the action layer (512 in the paper)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 1,
        share_features_extractor: bool = True,
        action_embed_dim: int = 512,
    ) -> None:
        # The stock critic would build its Q networks over [features, action]: let it build none, then add ours.
        super().__init__(
            observation_space,
            action_space,
            net_arch,
            features_extractor,
            features_dim,
            activation_fn,
            normalize_images,
            n_critics=0,
            share_features_extractor=share_features_extractor,
        )
        self.n_critics = n_critics
        self.action_embed_dim = action_embed_dim
        action_dim = int(np.prod(action_space.shape))
        self.action_nets: list[nn.Module] = []
        for idx in range(n_critics):
            action_net = nn.Sequential(nn.Linear(action_dim, action_embed_dim), activation_fn())
            hidden, hidden_dim = _mlp(features_dim + action_embed_dim, net_arch, activation_fn)
            q_net = nn.Sequential(hidden, nn.Linear(hidden_dim, 1))
            self.add_module(f"action_net{idx}", action_net)
            self.add_module(f"qf{idx}", q_net)
            self.action_nets.append(action_net)
            self.q_networks.append(q_net)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        with torch.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return tuple(
            q_net(torch.cat([features, action_net(actions)], dim=1))
            for action_net, q_net in zip(self.action_nets, self.q_networks, strict=True)
        )

    def q1_forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        return self.q_networks[0](torch.cat([features, self.action_nets[0](actions)], dim=1))


class PaperDDPGPolicy(TD3Policy):
    """
    SB3's TD3/DDPG policy with the paper's actor (:class:`GaussianActor`) and critic
    (:class:`ActionEmbeddingCritic`).

    :param action_embed_dim: the critic's action layer (512)
    :param stochastic_actor: act with mu + eps sigma (the paper) instead of mu
    """

    def __init__(self, *args, action_embed_dim: int = 512, stochastic_actor: bool = True, **kwargs) -> None:
        # Set before TD3Policy.__init__, which builds the actor and critic.
        self.action_embed_dim = action_embed_dim
        self.stochastic_actor = stochastic_actor
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> GaussianActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return GaussianActor(**actor_kwargs, stochastic=self.stochastic_actor).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ActionEmbeddingCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return ActionEmbeddingCritic(**critic_kwargs, action_embed_dim=self.action_embed_dim).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(action_embed_dim=self.action_embed_dim, stochastic_actor=self.stochastic_actor)
        return data

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self.actor(observation, deterministic=deterministic)


class DecayingOUNoise(OrnsteinUhlenbeckActionNoise):
    """
    Ornstein-Uhlenbeck ("Brownian") action noise whose scale decays after every episode:
    scale <- max(min_scale, scale * decay). SB3 calls ``reset`` when an env's episode ends (one noise per env
    with several envs), so each env's noise decays with its own episodes.

    :param scale: initial multiplier of the OU noise (1.0 in the paper)
    :param decay: factor applied after each episode (0.99)
    :param min_scale: floor of the scale (0.1)
    """

    def __init__(
        self,
        mean: np.ndarray,
        sigma: np.ndarray,
        theta: float = 0.15,
        dt: float = 1.0,
        scale: float = 1.0,
        decay: float = 0.99,
        min_scale: float = 0.1,
    ) -> None:
        self.scale = scale
        self.decay = decay
        self.min_scale = min_scale
        self._stepped = False
        super().__init__(mean, sigma, theta=theta, dt=dt)

    def __call__(self) -> np.ndarray:
        self._stepped = True
        return (self.scale * super().__call__()).astype(self._dtype)

    def reset(self) -> None:
        # SB3 also resets at the start of learn(): decay only after an episode actually ran.
        if self._stepped:
            self.scale = max(self.min_scale, self.scale * self.decay)
            self._stepped = False
        super().reset()

    def __repr__(self) -> str:
        return f"DecayingOUNoise(sigma={self._sigma}, theta={self._theta}, scale={self.scale})"


@dataclass
class StepDecaySchedule:
    """
    SB3 schedule ``initial * decay**k`` floored at ``final``, k = PPO updates done so far (0 for the first),
    recovered from SB3's progress_remaining. The paper's clip range: 0.1 -> 0.01, x0.995 per update.
    """

    initial: float
    """Value for the first update."""
    final: float
    """Floor."""
    decay: float
    """Factor per update."""
    total_timesteps: int
    """The ``total_timesteps`` the run's ``learn`` targets."""
    timesteps_per_update: int
    """n_steps x n_envs."""

    def __call__(self, progress_remaining: float) -> float:
        done = (1.0 - progress_remaining) * self.total_timesteps
        updates = max(0, round(done / self.timesteps_per_update) - 1)
        return max(self.final, self.initial * self.decay**updates)


# --- configs --------------------------------------------------------------------------------------------------
@dataclass
class AgentConfig:
    """Settings every algorithm shares."""

    eval_every: int = 20_000
    """Model selection every this many timesteps (CMA-ES: generations)."""
    eval_episodes: int = 10
    """Episodes of each model-selection evaluation (fixed seeds 900_000, ...; the paper: 10 test rollouts)."""
    max_episode_steps: int | None = None
    """Cut training and selection episodes after this many steps (None: CarRacing's 1000). For tests."""
    fast_env: bool = True
    """Run the fast pixel-identical CarRacing-v3 (False: gymnasium's own, `--stock-env`)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class SB3AgentConfig(AgentConfig):
    """Settings PPO and DDPG share."""

    timesteps: int = 250_000
    """Total env steps over all envs."""
    n_envs: int = 16
    """Parallel envs (the paper: 16 agents in 16 environments)."""
    vec_env: str = "subproc"
    """VecEnv class of the raw-frame envs: "subproc" (one process each) or "dummy" (in-process)."""
    eval_workers: int = 0
    """Worker processes of the model-selection evaluations (0: in the training process)."""
    learning_rate: float = 1e-4
    """Adam learning rate of actor and critic (the paper: 0.0001)."""
    gamma: float = 0.99
    """Discount (not given in the paper; SB3's default)."""
    features_dim: int = 512
    """Output of the features extractor: Linear(288 -> 512) or the CNN -> 512, then ReLU."""
    pi_arch: list[int] = field(default_factory=lambda: [256, 256])
    """Actor hidden layers."""
    image_size: int = 64
    """Pixel baselines: side of the grayscale frames."""
    frame_stack: int = 2
    """Pixel baselines: stacked frames."""

    def __post_init__(self) -> None:
        if self.vec_env not in ("subproc", "dummy"):
            raise UserError(f"config vec_env: {self.vec_env!r} is not one of 'subproc', 'dummy'")


@dataclass
class PPOConfig(SB3AgentConfig):
    """PPO with the paper's settings (SB3 parameter names where they exist)."""

    timesteps: int = 250_000
    """Total env steps (the paper trains PPO for 250 episodes of 1000 steps)."""
    n_steps: int = 20
    """Steps per env between updates (the paper: an update every 20 time-steps)."""
    batch_size: int = 5
    """Minibatch size (the paper: 5; SB3 needs > 1 and n_steps x n_envs a multiple of it)."""
    n_epochs: int = 4
    """Epochs per update."""
    gae_lambda: float = 0.95
    """GAE lambda (not given in the paper; SB3's default)."""
    ent_coef: float = 0.005
    """Entropy bonus weight (the paper: 0.005)."""
    vf_coef: float = 0.5
    """Value loss weight (SB3's default)."""
    max_grad_norm: float = 0.5
    """Gradient clipping (SB3's default)."""
    clip_range: float = 0.1
    """Initial clip ratio (the paper: 0.1)."""
    clip_range_min: float = 0.01
    """Floor of the clip ratio (the paper: 0.01)."""
    clip_range_decay: float = 0.995
    """Clip-ratio factor per update (the paper: 0.995)."""
    vf_arch: list[int] = field(default_factory=lambda: [1024, 1024])
    """Critic hidden layers."""
    share_features_extractor: bool = False
    """One features layer for actor and critic (False: each has its own, like the paper's two networks)."""
    log_std_init: float = 0.0
    """Initial log sigma (SB3's sigma is a learnt parameter, not an output of the actor: see ppo.yaml)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch_size < 2:
            raise UserError(f"config batch_size: PPO needs at least 2 (advantage normalisation), got {self.batch_size}")


@dataclass
class DDPGConfig(SB3AgentConfig):
    """DDPG with the paper's settings (SB3 parameter names where they exist)."""

    timesteps: int = 500_000
    """Total env steps (the paper trains DDPG for 500 episodes of 1000 steps)."""
    buffer_size: int = 100_000
    """Replay buffer size (the paper: 100,000)."""
    batch_size: int = 32
    """Minibatch per gradient step (the paper: 32)."""
    learning_starts: int = 1_000
    """Random-action steps before learning starts (not in the paper)."""
    tau: float = 0.005
    """Target networks' soft-update rate (SB3's default; not in the paper)."""
    train_freq: int = 1
    """Update every this many steps of every env."""
    gradient_steps: int = -1
    """Gradient steps per update; -1: one per transition collected (each of the paper's 16 agents updates)."""
    qf_arch: list[int] = field(default_factory=lambda: [1024, 1024])
    """Critic hidden layers after [features, action embedding]."""
    action_embed_dim: int = 512
    """The critic's action layer (the paper: 512)."""
    stochastic_actor: bool = True
    """Act with mu + eps sigma (the paper); False: the stock DDPG actor mu."""
    noise_scale: float = 1.0
    """Initial scale of the Brownian (Ornstein-Uhlenbeck) exploration noise (the paper: 1.0)."""
    noise_scale_min: float = 0.1
    """Floor of the noise scale (the paper: 0.1)."""
    noise_decay: float = 0.99
    """Noise-scale factor per episode (the paper: 0.99)."""
    noise_sigma: float = 0.2
    """OU sigma at scale 1 (not in the paper; the DDPG paper's 0.2)."""
    noise_theta: float = 0.15
    """OU mean reversion (the DDPG paper's 0.15)."""
    noise_dt: float = 1.0
    """OU time step (1: one env step)."""
    save_replay_buffer: bool = False
    """Save the replay buffer with each checkpoint so a resumed run keeps it (large: ~230 MB world model)."""


@dataclass
class CMAESConfig(AgentConfig):
    """CMA-ES on the linear controller a = W [z, h] + b."""

    eval_every: int = 10
    """Model selection every this many generations."""
    generations: int = 250
    """Generations to run (the paper's Fig. 4: 250)."""
    popsize: int = 16
    """Candidates per generation (the paper: 16; Ha & Schmidhuber: 64)."""
    trials: int = 1
    """Episodes per candidate; fitness = their mean return (Ha & Schmidhuber: 16)."""
    sigma0: float = 0.1
    """Initial CMA-ES step size."""
    workers: int | None = None
    """Worker processes evaluating candidates (None: one per CPU core, at most popsize x trials; 0: in-process)."""


CONFIG_CLASSES: dict[str, type[AgentConfig]] = {"cmaes": CMAESConfig, "ppo": PPOConfig, "ddpg": DDPGConfig}


def _coerce(name: str, value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        hint = next(option for option in options if option is not type(None))
        origin = typing.get_origin(hint)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{where}: {name} must be a list, got {value!r}")
        return [_coerce(name, v, item, where) for v in value]
    if hint is bool:
        if not isinstance(value, bool):
            raise UserError(f"{where}: {name} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise UserError(f"{where}: {name} must be an integer, got {value!r}")
        return int(value)
    if hint is float:
        try:
            return float(value)  # also YAML's "1e-4", which PyYAML reads as a string
        except (TypeError, ValueError):
            raise UserError(f"{where}: {name} must be a number, got {value!r}") from None
    if hint is str and not isinstance(value, str):
        raise UserError(f"{where}: {name} must be a string, got {value!r}")
    return value


def load_config(
    algo: str, config: str | os.PathLike | dict[str, Any] | AgentConfig | None = None, **overrides: Any
) -> AgentConfig:
    """
    The algorithm's config: the paper's defaults, then a YAML file (or dict), then ``overrides``.

    :param algo: "cmaes", "ppo" or "ddpg"
    :param config: YAML file (flat mapping of field names; an optional ``algo`` key must match), a dict,
        or a config object
    :param overrides: field values that win over the file (None values are ignored)
    :raises UserError: unknown algorithm, unreadable file, unknown field or a value of the wrong type
    """
    if algo not in CONFIG_CLASSES:
        raise UserError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    cls = CONFIG_CLASSES[algo]
    where = f"{algo} config"
    if isinstance(config, AgentConfig):
        if not isinstance(config, cls):
            raise UserError(f"{where}: got a {type(config).__name__}, expected a {cls.__name__}")
        values = config.to_dict()
    elif config is None:
        values = {}
    elif isinstance(config, dict):
        values = dict(config)
    else:
        values, where = read_yaml(config), f"config '{config}'"
    file_algo = values.pop("algo", algo)
    if file_algo != algo:
        raise UserError(f"{where}: is a config for {file_algo!r}, not {algo!r}")
    values.update({key: value for key, value in overrides.items() if value is not None})
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise UserError(f"{where}: unknown {algo} setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    try:
        return cls(**{key: _coerce(key, value, hints[key], where) for key, value in values.items()})
    except (TypeError, ValueError) as exc:
        raise UserError(f"{where}: {exc}") from None


# --- agent folders --------------------------------------------------------------------------------------------
def write_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically."""
    text = json.dumps(data, indent=2, sort_keys=False) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def read_agent_info(agent_dir: str | os.PathLike) -> dict[str, Any]:
    """
    The ``agent.json`` of an agent folder.

    :raises UserError: no such folder, no or unreadable agent.json, an unknown format
    """
    agent_dir = Path(agent_dir)
    label = f"agent folder '{agent_dir}'"
    if not agent_dir.is_dir():
        raise UserError(f"{label}: no such folder")
    path = agent_dir / AGENT_FILE
    if not path.is_file():
        raise UserError(f"{label}: no {AGENT_FILE} (not an agent folder written by `sb3-wm train`)")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{label}: {AGENT_FILE} is unreadable ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != AGENT_FORMAT:
        raise UserError(f"{label}: {AGENT_FILE} is not an sb3-worldmodel agent description")
    if info.get("format_version", 0) > AGENT_FORMAT_VERSION:
        raise UserError(f"{label}: {AGENT_FILE} is of a newer format than this sb3-worldmodel reads; upgrade it")
    if info.get("algo") not in ALGOS or info.get("obs") not in (OBS_WORLD_MODEL, OBS_PIXELS):
        raise UserError(f"{label}: {AGENT_FILE} names an unknown algorithm or observation mode")
    return info


def new_agent_info(
    algo: str,
    agent_dir: Path,
    config: AgentConfig,
    seed: int,
    world_model: str | os.PathLike | None,
    extra_seeds: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``agent.json`` content of a new training run."""
    import stable_baselines3

    from sb3_worldmodel import __version__

    info: dict[str, Any] = {
        "format": AGENT_FORMAT,
        "format_version": AGENT_FORMAT_VERSION,
        "algo": algo,
        "obs": OBS_PIXELS if world_model is None else OBS_WORLD_MODEL,
        "world_model": None,
        "pixels": None,
        "env_id": env_id(config.fast_env),
        "fast_env": config.fast_env,
        "config": config.to_dict(),
        "seed": seed,
        "seeds": {
            "selection": list(range(SELECTION_SEED, SELECTION_SEED + config.eval_episodes)),
            **(extra_seeds or {}),
        },
        "files": dict(MODEL_FILES[algo]),
        "status": "running",
        "progress": {},
        "versions": {
            "sb3_worldmodel": __version__,
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
            "python": sys.version.split()[0],
        },
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if world_model is not None:
        wm_path = Path(world_model).resolve()
        info["world_model"] = {
            "path": str(wm_path),
            "relpath": os.path.relpath(wm_path, agent_dir.resolve()),
            "sha256": file_sha256(wm_path),
        }
    else:
        info["pixels"] = {
            "image_size": getattr(config, "image_size", 64),
            "frame_stack": getattr(config, "frame_stack", 2),
            "interpolation": "area",
        }
    return info


def resolve_world_model(info: dict[str, Any], agent_dir: Path, check_hash: bool = True) -> Path:
    """
    The world-model file an agent was trained with: its path relative to the agent folder if that exists
    (the run folder was moved), else the recorded absolute path.

    :param check_hash: warn (:class:`WorldModelChangedWarning`) when the file no longer matches the record
    :raises UserError: the file is gone
    """
    record = info["world_model"]
    candidates = [agent_dir / record["relpath"]] if record.get("relpath") else []
    candidates.append(Path(record["path"]))
    path = next((p.resolve() for p in candidates if p.is_file()), None)
    if path is None:
        raise UserError(f"agent folder '{agent_dir}': its world model '{record['path']}' is missing")
    if check_hash and record.get("sha256"):
        sha = file_sha256(path)
        if sha != record["sha256"]:
            warnings.warn(
                f"world model '{path}' changed since agent '{agent_dir}' was trained "
                f"(sha256 {sha[:12]}... != recorded {record['sha256'][:12]}...); results may differ",
                WorldModelChangedWarning,
                stacklevel=2,
            )
    return path


class Agent:
    """
    A trained agent: its policy and the observation wrappers it was trained with.

    :param info: the ``agent.json`` content
    :param policy: an SB3 model or a :class:`~sb3_worldmodel.controller.LinearController`
    :param world_model: the loaded world model (world-model agents)
    :param agent_dir: the folder it was loaded from (None: built in memory)
    :param which: "best" or "last", the model file it was loaded from
    """

    def __init__(
        self,
        info: dict[str, Any],
        policy: Any,
        world_model: Any = None,
        agent_dir: Path | None = None,
        which: str | None = None,
    ) -> None:
        self.info = info
        self.policy = policy
        self.world_model = world_model
        self.agent_dir = agent_dir
        self.which = which

    @property
    def algo(self) -> str:
        return self.info["algo"]

    @property
    def obs_mode(self) -> str:
        """ "world_model" or "pixels"."""
        return self.info["obs"]

    def make_env(self, render_mode: str | None = None, max_episode_steps: int | None = None) -> gym.Env:
        """A fresh wrapped env of the kind the agent was trained on."""
        raw = make_raw_env(self.info.get("fast_env", True), render_mode, max_episode_steps)
        return self.wrap_env(raw)

    def wrap_env(self, env: gym.Env) -> gym.Env:
        """Apply the observation wrappers the agent was trained with to a raw CarRacing env."""
        if self.obs_mode == OBS_WORLD_MODEL:
            from sb3_worldmodel.wrappers import WorldModelObsWrapper

            return WorldModelObsWrapper(env, self.world_model)
        pixels = self.info["pixels"]
        return wrap_pixels(env, pixels["image_size"], pixels["frame_stack"], pixels["interpolation"])

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Action(s) for one observation or a batch, like SB3's ``model.predict``: returns (action, state)."""
        return self.policy.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)

    def __repr__(self) -> str:
        where = f" from '{self.agent_dir}' ({self.which})" if self.agent_dir else ""
        return f"Agent({self.algo}, {self.obs_mode}{where})"


def load_agent(
    agent_dir: str | os.PathLike, which: str = "best", device: str = "cpu", check_hash: bool = True
) -> Agent:
    """
    Rebuild a trained agent from its folder.

    :param agent_dir: a folder written by ``sb3-wm train``
    :param which: "best" (the model-selection winner) or "last" (the end of training)
    :param device: torch device of the policy and world model
    :param check_hash: warn when the world model no longer matches the agent's record
    :raises UserError: missing folder, agent.json, model file or world model
    """
    if which not in ("best", "last"):
        raise UserError(f"which: expected 'best' or 'last', got {which!r}")
    agent_dir = Path(agent_dir)
    info = read_agent_info(agent_dir)
    model_path = agent_dir / MODEL_FILES[info["algo"]][which]
    if not model_path.is_file():
        hint = " (no model selection ran yet; use which='last')" if which == "best" else " (training never saved)"
        raise UserError(f"agent folder '{agent_dir}': {model_path.name} is missing{hint}")
    world_model = None
    if info["obs"] == OBS_WORLD_MODEL:
        from sb3_worldmodel.wrappers import load_world_model

        world_model = load_world_model(resolve_world_model(info, agent_dir, check_hash), device)
    return Agent(info, load_policy(info["algo"], model_path, device), world_model, agent_dir, which)


def load_policy(algo: str, path: Path, device: str = "cpu") -> Any:
    """The SB3 model or controller in one model file."""
    if algo == "cmaes":
        from sb3_worldmodel.controller import LinearController

        return LinearController.load(path)
    from stable_baselines3 import DDPG, PPO

    try:
        return {"ppo": PPO, "ddpg": DDPG}[algo].load(path, device=device)
    except Exception as exc:  # SB3 raises many kinds on a damaged zip
        raise UserError(f"model '{path}': not a loadable SB3 {algo.upper()} model ({exc})") from None


# --- training -------------------------------------------------------------------------------------------------
def train_agent(
    algo: str,
    out_dir: str | os.PathLike,
    world_model: str | os.PathLike | None = None,
    pixels: bool = False,
    config: str | os.PathLike | dict[str, Any] | AgentConfig | None = None,
    seed: int = 0,
    device: str = "auto",
    progress_bar: bool = True,
    backend: BackendConfig | None = None,
    **overrides: Any,
) -> Path:
    """
    Train an agent into ``out_dir`` (``sb3-wm train``); rerunning on the same folder resumes it.

    :param algo: "cmaes", "ppo" or "ddpg"
    :param out_dir: the agent folder
    :param world_model: world-model checkpoint (observations [z, h]); exclusive with ``pixels``
    :param pixels: the pixel baseline (2 stacked 64x64 grayscale frames); PPO and DDPG only
    :param config: YAML file, dict or config object over the paper's defaults
    :param seed: run seed (model initialisation, training episodes)
    :param device: torch device of the networks and world model ("auto": CUDA when available)
    :param progress_bar: show a progress display
    :param backend: cmaes: where candidates are scored (None: local worker processes; see docs/scaling.md)
    :param overrides: config fields that win over ``config`` (None values ignored)
    :return: the agent folder
    """
    if algo not in ALGOS:
        raise UserError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    if (world_model is None) == (not pixels):
        raise UserError("give either a world model (--wm FILE) or --pixels, not both or neither")
    if algo == "cmaes" and pixels:
        raise UserError("cmaes needs --wm: CMA-ES on pixels is not supported (the linear controller reads [z, h])")
    if world_model is not None and not Path(world_model).is_file():
        raise UserError(f"world-model checkpoint '{world_model}': no such file")
    if seed < 0:
        raise UserError(f"seed must be >= 0, got {seed}")
    cfg = load_config(algo, config, **overrides)
    if cfg.eval_every <= 0 or cfg.eval_episodes <= 0:
        raise UserError(f"eval_every and eval_episodes must be positive, got {cfg.eval_every}, {cfg.eval_episodes}")
    if algo == "cmaes":
        from sb3_worldmodel.controller import train_cmaes

        return train_cmaes(out_dir, world_model, cfg, seed=seed, progress_bar=progress_bar, backend=backend)
    if backend is not None and backend.name != "process":
        raise UserError(f"--backend {backend.name} is for cmaes, not {algo}")
    return _train_sb3(algo, Path(out_dir), world_model, cfg, seed, device, progress_bar)


def check_resume(out_dir: Path, algo: str, world_model: str | os.PathLike | None) -> dict[str, Any] | None:
    """
    The agent.json of a run to resume in ``out_dir``, or None for a new run.

    :raises UserError: the folder holds another kind of agent
    """
    if not (out_dir / AGENT_FILE).is_file():
        if out_dir.is_dir() and any(out_dir.iterdir()):
            raise UserError(f"--out '{out_dir}': folder is not empty and holds no {AGENT_FILE}; choose another --out")
        return None
    info = read_agent_info(out_dir)
    obs = OBS_PIXELS if world_model is None else OBS_WORLD_MODEL
    if info["algo"] != algo or info["obs"] != obs:
        raise UserError(
            f"--out '{out_dir}': holds a {info['algo']} agent on {info['obs']}, not {algo} on {obs}; "
            "choose another --out"
        )
    if world_model is not None and info["world_model"]["sha256"] != file_sha256(world_model):
        raise UserError(
            f"--out '{out_dir}': was trained with another world model ({info['world_model']['path']}); "
            "choose another --out"
        )
    return info


def train_env_seed(seed: int, num_timesteps: int = 0) -> int:
    """First env seed of a (resumed) SB3 run: in the training range, distinct per run seed and resume point."""
    return TRAIN_SEED_BASE + (1_000_003 * seed + num_timesteps) % (SEED_LIMIT - TRAIN_SEED_BASE - 10_000)


def make_training_env(
    config: SB3AgentConfig, world_model: str | os.PathLike | None, seed: int, device: torch.device | str = "cpu"
):
    """The SB3 training VecEnv: raw frames (Monitor-wrapped, so infos carry episode returns) -> [z, h] or pixels."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    vec_env_cls = SubprocVecEnv if config.vec_env == "subproc" and config.n_envs > 1 else DummyVecEnv
    env_kwargs = {"fast": config.fast_env, "max_episode_steps": config.max_episode_steps}
    if world_model is None:
        return make_vec_env(
            make_raw_env,
            config.n_envs,
            seed=seed,
            env_kwargs=env_kwargs,
            vec_env_cls=vec_env_cls,
            wrapper_class=wrap_pixels,
            wrapper_kwargs={"image_size": config.image_size, "frame_stack": config.frame_stack},
        )
    from sb3_worldmodel.wrappers import VecWorldModel

    venv = make_vec_env(make_raw_env, config.n_envs, seed=seed, env_kwargs=env_kwargs, vec_env_cls=vec_env_cls)
    return VecWorldModel(venv, world_model, device=device)


def build_model(algo: str, config: SB3AgentConfig, env, pixels: bool, seed: int, device, tensorboard_log: str):
    """A new SB3 PPO or DDPG with the paper's networks and hyperparameters."""
    from stable_baselines3 import DDPG, PPO

    extractor = PixelEncoderCNN if pixels else WorldModelExtractor
    policy_kwargs: dict[str, Any] = {
        "activation_fn": nn.ReLU,  # the paper's hidden layers are ReLU (SB3's PPO default is tanh)
        "features_extractor_class": extractor,
        "features_extractor_kwargs": {"features_dim": config.features_dim},
    }
    if algo == "ppo":
        assert isinstance(config, PPOConfig)
        rollout = config.n_steps * config.n_envs
        if rollout % config.batch_size:
            raise UserError(
                f"ppo config: n_steps x n_envs = {rollout} is not a multiple of batch_size {config.batch_size}"
            )
        policy_kwargs.update(
            net_arch={"pi": list(config.pi_arch), "vf": list(config.vf_arch)},
            share_features_extractor=config.share_features_extractor,
            log_std_init=config.log_std_init,
        )
        clip = StepDecaySchedule(
            config.clip_range, config.clip_range_min, config.clip_range_decay, config.timesteps, rollout
        )
        return PPO(
            "CnnPolicy" if pixels else "MlpPolicy",
            env,
            learning_rate=config.learning_rate,
            n_steps=config.n_steps,
            batch_size=config.batch_size,
            n_epochs=config.n_epochs,
            gamma=config.gamma,
            gae_lambda=config.gae_lambda,
            clip_range=clip,
            ent_coef=config.ent_coef,
            vf_coef=config.vf_coef,
            max_grad_norm=config.max_grad_norm,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            seed=seed,
            device=device,
        )
    assert isinstance(config, DDPGConfig)
    action_dim = int(np.prod(env.action_space.shape))
    noise = DecayingOUNoise(
        np.zeros(action_dim),
        np.full(action_dim, config.noise_sigma),
        theta=config.noise_theta,
        dt=config.noise_dt,
        scale=config.noise_scale,
        decay=config.noise_decay,
        min_scale=config.noise_scale_min,
    )
    policy_kwargs.update(
        net_arch={"pi": list(config.pi_arch), "qf": list(config.qf_arch)},
        action_embed_dim=config.action_embed_dim,
        stochastic_actor=config.stochastic_actor,
    )
    return DDPG(
        PaperDDPGPolicy,
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        action_noise=noise,
        policy_kwargs=policy_kwargs,
        tensorboard_log=tensorboard_log,
        seed=seed,
        device=device,
    )


def _train_sb3(
    algo: str,
    out_dir: Path,
    world_model: str | os.PathLike | None,
    config: SB3AgentConfig,
    seed: int,
    device: str,
    progress_bar: bool,
) -> Path:
    from stable_baselines3 import DDPG, PPO
    from stable_baselines3.common.utils import get_device

    pixels = world_model is None
    torch_device = get_device(device)
    previous = check_resume(out_dir, algo, world_model)
    model_path = out_dir / MODEL_FILES[algo]["last"]
    progress = (previous or {}).get("progress", {})
    done_steps = int(progress.get("timesteps", 0)) if previous and model_path.is_file() else 0
    if previous and previous.get("status") == "done" and done_steps >= config.timesteps:
        print(f"{out_dir}: already trained for {done_steps} timesteps; nothing to do")
        return out_dir
    info = new_agent_info(algo, out_dir, config, seed, world_model)
    if previous:
        info["created"] = previous.get("created", info["created"])
        info["progress"] = progress
    info["seeds"]["train_env"] = train_env_seed(seed, done_steps)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / AGENT_FILE, info)
    for name in ("episodes.csv", "selection.csv"):
        truncate_csv(out_dir / name, "timesteps", done_steps)

    env = make_training_env(config, world_model, info["seeds"]["train_env"], torch_device)
    try:
        if done_steps:
            model = {"ppo": PPO, "ddpg": DDPG}[algo].load(model_path, env=env, device=torch_device)
            replay = out_dir / "replay_buffer.pkl"
            if algo == "ddpg" and replay.is_file():
                model.load_replay_buffer(replay)
            if algo == "ppo":  # the decay schedule maps SB3's progress onto updates through the total timesteps
                rollout = model.n_steps * model.n_envs
                model.clip_range = StepDecaySchedule(
                    config.clip_range, config.clip_range_min, config.clip_range_decay, config.timesteps, rollout
                )
        else:
            model = build_model(algo, config, env, pixels, seed, torch_device, str(out_dir / "tb"))
        callbacks = [
            EpisodeCSVCallback(out_dir / "episodes.csv"),
            ModelSelectionCallback(out_dir, info, config, best_score=progress.get("best_score")),
        ]
        model.learn(
            max(0, config.timesteps - model.num_timesteps),
            callback=callbacks,
            progress_bar=progress_bar,
            reset_num_timesteps=not done_steps,
            tb_log_name=algo.upper(),
        )
    finally:
        env.close()
    model.save(model_path)
    info = read_agent_info(out_dir)
    info["status"] = "done"
    info["progress"]["timesteps"] = int(model.num_timesteps)
    # env steps this agent cost: training plus the model-selection episodes
    info["env_frames"] = int(model.num_timesteps) + int(info["progress"].get("eval_frames", 0))
    write_json(out_dir / AGENT_FILE, info)
    return out_dir


def truncate_csv(path: Path, column: str, last: int) -> None:
    """
    Drop the rows whose ``column`` is past ``last``: rows logged after the checkpoint a run resumes from
    (written just before an interruption), so the resumed run appends cleanly.
    """
    if not path.is_file():
        return
    with open(path, newline="") as file:
        rows = list(csv.reader(file))
    if not rows or column not in rows[0]:
        return
    index = rows[0].index(column)
    kept = [rows[0]] + [row for row in rows[1:] if row and float(row[index]) <= last]
    if len(kept) != len(rows):

        def write(tmp: str) -> None:
            with open(tmp, "w", newline="") as file:
                csv.writer(file).writerows(kept)

        atomic_write(path, write)


def _csv_appender(path: Path, header: list[str]) -> tuple[Any, Any]:
    new = not path.is_file() or path.stat().st_size == 0
    file = open(path, "a", newline="")  # noqa: SIM115 (kept open for the run)
    writer = csv.writer(file)
    if new:
        writer.writerow(header)
        file.flush()
    return file, writer


class EpisodeCSVCallback(BaseCallback):
    """
    Append every training episode's return to a CSV (the paper's Fig. 5), reading the ``infos[i]["episode"]``
    that SB3's Monitor adds: columns timesteps, env, return, length, seconds (since the run started).

    :param path: CSV file (appended to on resume)
    """

    HEADER = ["timesteps", "env", "return", "length", "seconds"]

    def __init__(self, path: str | os.PathLike, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.path = Path(path)
        self._file = None
        self._writer = None

    def _on_training_start(self) -> None:
        self._file, self._writer = _csv_appender(self.path, self.HEADER)

    def _on_step(self) -> bool:
        rows = [
            [self.num_timesteps, i, info["episode"]["r"], info["episode"]["l"], info["episode"]["t"]]
            for i, info in enumerate(self.locals["infos"])
            if "episode" in info
        ]
        if rows:
            self._writer.writerows(rows)
            self._file.flush()
        return True

    def _on_training_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class ModelSelectionCallback(BaseCallback):
    """
    The paper's model selection: every ``eval_every`` timesteps (and at the end) score the current policy on the
    fixed selection seeds with :func:`sb3_worldmodel.evaluate.evaluate_agent`, keep the best as
    ``best_model.zip``. Each check also saves ``model.zip`` (the checkpoint a rerun resumes from) and the
    progress in agent.json.

    :param agent_dir: the agent folder
    :param info: its agent.json content
    :param config: the run's config (eval_every, eval_episodes, eval_workers, max_episode_steps)
    :param best_score: best selection score of the run so far (resume)
    """

    def __init__(
        self,
        agent_dir: Path,
        info: dict[str, Any],
        config: SB3AgentConfig,
        best_score: float | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.agent_dir = agent_dir
        self.info = info
        self.config = config
        self.seeds = list(info["seeds"]["selection"])
        self.best_score = -math.inf if best_score is None else float(best_score)
        self.eval_frames = int(info.get("progress", {}).get("eval_frames", 0))
        self._next_eval = 0
        self._last_eval = -1
        self._agent: Agent | None = None
        self._file = None
        self._writer = None

    def _on_training_start(self) -> None:
        self._next_eval = (self.num_timesteps // self.config.eval_every + 1) * self.config.eval_every
        self._last_eval = self.num_timesteps
        self._file, self._writer = _csv_appender(
            self.agent_dir / "selection.csv", ["timesteps", "mean", "std", "min", "max", "best"]
        )
        if self.config.eval_workers == 0:
            from sb3_worldmodel.wrappers import load_world_model

            world_model = None
            if self.info["obs"] == OBS_WORLD_MODEL:
                world_model = load_world_model(resolve_world_model(self.info, self.agent_dir, False), "cpu")
            self._agent = Agent(self.info, self.model, world_model, self.agent_dir, "current")

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self._select()
            while self._next_eval <= self.num_timesteps:
                self._next_eval += self.config.eval_every
        return True

    def _on_training_end(self) -> None:
        if (
            self.num_timesteps != self._last_eval
            or not (self.agent_dir / MODEL_FILES[self.info["algo"]]["best"]).is_file()
        ):
            self._select()
        if self._file is not None:
            self._file.close()
            self._file = None

    def _select(self) -> None:
        from sb3_worldmodel.evaluate import evaluate_agent

        files = MODEL_FILES[self.info["algo"]]
        last = self.agent_dir / files["last"]
        self.model.save(last)
        if self.info["algo"] == "ddpg" and self.config.save_replay_buffer:
            self.model.save_replay_buffer(self.agent_dir / "replay_buffer.pkl")
        source: Agent | Path = self.agent_dir if self._agent is None else self._agent
        result = evaluate_agent(
            source,
            seeds=self.seeds,
            workers=self.config.eval_workers,
            which="last",
            max_episode_steps=self.config.max_episode_steps,
        )
        self.eval_frames += int(sum(result.lengths))
        improved = result.mean > self.best_score
        if improved:
            self.best_score = result.mean
            best = self.agent_dir / files["best"]
            atomic_write(best, lambda tmp: shutil.copyfile(last, tmp))
        self._last_eval = self.num_timesteps
        self._writer.writerow([self.num_timesteps, result.mean, result.std, result.min, result.max, self.best_score])
        self._file.flush()
        self.logger.record("eval/mean_return", result.mean)
        self.logger.record("eval/best_return", self.best_score)
        progress = {
            "timesteps": int(self.num_timesteps),
            "best_score": self.best_score,
            "eval_frames": self.eval_frames,
        }
        if improved:
            progress["best_timesteps"] = int(self.num_timesteps)
        info = read_agent_info(self.agent_dir)
        info.setdefault("progress", {}).update(progress)
        write_json(self.agent_dir / AGENT_FILE, info)
        self.info["progress"] = info["progress"]
