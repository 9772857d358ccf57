"""Acting for N teams: the DRQN's hidden state, the last actions and epsilon-greedy selection.

The controller owns everything that acting carries from step to step; the learner only consumes
batches, and the collector (``res_core.app.collect``) does not know which env it drives.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

import res_core
from res_core.app.envs.base import draw_per_episode
from res_core.nn import RNNAgent

__all__ = ["Controller"]


class Controller:
    """Epsilon-greedy acting of one DRQN agent network for N teams of n agents.

    Per step, for all N·n agents at once: one ``drqn_step`` (``agent.actor``) on the observations and
    the one-hot last actions, one ``res_core.greedy_actions`` over the available actions (ties:
    lowest index), then exploration. Episode e explores with ``default_rng([explore_seeds[e], 0])``
    (the epsilon coin, (T, n) uniforms) and ``default_rng([explore_seeds[e], 1])`` (the random
    action: argmax of (T, n, K) uniforms over the available actions), drawn at ``start``.

    Args:
        agent: the network (its parameters are read in place: updates are seen at the next ``start``).
        n_envs: N.
        backend: res_core operator backend ("auto", "rust", "torch").
    """

    def __init__(self, agent: RNNAgent, n_envs: int, backend: str = "auto"):
        self.agent, self.n_envs, self.backend = agent, n_envs, backend
        self._epsilon, self._explore_steps = 0.0, 0
        self.start()

    def start(self, explore_seeds: Optional[np.ndarray] = None, epsilon: float = 0.0, explore_steps: int = 0) -> None:
        """New episodes: zero hidden state, no last actions; explore with ``epsilon`` during their
        first ``explore_steps`` steps (explore_seeds None or epsilon 0: greedy)."""
        self.actor = self.agent.actor(self.n_envs, self.backend)
        self.restart_memory()
        self._epsilon = float(epsilon) if explore_seeds is not None else 0.0
        self._explore_steps = explore_steps if self._epsilon > 0.0 else 0
        if self._explore_steps:
            n, K = self.agent.n_agents, self.agent.n_actions
            self._coin = draw_per_episode(explore_seeds, explore_steps, (n,), 0, lambda g, s: g.random(s))  # (N, T, n)
            self._scores = draw_per_episode(explore_seeds, explore_steps, (n, K), 1, lambda g, s: g.random(s))  # (N, T, n, K)

    def restart_memory(self) -> None:
        """Forget the recurrent state and the last actions, as at an episode's start."""
        self.hidden = self.actor.initial_hidden()  # (N, n, H)
        self.last_actions = np.full((self.n_envs, self.agent.n_agents), -1, np.int64)  # (N, n)

    @torch.no_grad()
    def act(self, obs: np.ndarray, avail: np.ndarray, t: int) -> np.ndarray:
        """obs (N, n, d) float32, avail (N, n, K) bool at step t -> chosen actions (N, n) int64."""
        N, n, K = self.n_envs, self.agent.n_agents, self.agent.n_actions
        qs, self.hidden = self.actor.step(obs, self.last_actions, self.hidden)  # (N, n, K)
        chosen = res_core.greedy_actions(torch.from_numpy(qs).reshape(N * n, K), torch.from_numpy(avail).reshape(N * n, K),
                                         backend=self.backend).numpy().reshape(N, n)  # (N, n)
        if t < self._explore_steps:
            random_actions = np.where(avail, self._scores[:, t], -1.0).argmax(axis=2)  # (N, n)
            chosen = np.where(self._coin[:, t] < self._epsilon, random_actions, chosen)
        self.last_actions = chosen
        return chosen
