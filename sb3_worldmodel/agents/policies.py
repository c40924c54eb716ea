"""
The paper's networks and schedules on SB3: the Linear(288 -> 512) features extractor, the DDPG actor with a
learnt sigma and the critic with a 512-unit action layer, decaying Brownian (OU) noise and PPO's decaying clip range.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.td3.policies import Actor, TD3Policy
from torch import nn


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
