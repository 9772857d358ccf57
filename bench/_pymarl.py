"""Baselines in the structure of PyMARL and of the RES authors' released learner, for timing.

* `QMixer`: PyMARL's QMIX mixer (hypernetworks `hyper_w_1`, `hyper_b_1`, `hyper_w_final`, `V`;
  `hypernet_layers=2`, `hypernet_embed=64` as PyMARL's qmix.yaml), with a `weights(states)`
  method giving the per-state `QMixWeights` that res_core's fused kernel takes.
* `authors_loop_target`: the RES target as the authors' learner builds it: for every agent i and
  action j, the joint action "greedy for everyone, j for agent i", its utilities gathered and a
  full mixer call (hypernetworks included) on it, for the current and the target mixer
  (2·n·K mixer calls), then a masked softmax over the n·K entries.
* `pymarl_td_lambda`: PyMARL's `build_td_lambda_targets` (a Python loop over time), and the
  analogous Python time loops for the discounted return and the truncation-aware lambda-return.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from res_core import QMixWeights


class QMixer(nn.Module):
    """PyMARL's QMixer (modules/mixers/qmix.py), two-layer hypernetworks."""

    def __init__(self, n_agents: int, state_dim: int, embed_dim: int = 32, hypernet_embed: int = 64):
        super().__init__()
        self.n_agents, self.state_dim, self.embed_dim = n_agents, state_dim, embed_dim
        self.hyper_w_1 = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(),
                                       nn.Linear(hypernet_embed, embed_dim * n_agents))
        self.hyper_w_final = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(),
                                           nn.Linear(hypernet_embed, embed_dim))
        self.hyper_b_1 = nn.Linear(state_dim, embed_dim)
        self.V = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        # PyMARL, line for line: agent_qs (B, T, n), states (B, T, state_dim) -> (B, T, 1)
        bs = agent_qs.size(0)
        states = states.reshape(-1, self.state_dim)
        agent_qs = agent_qs.view(-1, 1, self.n_agents)
        w1 = torch.abs(self.hyper_w_1(states))
        b1 = self.hyper_b_1(states)
        w1 = w1.view(-1, self.n_agents, self.embed_dim)
        b1 = b1.view(-1, 1, self.embed_dim)
        hidden = F.elu(torch.bmm(agent_qs, w1) + b1)
        w_final = torch.abs(self.hyper_w_final(states))
        w_final = w_final.view(-1, self.embed_dim, 1)
        v = self.V(states).view(-1, 1, 1)
        y = torch.bmm(hidden, w_final) + v
        return y.view(bs, -1, 1)

    def weights(self, states: torch.Tensor) -> QMixWeights:
        """Per-state mixing weights (what res_core.compat.pymarl_qmix_weights builds)."""
        lead = states.shape[:-1]
        return QMixWeights(
            torch.abs(self.hyper_w_1(states)).reshape(*lead, self.n_agents, self.embed_dim),
            self.hyper_b_1(states),
            torch.abs(self.hyper_w_final(states)),
            self.V(states).squeeze(-1),
        )


@torch.no_grad()
def authors_loop_target(agent_qs, target_agent_qs, states, mixer, target_mixer, beta, avail_actions=None):
    """The RES target with the authors' loop structure: 2·n·K full mixer calls.

    agent_qs, target_agent_qs: (B, T, n, K) (current / target network at s'); states (B, T, sd).
    Returns (B, T), the same numbers as res_core.qmix_subspace_target(dedup=False).
    """
    n, k = agent_qs.shape[-2:]
    q = agent_qs
    if avail_actions is not None:
        q = q.masked_fill(~avail_actions, -9999999.0)
    greedy = q.argmax(dim=3, keepdim=True)  # (B, T, n, 1)
    logits, values = [], []
    for i in range(n):
        for j in range(k):
            actions = greedy.clone()
            actions[:, :, i] = j
            chosen = torch.gather(agent_qs, 3, actions).squeeze(3)  # (B, T, n)
            target_chosen = torch.gather(target_agent_qs, 3, actions).squeeze(3)
            logits.append(mixer(chosen, states))  # (B, T, 1)
            values.append(target_mixer(target_chosen, states))
    logits = torch.cat(logits, dim=2)  # (B, T, n·K), entry i·K + j
    values = torch.cat(values, dim=2)
    z = beta * logits
    if avail_actions is not None:
        z = z.masked_fill(~avail_actions.reshape(*z.shape), float("-inf"))
    weights = torch.softmax(z, dim=2)
    return (weights * values).sum(2)


def pymarl_td_lambda(rewards, terminated, mask, target_qs, gamma, td_lambda):
    """PyMARL's utils/rl_utils.build_td_lambda_targets: (B, T-1, 1) x3, (B, T, A) -> (B, T-1, A)."""
    ret = target_qs.new_zeros(*target_qs.shape)
    ret[:, -1] = target_qs[:, -1] * (1 - torch.sum(terminated, dim=1))
    for t in range(ret.shape[1] - 2, -1, -1):
        ret[:, t] = td_lambda * gamma * ret[:, t + 1] \
            + mask[:, t] * (rewards[:, t] + (1 - td_lambda) * gamma * target_qs[:, t + 1] * (1 - terminated[:, t]))
    return ret[:, 0:-1]


def pymarl_discounted_returns(rewards, mask, gamma):
    """The same Python time loop for R_t = r_t + gamma·R_(t+1), cut where mask is 0: (B, T, 1)."""
    ret = rewards.new_zeros(*rewards.shape)
    running = rewards.new_zeros(rewards.shape[0], rewards.shape[2])
    for t in range(rewards.shape[1] - 1, -1, -1):
        running = mask[:, t] * (rewards[:, t] + gamma * running)
        ret[:, t] = running
    return ret


def pymarl_lambda_returns(rewards, next_values, terminated, mask, gamma, td_lambda):
    """The same Python time loop for truncation-aware lambda-returns: all (B, T, 1)."""
    ret = rewards.new_zeros(*rewards.shape)
    nxt = next_values[:, -1]
    nxt_valid = torch.zeros_like(mask[:, -1])
    for t in range(rewards.shape[1] - 1, -1, -1):
        tail = nxt_valid * nxt + (1 - nxt_valid) * next_values[:, t]
        g = rewards[:, t] + gamma * (1 - terminated[:, t]) * ((1 - td_lambda) * next_values[:, t] + td_lambda * tail)
        g = mask[:, t] * g
        ret[:, t] = g
        nxt, nxt_valid = g, mask[:, t]
    return ret
