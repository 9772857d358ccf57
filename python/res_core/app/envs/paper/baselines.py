"""Reference teams for the paper suite: what a team that learned nothing scores.

"Defaults are results": a task's default budget must leave the learners clearly above a uniformly
random team playing the same opponent, and this module measures that random team.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from res_core.app.envs.paper.actions import world_actions
from res_core.app.envs.base import draw_per_episode
from res_core.app.envs.paper.opponent_policies import make_paper_opponent
from res_core.app.envs.paper.vec_env import EPISODE_LIMIT, PaperVecEnv

__all__ = ["RandomTeamEpisodes", "random_team_episodes"]

# Stream kinds of draw_per_episode used here (the opponents use their own generators).
_KIND_TEAM = 7


@dataclass(frozen=True)
class RandomTeamEpisodes:
    """Episodes of a uniformly random team.

    Attributes:
        returns: (E,) float64, the undiscounted team return (sum of the T team rewards).
        world_actions: (E, T, Na) int64, what every world agent executed (world order, fork encoding),
            e.g. for :func:`res_core.app.envs.paper.replay`.
    """

    returns: np.ndarray
    world_actions: np.ndarray

    def summary(self) -> tuple[float, float]:
        """(mean, standard error) of the returns."""
        r = self.returns
        return float(r.mean()), float(r.std(ddof=1) / np.sqrt(len(r))) if len(r) > 1 else float("nan")


def random_team_episodes(task: str, seeds: np.ndarray, *, opponent: str = "maddpg", action_order: str = "by_role",
                         n_steps: int = EPISODE_LIMIT) -> RandomTeamEpisodes:
    """Episodes where every learner takes a uniformly random action, against ``opponent``.

    Episode e resets the env from ``seeds[e]``; the team's actions come from
    ``numpy.random.default_rng([seeds[e], 7])`` and the opponent's randomness (if any) from its own
    per-episode streams of the same seed. All E episodes run in lockstep in one PaperVecEnv.

    Args:
        task: a paper task name (predator_prey, physical_deception, world, covert_communication).
        seeds: (E,) int, one per episode.
        opponent: maddpg (the paper's), scripted or random.
        action_order: by_role or authors (see :func:`res_core.app.envs.paper.world_actions`).
        n_steps: steps per episode (the paper's 25).
    """
    seeds = np.asarray(seeds)
    if seeds.ndim != 1 or len(seeds) == 0 or not np.issubdtype(seeds.dtype, np.integer):
        raise ValueError(f"seeds: expected a non-empty (E,) integer array, got shape {seeds.shape} of {seeds.dtype}")
    env = PaperVecEnv(task, len(seeds), episode_limit=n_steps)
    opp = make_paper_opponent(task, opponent)
    env.reset(seeds)
    opp.reset(seeds, n_steps)
    n, K = env.info.n_agents, env.info.n_actions
    team = draw_per_episode(seeds, n_steps, (n,), _KIND_TEAM, lambda g, s: g.integers(K, size=s))  # (E, T, n)
    returns = np.zeros(len(seeds))  # (E,)
    executed = np.zeros((len(seeds), n_steps, env.n_world_agents), np.int64)  # (E, T, Na)
    for t in range(n_steps):
        world_obs = env.world_obs()
        opp_obs = np.stack([world_obs[j] for j in env.opponent_world_idx], axis=1).astype(np.float32)  # (E, nO, dO)
        executed[:, t] = world_actions(task, team[:, t], opp.act(opp_obs, t), action_order)  # (E, Na)
        reward, _, _ = env.step_world(executed[:, t])  # (E,)
        returns += reward
    return RandomTeamEpisodes(returns=returns, world_actions=executed)
