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
interval, then RES-QMIX − QMIX in each order. Each sweep is read on its own, so that each
order's runs keep their presets' names (read together, res-report names them as arms by
action_order).
"""
from __future__ import annotations

from pathlib import Path

from res_core.app.report import collect, diff_ci_text, groups, label, mean_ci_text, second_half_values, task_label

RESULTS = Path("docs/results/paper")
TASKS = ["physical_deception", "covert_communication"]
METHODS = ["qmix", "res_qmix"]
KEYS = {"test_return_mean": "greedy test return", "bias": "bias vs the cut return",
        "bias_value": "bias vs the continued value"}


ORDERS = ["by_role", "authors"]


def sweep_dir(task: str, order: str) -> Path:
    """The committed sweep of ``task`` in ``order``."""
    return RESULTS / task / "sweep" if order == "by_role" else RESULTS / "authors_order" / task / "sweep"


def seed_values() -> dict[tuple[str, str, str, str], list[float]]:
    """{(task, order, method, key): per-seed second-half means}, reading each sweep once."""
    out = {}
    for task in TASKS:
        for order in ORDERS:
            methods = groups(collect([sweep_dir(task, order)]).runs)[task]
            for method in METHODS:
                for key in KEYS:
                    out[task, order, method, key] = second_half_values(methods[method], key)
    return out


def main() -> None:
    v = seed_values()
    print("| task | method | quantity | by role | authors' order | authors − by role |")
    print("|---|---|---|---|---|---|")
    for task in TASKS:
        for method in METHODS:
            for key, name in KEYS.items():
                cells = [mean_ci_text(v[task, order, method, key]) for order in ORDERS]
                diff = diff_ci_text(v[task, "authors", method, key], v[task, "by_role", method, key], verdict=False)
                print(f"| {task_label(task)} | {label(method)} | {name} | {cells[0]} | {cells[1]} | {diff} |")
    print("\n| task | quantity | RES-QMIX − QMIX, by role | RES-QMIX − QMIX, authors' order |")
    print("|---|---|---|---|")
    for task in TASKS:
        for key, name in KEYS.items():
            cells = [diff_ci_text(v[task, order, "res_qmix", key], v[task, order, "qmix", key], verdict=False)
                     for order in ORDERS]
            print(f"| {task_label(task)} | {name} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
