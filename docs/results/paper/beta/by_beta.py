#!/usr/bin/env python
"""Predator-prey RES-QMIX at β = 0.05, 0.5 and 5 (and QMIX), side by side, from the committed metrics.

    python docs/results/paper/beta/by_beta.py > docs/results/paper/beta/by_beta.md     # from the repository's root

The β = 0.5 and 5 sweeps are docs/results/paper/beta/beta*/sweep; β = 0.05 and QMIX are the first
stage (1 M steps) of the 5 M runs, docs/results/paper/budget/stage_1M/sweep, on the same code.
Per arm, each seed's mean over its second half of training (test rounds at t_env >= 500k), then
the mean ± 95 % t-interval half-width over seeds:
- the greedy test return and the ε-greedy training return;
- the bias against the cut return (Q_tot minus the discounted return cut at the 25-step limit) and
  against the continued value (the greedy episodes continued 458 steps past the limit);
- Q_tot next to the k-step value r̄ (1 − γ^k)/(1 − γ), the value k target updates can have backed
  up (res_core.app.analysis.horizon.target_horizon), and Q_tot minus it.
The table's last column is each arm minus RES-QMIX at β = 0.05 (Welch interval) and whether that
interval excludes 0. The Claims list below it (res_core.app.report.claims) compares every pair
of arms in every quantity, and each bias against 0, with the per-seed values; last, RES-QMIX at
β = 0.05 against the earlier runs' RES-QMIX on the 2026-12-16 code
(docs/results/paper/predator_prey/sweep, same setup), in every quantity.
"""
from __future__ import annotations

from pathlib import Path

from res_core.app.analysis.horizon import target_horizon
from res_core.app.report import collect, diff_ci_text, groups, label, mean_ci_text, second_half_values
from res_core.app.report.claims import HEADER, by_seed, every_pair, one_arm, pair

HERE = Path("docs/results/paper/beta")
SWEEPS = [HERE / "beta0.5" / "sweep", HERE / "beta5" / "sweep", Path("docs/results/paper/budget/stage_1M/sweep")]
# the earlier runs (the 2026-12-16 code): read on their own, so their RES-QMIX is not pooled with β = 0.05
OLDER = Path("docs/results/paper/predator_prey/sweep")
BASE = "res_qmix[res_beta=0.05]"
WINDOW = "2nd half (t_env ≥ 500k)"
# the quantities whose sign is a claim (a bias): each arm's is also compared with 0
SIGNED = ["bias vs the cut return", "bias vs the continued value", "Q_tot − k-step value"]
KEYS = {"test_return_mean": "greedy test return", "return_mean": "training return (ε-greedy)",
        "bias": "bias vs the cut return", "bias_value": "bias vs the continued value"}


def seed_values(runs) -> dict[str, dict[int, float]]:
    """{quantity: {seed: second-half mean}} of one arm."""
    out = {name: by_seed(runs, second_half_values(runs, key)) for key, name in KEYS.items()}
    horizons = [target_horizon(r) for r in runs]
    out["Q_tot"] = by_seed(runs, [h["q_tot"] for h in horizons])
    out["k-step value"] = by_seed(runs, [h["k_step"] for h in horizons])
    out["Q_tot − k-step value"] = by_seed(runs, [h["q_tot"] - h["k_step"] for h in horizons])
    return out


def claims(values: dict[str, dict[str, dict[int, float]]], older: dict[str, dict[int, float]]) -> list[str]:
    """The Claims list: each arm's bias against 0, every pair of arms in every quantity, then
    β = 0.05 against the earlier runs' RES-QMIX (``older``: its seed_values)."""
    out = ["## Claims", "", *HEADER]
    for quantity in SIGNED:
        out += [one_arm(quantity, label(arm), WINDOW, v[quantity]) for arm, v in values.items()]
    for quantity in values[BASE]:
        out += every_pair(quantity, WINDOW, {label(arm): v[quantity] for arm, v in values.items()})
    for quantity in values[BASE]:
        out.append(pair(quantity, f"{label(BASE)} (972aed3)", "RES-QMIX (2026-12-16 code)", WINDOW,
                        values[BASE][quantity], older[quantity]))
    return out


def main() -> None:
    arms = groups(collect(SWEEPS).runs)["predator_prey"]
    # QMIX first, then β in increasing order: every Claims pair is a later arm minus an earlier one
    order = ["qmix", *sorted((a for a in arms if a != "qmix"), key=lambda a: arms[a][0].config["res_beta"])]
    values = {arm: seed_values(arms[arm]) for arm in order}
    print("Printed by `python docs/results/paper/beta/by_beta.py`"
          " from the committed metrics (do not edit; rerun it).\n")
    print(f"| quantity | arm | 2nd-half mean | minus {label(BASE)} |")
    print("|---|---|---|---|")
    for quantity in values[BASE]:
        for arm in [*order[1:], "qmix"]:  # the table: β = 0.05 (the base) first, QMIX last
            v = values[arm]
            a, base = list(v[quantity].values()), list(values[BASE][quantity].values())
            diff = "" if arm == BASE else diff_ci_text(a, base)
            print(f"| {quantity} | {label(arm)} | {mean_ci_text(a)} | {diff} |")
    print()
    older = seed_values(groups(collect([OLDER]).runs)["predator_prey"]["res_qmix"])
    print("\n".join(claims(values, older)))


if __name__ == "__main__":
    main()
