"""The random-team baseline of the pursuit report: 100 episodes of SISL's pursuit_v6 (max_cycles
100) through the generic PettingZoo adapter, every pursuer uniform among its available actions
(``random_team_returns``, team seed 7), episode seeds 1000-1099 in one batch of 100.

    python docs/results/pursuit/random_team.py      # prints mean ± standard error (n=100)
"""
import numpy as np

from res_core.app.envs.pettingzoo import PettingZooTeamEnv
from res_core.app.evaluate import random_team_returns

SEEDS = np.arange(1000, 1100)

if __name__ == "__main__":
    env = PettingZooTeamEnv("pettingzoo.sisl.pursuit_v6", len(SEEDS), env_kwargs={"max_cycles": 100})
    returns = random_team_returns(env, SEEDS)  # (100,)
    print(f"random team: {returns.mean():.2f} ± {returns.std(ddof=1) / np.sqrt(len(returns)):.2f} "
          f"(standard error, n={len(returns)})")
