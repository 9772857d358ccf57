"""A tiny deterministic team task behind the team-env protocol, for tests of the loop.

Two agents, three actions (action 2 of agent 0 is never available); reward 1 when every agent picks
action 0 (or ``rewards[t]`` when given); observations are fresh noise from the episode's seed at
every step (no time feature: with bootstrapping at the time limit, one makes QMIX extrapolate and
diverge). ``terminate_at``: every episode reaches a terminal state on that step.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from res_core.app.envs.base import EnvInfo, Observation, StepResult, as_episode_seeds, check_team_actions


class FakeTeamEnv:
    can_continue = False

    def __init__(self, n_envs: int = 1, limit: int = 5, rewards: Optional[Sequence[float]] = None,
                 terminate_at: Optional[int] = None):
        self.n_envs, self.rewards, self.terminate_at = n_envs, rewards, terminate_at
        self.info = EnvInfo(n_agents=2, n_actions=3, obs_dim=4, state_dim=6, episode_limit=limit)
        self._avail = np.ones((2, 3), bool)
        self._avail[0, 2] = False
        self.t, self.closed = 0, False
        self.reset(np.zeros(n_envs, np.int64))

    def reset(self, seeds) -> None:
        s = as_episode_seeds(seeds, self.n_envs)
        self._rngs = [np.random.default_rng(int(x)) for x in s.env]
        self._obs = np.stack([g.standard_normal((2, 4)).astype(np.float32) for g in self._rngs])  # (N, 2, 4)
        self._running = np.ones(self.n_envs, bool)
        self.t = 0

    def observe(self) -> Observation:
        return Observation(self._obs.copy(), self._obs.reshape(self.n_envs, -1)[:, :6].copy(),
                           np.broadcast_to(self._avail, (self.n_envs, 2, 3)).copy())

    def step(self, actions) -> StepResult:
        a = check_team_actions(actions, self.n_envs, self.info)
        assert self._avail[np.arange(2), a].all(), a
        if self.rewards is not None:
            r = np.full(self.n_envs, float(self.rewards[self.t]))
        else:
            r = (a == 0).all(axis=1).astype(np.float64)
        r = np.where(self._running, r, 0.0)
        self.t += 1
        for e, g in enumerate(self._rngs):
            if self._running[e]:
                self._obs[e] = g.standard_normal((2, 4)).astype(np.float32)
        terminated = np.full(self.n_envs, self.terminate_at is not None and self.t == self.terminate_at) & self._running
        truncated = np.full(self.n_envs, self.t >= self.info.episode_limit) & self._running & ~terminated
        self._running &= ~(terminated | truncated)
        return StepResult(r, terminated, truncated)

    def close(self) -> None:
        self.closed = True


def fake_make_env(cfg, n_envs: int, horizon, train: bool, **kw) -> FakeTeamEnv:
    """A ``train(make_env=...)`` factory of FakeTeamEnvs."""
    return FakeTeamEnv(n_envs, **kw)
