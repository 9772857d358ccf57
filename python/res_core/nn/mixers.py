"""Mixing networks: QMIX (monotonic, hypernetwork weights) and VDN (sum).

``QMixer.weights(states)`` returns the per-state mixing weights as a ``res_core.QMixWeights``
so that the fused Rust kernels (``qmix_subspace_target``, ``full_space_target``) can evaluate
Q_tot(s, u) = elu(q(u) . w1 + b1) . w2 + b2 on many joint actions without materialising them.
``QMixer.forward`` evaluates the same formula with autograd for the chosen joint action.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

import res_core


class QMixer(nn.Module):
    """PyMARL's QMixer with two-layer hypernetworks (hypernet_embed 64) and embedding 32.

    w1 = |hyper_w1(s)| (n, E), b1 = hyper_b1(s) (E), w2 = |hyper_w2(s)| (E), b2 = V(s) (scalar).
    """

    def __init__(self, n_agents: int, state_dim: int, mixing_embed_dim: int = 32, hypernet_embed: int = 64):
        super().__init__()
        self.n_agents = n_agents
        self.state_dim = state_dim
        self.embed_dim = mixing_embed_dim
        E = mixing_embed_dim
        self.hyper_w_1 = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, E * n_agents))
        self.hyper_w_final = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, E))
        self.hyper_b_1 = nn.Linear(state_dim, E)
        self.V = nn.Sequential(nn.Linear(state_dim, E), nn.ReLU(), nn.Linear(E, 1))

    def weights(self, states: torch.Tensor) -> "res_core.QMixWeights":
        """states (..., state_dim) -> QMixWeights(w1 (..., n, E), b1 (..., E), w2 (..., E), b2 (...))."""
        lead = states.shape[:-1]
        # One row per state: on a non-contiguous (..., S) slice such as states[:, 1:], nn.Linear
        # runs a bmm with the weight expanded per batch, ~2x slower than one addmm.
        flat = states.reshape(-1, self.state_dim)  # (M, S)
        w1 = torch.abs(self.hyper_w_1(flat)).reshape(*lead, self.n_agents, self.embed_dim)  # (..., n, E)
        b1 = self.hyper_b_1(flat).reshape(*lead, self.embed_dim)  # (..., E)
        w2 = torch.abs(self.hyper_w_final(flat)).reshape(*lead, self.embed_dim)  # (..., E)
        b2 = self.V(flat).reshape(lead)  # (...)
        return res_core.QMixWeights(w1, b1, w2, b2)

    @staticmethod
    def mix(agent_qs: torch.Tensor, w: "res_core.QMixWeights") -> torch.Tensor:
        """agent_qs (..., n) with weights of the same leading shape -> Q_tot (...)."""
        # q·w1 as a broadcast product and sum over n: with n ~ 3 the einsum's batched matmul of
        # (1, n)·(n, E) blocks costs ~2.5x more, forward and backward
        hidden = F.elu((agent_qs.unsqueeze(-1) * w.w1).sum(-2) + w.b1)  # (..., n, E) -> (..., E)
        return (hidden * w.w2).sum(-1) + w.b2  # (...)

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """agent_qs (..., n) (the chosen actions' utilities), states (..., state_dim) -> Q_tot (...)."""
        return self.mix(agent_qs, self.weights(states))


class VDNMixer(nn.Module):
    """Q_tot = sum of the agents' utilities (no parameters, ``states`` ignored)."""

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor | None = None) -> torch.Tensor:
        return agent_qs.sum(-1)  # (..., n) -> (...)
