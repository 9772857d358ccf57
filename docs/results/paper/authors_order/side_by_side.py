#!/usr/bin/env python
"""The authors' action order next to the by-role order, from the committed metrics.

    python docs/results/paper/authors_order/side_by_side.py     # from the repository's root

For physical deception and covert communication, QMIX and RES-QMIX, each order's sweep
(docs/results/paper/TASK/sweep: by role; docs/results/paper/authors_order/TASK/sweep: the
authors' order). Per seed, the second-half means of three quantities:
- the greedy test return;
- the bias against the cut return: Q_tot minus the discounted return cut at the 25-step limit;
- the bias against the continued value: the same greedy episodes continued 458 steps past the
  limit, measured every 5th test round.
Printed as mean ± 95 % t-interval half-width over seeds, with authors − by role as a Welch
interval, then RES-QMIX − QMIX in each order. Each sweep is read on its own, because res-report
groups runs by (task, method) and would pool the two orders.
"""
from __future__ import annotations

from pathlib import Path

from res_core.app.report import collect, groups, label, mean_ci, second_half_values, task_label, welch_diff_ci

RESULTS = Path("docs/results/paper")
TASKS = ["physical_deception", "covert_communication"]
METHODS = ["qmix", "res_qmix"]
KEYS = {"test_return_mean": "greedy test return", "bias": "bias vs the cut return",
        "bias_value": "bias vs the continued value"}


def seed_values(sweep: Path, task: str, method: str, key: str) -> list[float]:
    """Per seed, the second-half mean of ``key`` in ``sweep``'s runs of (task, method)."""
    runs = groups(collect([sweep]).runs)[task][method]
    return second_half_values(runs, key)


def fmt(mean: float, half: float) -> str:
    return f"{mean:+.2f} ± {half:.2f}"


def main() -> None:
    print("| task | method | quantity | by role | authors' order | authors − by role |")
    print("|---|---|---|---|---|---|")
    for task in TASKS:
        orders = {"by_role": RESULTS / task / "sweep", "authors": RESULTS / "authors_order" / task / "sweep"}
        for method in METHODS:
            for key, name in KEYS.items():
                values = {order: seed_values(sweep, task, method, key) for order, sweep in orders.items()}
                cells = [fmt(*mean_ci(values[o])[:2]) + f" (n={mean_ci(values[o])[2]})" for o in orders]
                diff = fmt(*welch_diff_ci(values["authors"], values["by_role"]))
                print(f"| {task_label(task)} | {label(method)} | {name} | {cells[0]} | {cells[1]} | {diff} |")
    print("\n| task | quantity | RES-QMIX − QMIX, by role | RES-QMIX − QMIX, authors' order |")
    print("|---|---|---|---|")
    for task in TASKS:
        orders = {"by_role": RESULTS / task / "sweep", "authors": RESULTS / "authors_order" / task / "sweep"}
        for key, name in KEYS.items():
            cells = [fmt(*welch_diff_ci(seed_values(sweep, task, "res_qmix", key), seed_values(sweep, task, "qmix", key)))
                     for sweep in orders.values()]
            print(f"| {task_label(task)} | {name} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
