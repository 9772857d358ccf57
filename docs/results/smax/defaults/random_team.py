"""The random-team baselines of the smax suite's defaults: 500 battles per map, every ally uniform
among its available actions (``random_team_returns``, team seed 7), episode seeds 1000-1499 in one
batch, SMAX's own reward scale (``reward_scale`` 1, the default).

    python docs/results/smax/defaults/random_team.py   # per map: return and win rate, ± standard error
"""
import numpy as np

from res_core.app.envs.smax import SmaxVecEnv
from res_core.app.evaluate import random_team_returns

SEEDS = np.arange(1000, 1500)
MAPS = ("3m", "2s3z", "3s5z")


def standard_error(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(len(x)))


if __name__ == "__main__":
    for map_name in MAPS:
        env = SmaxVecEnv(map_name, len(SEEDS))
        returns = random_team_returns(env, SEEDS)  # (500,)
        won = env.battle_won.astype(np.float64)  # (500,): each battle's outcome once it ended
        print(f"{map_name}: return {returns.mean():.3f} ± {standard_error(returns):.3f}, "
              f"win rate {won.mean():.3f} ± {standard_error(won):.3f} (standard error, n={len(SEEDS)})")
