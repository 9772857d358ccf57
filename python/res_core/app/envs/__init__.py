"""Team environments: the protocol every suite implements (``base``), the suites (``registry``),
the paper's four particle tasks (``paper``), mpe2 (``mpe2``) and any PettingZoo ParallelEnv
(``pettingzoo``). mpe2 and pettingzoo are imported only when one of their envs is built.

>>> import numpy as np
>>> from res_core.app.envs import EnvOptions, make_team_env
>>> env = make_team_env(EnvOptions("paper", "predator_prey", "maddpg"), n_envs=4)
>>> env.reset(np.arange(4))
>>> ob = env.observe(); ob.obs.shape, ob.state.shape, ob.avail.shape
((4, 3, 16), (4, 62), (4, 3, 5))
"""

from res_core.app.envs.base import EnvInfo, EpisodeSeeds, Observation, StepResult, TeamVecEnv
from res_core.app.envs.registry import PARTICLE_TASKS, SUITES, EnvOptions, Suite, make_team_env

__all__ = ["EnvInfo", "EnvOptions", "EpisodeSeeds", "Observation", "PARTICLE_TASKS", "SUITES", "StepResult", "Suite",
           "TeamVecEnv", "make_team_env"]
