"""The smax suite's default runs (RES-QMIX, seed 0, every setting at its default: 200 000 steps,
``reward_scale`` 1) in one table: the greedy test return and test win rate over the last 10 test
rounds (mean ± the standard deviation over those rounds), and the run's process CPU and wall time.

    python docs/results/smax/defaults/summary.py   # -> the table in summary.md (commit its output)
"""
from pathlib import Path

import numpy as np

from res_core.app.metrics import BATTLE_WON_KEY
from res_core.app.rundir import read_metrics

HERE = Path(__file__).resolve().parent
MAPS = ("3m", "2s3z", "3s5z")
LAST_ROUNDS = 10


def test_rounds(rows: list[dict]) -> list[dict]:
    """One row per test round (a round's metrics repeat on the log rows until the next round)."""
    rounds: list[dict] = []
    for r in rows:
        if r.get(BATTLE_WON_KEY) is not None and (not rounds or rounds[-1]["test_t_env"] != r["test_t_env"]):
            rounds.append(r)
    return rounds


def mean_sd(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}"


if __name__ == "__main__":
    print("| map | steps | test return, last 10 rounds | test win rate, last 10 rounds | CPU | wall |")
    print("|---|---|---|---|---|---|")
    for map_name in MAPS:
        rows = read_metrics(HERE / map_name, missing_ok=False)
        last = test_rounds(rows)[-LAST_ROUNDS:]
        ret = mean_sd([r["test_return_mean"] for r in last])
        won = mean_sd([r[BATTLE_WON_KEY] for r in last])
        end = rows[-1]
        print(f"| {map_name} | {end['t_env']} | {ret} | {won} | {end['cpu_s'] / 60:.1f} CPU-min | {end['time_s'] / 60:.1f} min |")
