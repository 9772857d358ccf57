"""A paper task behind the team-env protocol: the physics (:class:`PaperVecEnv`), the opponents,
the action order and sticky actions in one object.

Per step, for all N episodes at once: the team's chosen actions, sticky replacement
(``StickyActions``), one opponent call on the opponents' own observations (N, nO, dO) float32,
``world_actions`` (the action order) and one ``step_world``. Episodes never terminate; step 25
reports ``truncated`` (the time limit, bootstrapped), and the env runs on past it up to
``horizon`` steps (true_value's continuation).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from res_core.app.envs.base import (EnvInfo, Observation, SeedsLike, StepResult, StickyActions, as_episode_seeds,
                                    check_team_actions)
from res_core.app.envs.paper.actions import ACTION_ORDERS, world_actions
from res_core.app.envs.paper.opponent_policies import make_paper_opponent
from res_core.app.envs.paper.vec_env import EPISODE_LIMIT, PaperVecEnv

__all__ = ["PaperTeamEnv"]


class PaperTeamEnv:
    """N lockstep episodes of one paper task, seen from the learners.

    Args:
        task: predator_prey, physical_deception, world or covert_communication.
        n_envs: N >= 1.
        opponent: maddpg (the authors' pretrained networks), scripted or random.
        action_order: by_role or authors (``world_actions``).
        sticky_prob: p in [0, 1) of sticky actions.
        horizon: the most steps an episode may take (>= 25; more: the continuation past the limit).
            The opponents' and sticky actions' per-episode draws cover it, and their first t rows do
            not depend on it.
        physics: ``native`` or ``numpy`` (bit-identical).

    Seeds: ``seeds.env`` resets the worlds, ``seeds.opponent`` the opponents' streams,
    ``seeds.sticky`` the sticky coins.
    """

    can_continue = True

    def __init__(self, task: str, n_envs: int, *, opponent: str = "maddpg", action_order: str = "by_role",
                 sticky_prob: float = 0.0, horizon: int = EPISODE_LIMIT, physics: str = "native"):
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < EPISODE_LIMIT:
            raise ValueError(f"horizon: expected an int >= {EPISODE_LIMIT}, got {horizon!r}")
        self.world = PaperVecEnv(task, n_envs, episode_limit=None, physics=physics)
        self.task, self.action_order, self.horizon = task, action_order, horizon
        if action_order not in ACTION_ORDERS:
            raise ValueError(f"action_order: unknown order {action_order!r}; valid orders: {', '.join(ACTION_ORDERS)}")
        self.n_envs = self.world.n_envs
        w = self.world.info
        self.info = EnvInfo(n_agents=w.n_agents, n_actions=w.n_actions, obs_dim=w.obs_dim, state_dim=w.state_dim,
                            episode_limit=EPISODE_LIMIT)
        self.opponent = make_paper_opponent(task, opponent)
        self.sticky = StickyActions(sticky_prob, w.n_agents, horizon)
        self._opponent_idx = list(self.world.opponent_world_idx)
        self.t = 0

    def reset(self, seeds: SeedsLike) -> None:
        s = as_episode_seeds(seeds, self.n_envs)
        self.world.reset(s.env)
        self.opponent.reset(s.opponent, self.horizon)
        self.sticky.reset(s.sticky)
        self.t = 0

    def observe(self) -> Observation:
        return Observation(self.world.get_obs(), self.world.get_state(), self.world.get_avail_actions())

    def step(self, actions: np.ndarray) -> StepResult:
        chosen = check_team_actions(actions, self.n_envs, self.info)  # (N, n)
        if self.t >= self.horizon:
            raise RuntimeError(f"episode is over (horizon={self.horizon} steps): call reset(seeds)")
        executed = self.sticky.apply(chosen, self.t, self.world.get_avail_actions())  # (N, n)
        world_obs = self.world.world_obs()
        opp_obs = np.stack([world_obs[j] for j in self._opponent_idx], axis=1).astype(np.float32)  # (N, nO, dO)
        opp_actions = self.opponent.act(opp_obs, self.t)  # (N, nO)
        reward, terminated, _ = self.world.step_world(world_actions(self.task, executed, opp_actions, self.action_order))
        self.t += 1
        return StepResult(reward, terminated, np.full(self.n_envs, self.t == EPISODE_LIMIT))

    def close(self) -> None:
        """Nothing to release."""


def make_paper_team_env(options, n_envs: int, *, horizon: Optional[int], sticky_prob: float) -> PaperTeamEnv:
    """The registry's factory (``res_core.app.envs.registry.make_team_env``); horizon None: the limit."""
    return PaperTeamEnv(options.env, n_envs, opponent=options.opponent, action_order=options.action_order,
                        sticky_prob=sticky_prob, horizon=EPISODE_LIMIT if horizon is None else horizon)
