#!/usr/bin/env python
"""The paper's four tasks by role (the 2026-12-16 runs), every pair of arms compared, from the committed metrics.

    python docs/results/paper/overview/by_task.py > docs/results/paper/overview/by_task.md     # from the repository's root

Reads docs/results/paper/TASK/sweep for predator-prey (QMIX, RE-QMIX, S-QMIX, RES-QMIX, 1 M
steps), physical deception, world and covert communication (QMIX, RES-QMIX, 500k steps). Per arm
and seed, the mean over the second half of training (test rounds at t_env >= t_max / 2) of the
greedy test return, the ε-greedy training return, the bias against the cut return and against the
continued value; then mean ± 95 % t-interval half-width over seeds. Printed:
1. figure 7 at 500k: each method's mean normalized greedy test return over the four tasks
   (res_core.app.report.normalized_return_curves) at the last step every task reached;
2. the Claims list (res_core.app.report.claims): per task, each arm's biases against 0 and
   every pair of arms (Welch intervals) in every quantity.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from res_core.app.report import collect, groups, label, normalized_return_curves, second_half_values, task_label
from res_core.app.report.claims import HEADER, by_seed, every_pair, one_arm

RESULTS = Path("docs/results/paper")
TASKS = ["predator_prey", "physical_deception", "world", "covert_communication"]
KEYS = {"test_return_mean": "greedy test return", "return_mean": "training return (ε-greedy)",
        "bias": "bias vs the cut return", "bias_value": "bias vs the continued value"}
WINDOW = "2nd half (t_env ≥ t_max / 2)"
# the baseline first: every Claims pair is a later arm minus an earlier one
ARM_ORDER = ["qmix", "s_qmix", "re_qmix", "res_qmix"]


def figure7_lines(runs) -> list[str]:
    """Part 1 of the module docstring."""
    grid, curves, _ = normalized_return_curves([r for r in runs if r.algo in ("qmix", "res_qmix")])
    reached = [j for j in range(grid.size) if all(np.isfinite(c.mean[j]) for c in curves.values())]
    j = reached[-1]
    out = [f"Figure 7 at t_env {grid[j]:.0f} (mean normalized greedy test return over the four tasks, "
           "95 % interval combining the tasks' seed variances):", ""]
    for algo, c in curves.items():
        out.append(f"- {label(algo)}: {c.mean[j]:+.2f} ± {c.half[j]:.2f}")
    return out


def claims(sweeps: dict[str, dict]) -> list[str]:
    """Part 2 of the module docstring."""
    out = ["## Claims", "", *HEADER]
    for task, arms in sweeps.items():
        for key, name in KEYS.items():
            values = {label(arm): by_seed(arms[arm], second_half_values(arms[arm], key))
                      for arm in sorted(arms, key=ARM_ORDER.index)}
            quantity = f"{task_label(task)}: {name}"
            if key.startswith("bias"):
                out += [one_arm(quantity, arm, WINDOW, v) for arm, v in values.items()]
            out += every_pair(quantity, WINDOW, values)
    return out


def main() -> None:
    col = collect([RESULTS / task / "sweep" for task in TASKS])
    print("Printed by `python docs/results/paper/overview/by_task.py`"
          " from the committed metrics (do not edit; rerun it).\n")
    print("\n".join(figure7_lines(col.runs)))
    print()
    by_task = groups(col.runs)
    print("\n".join(claims({task: by_task[task] for task in TASKS})))


if __name__ == "__main__":
    main()
