"""The smax suite's default runs (RES-QMIX, seed 0, every setting at its default: 200 000 steps,
``reward_scale`` 1) in one table: the greedy test return and test win rate over the last 10 test
rounds (mean ± the standard deviation over those rounds), and the run's process CPU and wall time.

    python docs/results/smax/defaults/summary.py   # -> the table in summary.md (commit its output)
"""
from pathlib import Path

import numpy as np

from res_core.app.metrics import BATTLE_WON_KEY
from res_core.app.report import load_run

HERE = Path(__file__).resolve().parent
MAPS = ("3m", "2s3z", "3s5z")
LAST_ROUNDS = 10


def mean_sd(values: np.ndarray) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}"


if __name__ == "__main__":
    print("| map | steps | test return, last 10 rounds | test win rate, last 10 rounds | CPU | wall |")
    print("|---|---|---|---|---|---|")
    for map_name in MAPS:
        run = load_run(HERE / map_name)
        # Run.series: one value per test round, at its test_t_env
        ret = mean_sd(run.series("test_return_mean")[1][-LAST_ROUNDS:])
        won = mean_sd(run.series(BATTLE_WON_KEY)[1][-LAST_ROUNDS:])
        end = run.rows[-1]
        print(f"| {map_name} | {end['t_env']} | {ret} | {won} | {end['cpu_s'] / 60:.1f} CPU-min | {end['time_s'] / 60:.1f} min |")
