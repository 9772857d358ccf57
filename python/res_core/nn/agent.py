"""The paper's DRQN agent network, shared by all agents of a team (PyMARL's ``RNNAgent``).

fc(input -> 64) + ReLU, GRU (64), fc(64 -> K). The input of agent a at step t is its observation,
the one-hot of its previous action (zeros at t = 0) and its own one-hot id, so one set of parameters
serves every agent.

The GRU is an ``nn.GRU`` used both step by step (rollouts, sequence length 1) and over whole
episodes (training, one fused call for all T+1 steps); both paths compute the same function.
It runs time-major (``batch_first=False``) on a contiguous (T, B*n, H) input: see ``forward``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RNNAgent(nn.Module):
    def __init__(self, obs_dim: int, n_agents: int, n_actions: int, rnn_hidden_dim: int = 64):
        super().__init__()
        self.obs_dim = obs_dim
        self.n_agents = n_agents
        self.n_actions = n_actions
        self.rnn_hidden_dim = rnn_hidden_dim
        self.input_dim = obs_dim + n_actions + n_agents
        self.fc1 = nn.Linear(self.input_dim, rnn_hidden_dim)
        # Time-major (the parameters and state_dict keys are those of batch_first=True).
        self.rnn = nn.GRU(rnn_hidden_dim, rnn_hidden_dim)
        self.fc2 = nn.Linear(rnn_hidden_dim, n_actions)

    def build_inputs(self, obs: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """obs (..., n, obs_dim) float, last_actions (..., n) int64 (-1 = none) -> (..., n, input_dim)."""
        last_onehot = F.one_hot(last_actions.clamp(min=0), self.n_actions).to(obs.dtype)  # (..., n, K)
        last_onehot = last_onehot * (last_actions >= 0).unsqueeze(-1).to(obs.dtype)  # zeros where no action yet
        ids = torch.eye(self.n_agents, dtype=obs.dtype, device=obs.device)  # (n, n)
        ids = ids.expand(*obs.shape[:-2], self.n_agents, self.n_agents)  # (..., n, n)
        return torch.cat([obs, last_onehot, ids], dim=-1)  # (..., n, obs_dim + K + n)

    def init_hidden(self, batch_size: int) -> torch.Tensor:
        """Zero hidden state for ``batch_size`` teams: (batch_size, n, H)."""
        return torch.zeros(batch_size, self.n_agents, self.rnn_hidden_dim)

    def forward(self, inputs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Run a sequence.

        inputs (B, T, n, input_dim), hidden (B, n, H) -> agent_qs (B, T, n, K), next hidden (B, n, H).
        """
        B, T, n, _ = inputs.shape
        x = F.relu(self.fc1(inputs))  # (B, T, n, H)
        # Time-major and contiguous, row b*n + a = agent a of team b. The GRU's input projection
        # x W_ih^T is one (T*B*n, H) x (H, 3H) mm only on a contiguous input: on batch_first's
        # transposed view, aten's matmul under autograd expands W_ih to a (T, H, 3H) bmm instead
        # (measured ~4x slower, and a reduction over T in backward). Same numbers either way.
        x = x.transpose(0, 1).reshape(T, B * n, self.rnn_hidden_dim)  # (T, B*n, H)
        h0 = hidden.reshape(1, B * n, self.rnn_hidden_dim)  # (1, B*n, H)
        out, h = self.rnn(x, h0)  # out (T, B*n, H), h (1, B*n, H)
        qs = self.fc2(out)  # (T, B*n, K)
        qs = qs.reshape(T, B, n, self.n_actions).transpose(0, 1)  # (B, T, n, K) (a view)
        return qs, h.reshape(B, n, self.rnn_hidden_dim)  # (B, T, n, K), (B, n, H)

    def step(self, inputs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: inputs (B, n, input_dim), hidden (B, n, H) -> agent_qs (B, n, K), hidden (B, n, H)."""
        qs, h = self.forward(inputs.unsqueeze(1), hidden)  # (B, 1, n, K)
        return qs.squeeze(1), h  # (B, n, K), (B, n, H)
