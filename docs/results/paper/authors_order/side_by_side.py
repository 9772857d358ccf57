#!/usr/bin/env python
"""The authors' action order next to the by-role order, from the committed metrics.

    python docs/results/paper/authors_order/side_by_side.py > docs/results/paper/authors_order/side_by_side.md

For physical deception and covert communication, QMIX and RES-QMIX, each order's sweep
(docs/results/paper/TASK/sweep: by role; docs/results/paper/authors_order/TASK/sweep: the
authors' order). Per seed, the second-half means of three quantities:
- the greedy test return;
- the bias against the cut return: Q_tot minus the discounted return cut at the 25-step limit;
- the bias against the continued value: the same greedy episodes continued 458 steps past the
  limit, measured every 5th test round.
Printed as mean ± 95 % t-interval half-width over seeds, with authors − by role as a Welch
interval, then RES-QMIX − QMIX in each order, then the Claims list (res_core.app.report.claims):
per task, each arm's biases against 0 and every pair of the four arms (method × order) in every
quantity. Each sweep is read on its own, so that each
order's runs keep their presets' names (read together, res-report names them as arms by
action_order).
"""
from __future__ import annotations

from pathlib import Path

from res_core.app.report import collect, diff_ci_text, groups, label, mean_ci_text, second_half_values, task_label
from res_core.app.report.claims import HEADER, by_seed, every_pair, one_arm

RESULTS = Path("docs/results/paper")
TASKS = ["physical_deception", "covert_communication"]
METHODS = ["qmix", "res_qmix"]
KEYS = {"test_return_mean": "greedy test return", "bias": "bias vs the cut return",
        "bias_value": "bias vs the continued value"}


ORDERS = ["by_role", "authors"]
ORDER_NAMES = {"by_role": "by role", "authors": "authors' order"}
WINDOW = "2nd half (t_env ≥ 250k)"


def sweep_dir(task: str, order: str) -> Path:
    """The committed sweep of ``task`` in ``order``."""
    return RESULTS / task / "sweep" if order == "by_role" else RESULTS / "authors_order" / task / "sweep"


def seed_values() -> dict[tuple[str, str, str, str], dict[int, float]]:
    """{(task, order, method, key): {seed: second-half mean}}, reading each sweep once."""
    out = {}
    for task in TASKS:
        for order in ORDERS:
            methods = groups(collect([sweep_dir(task, order)]).runs)[task]
            for method in METHODS:
                for key in KEYS:
                    runs = methods[method]
                    out[task, order, method, key] = by_seed(runs, second_half_values(runs, key))
    return out


def claims(v: dict) -> list[str]:
    """The Claims list: per task, each arm's biases against 0, then every pair of arms."""
    out = ["## Claims", "", *HEADER]
    for task in TASKS:
        arms = [(method, order) for order in ORDERS for method in METHODS]
        name = {arm: f"{label(arm[0])}, {ORDER_NAMES[arm[1]]}" for arm in arms}
        for key, quantity in KEYS.items():
            q = f"{task_label(task)}: {quantity}"
            if key.startswith("bias"):
                out += [one_arm(q, name[arm], WINDOW, v[task, arm[1], arm[0], key]) for arm in arms]
            out += every_pair(q, WINDOW, {name[arm]: v[task, arm[1], arm[0], key] for arm in arms})
    return out


def main() -> None:
    per_seed = seed_values()
    v = {k: list(x.values()) for k, x in per_seed.items()}
    print("Printed by `python docs/results/paper/authors_order/side_by_side.py`"
          " from the committed metrics (do not edit; rerun it).\n")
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
    print()
    print("\n".join(claims(per_seed)))


if __name__ == "__main__":
    main()
