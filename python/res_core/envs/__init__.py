"""Environment layer: the paper's four multi-agent particle tasks (mpe2) as
PyMARL-style team environments with fixed opponents.

>>> from res_core.envs import make_env
>>> env = make_env("predator_prey", opponent="scripted", sticky_prob=0.0, seed=0)
>>> env.info.n_agents, env.info.n_actions, env.info.obs_dim, env.info.state_dim
(3, 5, 16, 62)
"""

from res_core.envs.mpe import (
    ENV_NAMES,
    EPISODE_LIMIT,
    OPPONENT_NAMES,
    TEAM_REWARD_AGENT,
    EnvInfo,
    StepRecord,
    TeamEnv,
    make_env,
)

__all__ = [
    "ENV_NAMES",
    "EPISODE_LIMIT",
    "OPPONENT_NAMES",
    "TEAM_REWARD_AGENT",
    "EnvInfo",
    "StepRecord",
    "TeamEnv",
    "make_env",
]
