"""MDN-RNN of Ha & Schmidhuber (2018): an LSTM over [z_t, a_t] predicting p(z_{t+1}), the reward and done."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

LSTMState = tuple[torch.Tensor, torch.Tensor]


class MDRNNOutput(NamedTuple):
    """Predictions for step t+1. Shapes for a (B, T) batch: mus and sigmas (B, T, K, Z), the rest (B, T[, K])."""

    mus: torch.Tensor
    sigmas: torch.Tensor
    log_pi: torch.Tensor
    reward: torch.Tensor
    done_logit: torch.Tensor


class MDRNN(nn.Module):
    """
    LSTM over the concatenation [z_t, a_t] with a linear head giving a mixture of ``n_gaussians`` diagonal
    Gaussians over z_{t+1} (means, standard deviations, mixing log-probabilities) plus a reward and a done logit.

    :param z_size: size of the VAE latent
    :param action_dim: size of the action
    :param hidden_size: LSTM hidden size (h in the 288-d observation [z, h])
    :param n_gaussians: mixture components
    """

    def __init__(self, z_size: int = 32, action_dim: int = 3, hidden_size: int = 256, n_gaussians: int = 5) -> None:
        super().__init__()
        self.z_size = z_size
        self.action_dim = action_dim
        self.hidden_size = hidden_size
        self.n_gaussians = n_gaussians
        self.lstm = nn.LSTM(z_size + action_dim, hidden_size, batch_first=True)
        self.head = nn.Linear(hidden_size, n_gaussians * (2 * z_size + 1) + 2)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> LSTMState:
        """h_0 = c_0 = 0, each (batch_size, hidden_size)."""
        device = device if device is not None else self.head.weight.device
        zeros = torch.zeros(batch_size, self.hidden_size, device=device)
        return zeros, zeros.clone()

    def _split_head(self, hidden: torch.Tensor) -> MDRNNOutput:
        out = self.head(hidden)
        k, z = self.n_gaussians, self.z_size
        mus = out[..., : k * z].unflatten(-1, (k, z))
        sigmas = out[..., k * z : 2 * k * z].unflatten(-1, (k, z)).exp()
        log_pi = F.log_softmax(out[..., 2 * k * z : 2 * k * z + k], dim=-1)
        return MDRNNOutput(mus, sigmas, log_pi, out[..., -2], out[..., -1])

    def forward(
        self, z: torch.Tensor, actions: torch.Tensor, state: LSTMState | None = None
    ) -> tuple[MDRNNOutput, LSTMState]:
        """
        Run over whole sequences.

        :param z: latents (B, T, z_size)
        :param actions: actions (B, T, action_dim)
        :param state: optional (h, c), each (B, hidden_size); zeros when None
        :return: predictions for every step and the final (h, c)
        """
        lstm_state = None if state is None else (state[0].unsqueeze(0), state[1].unsqueeze(0))
        hidden, (h, c) = self.lstm(torch.cat([z, actions], dim=-1), lstm_state)
        return self._split_head(hidden), (h.squeeze(0), c.squeeze(0))

    def step(self, z: torch.Tensor, action: torch.Tensor, state: LSTMState) -> LSTMState:
        """
        One-step cell sharing the LSTM's weights: (z_t, a_t, (h_t, c_t)) -> (h_{t+1}, c_{t+1}).

        :param z: latents (B, z_size)
        :param action: actions (B, action_dim)
        :param state: (h, c), each (B, hidden_size)
        """
        lstm = self.lstm
        return torch.lstm_cell(
            torch.cat([z, action], dim=-1),
            state,
            lstm.weight_ih_l0,
            lstm.weight_hh_l0,
            lstm.bias_ih_l0,
            lstm.bias_hh_l0,
        )

    def predict(self, state: LSTMState) -> MDRNNOutput:
        """Predictions for the next step from a state returned by :meth:`step`."""
        return self._split_head(state[0])


def gmm_nll(z_next: torch.Tensor, mus: torch.Tensor, sigmas: torch.Tensor, log_pi: torch.Tensor) -> torch.Tensor:
    """
    Negative log-likelihood of z_next under the Gaussian mixture (the paper's eq. 7), averaged over all
    leading dimensions. Computed in log space with logsumexp, so it stays finite for far-off targets.

    :param z_next: targets (..., Z)
    :param mus: means (..., K, Z)
    :param sigmas: standard deviations (..., K, Z)
    :param log_pi: mixing log-probabilities (..., K)
    """
    z = z_next.unsqueeze(-2)
    log_prob = -0.5 * ((z - mus) / sigmas).pow(2) - sigmas.log() - 0.5 * math.log(2 * math.pi)
    return -torch.logsumexp(log_pi + log_prob.sum(dim=-1), dim=-1).mean()


class MDRNNLoss(NamedTuple):
    total: torch.Tensor
    gmm: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor


def mdrnn_loss(
    output: MDRNNOutput,
    z_next: torch.Tensor,
    rewards: torch.Tensor,
    dones: torch.Tensor,
    reward_weight: float = 1.0,
    done_weight: float = 1.0,
) -> MDRNNLoss:
    """
    GMM negative log-likelihood + ``reward_weight`` x reward MSE + ``done_weight`` x done BCE.

    :param output: the MDRNN's predictions for steps 1..T
    :param z_next: the latents of steps 1..T (B, T, Z)
    :param rewards: rewards received on each transition (B, T)
    :param dones: whether each transition ended the episode (B, T), 0/1
    """
    gmm = gmm_nll(z_next, output.mus, output.sigmas, output.log_pi)
    reward = F.mse_loss(output.reward, rewards)
    done = F.binary_cross_entropy_with_logits(output.done_logit, dones.float())
    return MDRNNLoss(gmm + reward_weight * reward + done_weight * done, gmm, reward, done)
