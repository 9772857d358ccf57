"""The RES paper's four particle tasks, as the authors' MPE fork computes them, batched over N
environments in float64: the physics step in the Rust kernels, bit-identical to its numpy transcription
(:mod:`.physics`), the rest in numpy (spec: ``paper-particle-tasks.md``; reference data:
``tests/data/paper_mpe``).

=====================  ================  =====================  ===================
our name               authors' scenario learners (world idx)   opponents (world idx)
=====================  ================  =====================  ===================
predator_prey          simple_tag        predators 0, 1, 2       prey 3
world                  simple_world      predators 0..3          prey 4, 5
physical_deception     simple_adversary  good agents 1, 2        adversary 0
covert_communication   simple_crypto     Bob 1, Alice 2          Eve 0
=====================  ================  =====================  ===================

>>> import numpy as np
>>> from res_core.app.envs.paper import PaperVecEnv
>>> env = PaperVecEnv("predator_prey", 8)
>>> env.reset(np.arange(8))
>>> env.get_obs().shape, env.get_state().shape
((8, 3, 16), (8, 62))
"""

from res_core.app.envs.paper.actions import ACTION_ORDERS, world_actions
from res_core.app.envs.paper.baselines import RandomTeamEpisodes, random_team_episodes
from res_core.app.envs.paper.replay import replay
from res_core.app.envs.paper.tasks import SCENARIO_OF, TASK_NAMES, PaperTask, get_task
from res_core.app.envs.paper.vec_env import EPISODE_LIMIT, PaperVecEnv
from res_core.app.envs.paper.opponent_policies import PAPER_OPPONENT_NAMES, load_opponents, make_paper_opponent

__all__ = [
    "ACTION_ORDERS",
    "EPISODE_LIMIT",
    "SCENARIO_OF",
    "TASK_NAMES",
    "PaperTask",
    "PAPER_OPPONENT_NAMES",
    "PaperVecEnv",
    "RandomTeamEpisodes",
    "get_task",
    "load_opponents",
    "make_paper_opponent",
    "random_team_episodes",
    "replay",
    "world_actions",
]
