#!/usr/bin/env python
"""How far a learner's bootstrapping can have reached: Q_tot against the k-step value, per run.

    python docs/results/paper/target_horizon.py SWEEP_DIR [SWEEP_OR_RUN_DIR ...]

A frozen target network backs the value up by one Bellman step per target period: fitted to its
target r + γ·Q_target(s'), the network after k target updates has the horizon of k steps. A team
earning r̄ per step can then be valued at most at about the k-step value
r̄·(1 − γ^k)/(1 − γ), not at the infinite-horizon r̄/(1 − γ) that the continued value measures.
For every test round in the second half of training (t_env ≥ t_max / 2), k = the number of target
updates so far (episodes // target_update_interval; paper-suite episodes are 25 steps) and
r̄ = the greedy test return / 25. Prints a markdown table of the means of Q_tot, the k-step value, the
cut return and the continued value per run. Reads only the committed metrics (no checkpoints).
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from res_core.app import report
from res_core.app.report.labels import label

T = 25  # the paper suite's episode limit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+")
    a = ap.parse_args()
    print("| run | target updates by t_max | Q_tot | k-step value | cut return | continued value |")
    print("|---|---|---|---|---|---|")
    for env, by_algo in report.groups(report.collect(a.paths).runs).items():
        for algo, runs in by_algo.items():
            for r in sorted(runs, key=lambda r: r.seed):
                gamma, period = r.config["gamma"], r.config["target_update_interval"]
                half = r.t_max / 2
                x, ret = r.series("test_return_mean")  # (rounds,)
                k = (x // T) // period  # target updates before each test round
                k_step = (ret / T) * (1 - gamma ** k) / (1 - gamma)  # (rounds,)
                reach = float(np.mean(k_step[x >= half]))
                q, cut, value = (report.second_half_values([r], key)[0] for key in ("q_estimate", "true_return", "true_value"))
                print(f"| {label(algo)} s{r.seed} ({env}) | {(r.t_max // T) // period} | {q:.1f} | {reach:.1f} "
                      f"| {cut:.1f} | {'n/a' if math.isnan(value) else f'{value:.1f}'} |")


if __name__ == "__main__":
    main()
