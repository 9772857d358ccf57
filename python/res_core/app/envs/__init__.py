"""Environment layer: the paper's four multi-agent particle tasks as PyMARL-style team environments.

* ``res_core.app.envs.paper``: the tasks as the RES authors' MPE fork computes them, batched over N
  environments, with the published MADDPG opponents (the default suite of res-train).
* ``res_core.app.envs.make_env`` and the other names below: the mpe2 (PettingZoo) versions, one
  environment at a time. They are imported on first use, so the paper suite works without mpe2
  (or with an mpe2 release the adapters do not support).

>>> from res_core.app.envs import make_env
>>> env = make_env("predator_prey", opponent="scripted", sticky_prob=0.0, seed=0)
>>> env.info.n_agents, env.info.n_actions, env.info.obs_dim, env.info.state_dim
(3, 5, 16, 62)
"""

from res_core.app.envs.spec import EnvInfo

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

_FROM_MPE = ("ENV_NAMES", "EPISODE_LIMIT", "OPPONENT_NAMES", "TEAM_REWARD_AGENT", "StepRecord", "TeamEnv", "make_env")


def __getattr__(name: str):
    if name in _FROM_MPE:
        from res_core.app.envs import mpe  # raises UnsupportedMPE2Error (an ImportError) naming the supported range

        return getattr(mpe, name)
    raise AttributeError(f"module 'res_core.app.envs' has no attribute {name!r}")
