#!/usr/bin/env python
"""Predator-prey RES-QMIX at β = 0.05, 0.5 and 5 (and QMIX), side by side, from the committed metrics.

    python docs/results/paper/beta/by_beta.py     # from the repository's root

The β = 0.5 and 5 sweeps are docs/results/paper/beta/beta*/sweep; β = 0.05 and QMIX are the first
stage (1 M steps) of the 5 M runs, docs/results/paper/budget/stage_1M/sweep, on the same code.
Per arm, each seed's mean over its second half of training (test rounds at t_env >= 500k), then
the mean ± 95 % t-interval half-width over seeds:
- the greedy test return and the ε-greedy training return;
- the bias against the cut return (Q_tot minus the discounted return cut at the 25-step limit) and
  against the continued value (the greedy episodes continued 458 steps past the limit);
- Q_tot next to the k-step value r̄ (1 − γ^k)/(1 − γ), the value k target updates can have backed
  up (res_core.app.analysis.horizon.target_horizon), and Q_tot minus it.
The last column is each arm minus RES-QMIX at β = 0.05 (Welch interval) and whether that interval excludes 0.
"""
from __future__ import annotations

from pathlib import Path

from res_core.app.analysis.horizon import target_horizon
from res_core.app.report import collect, diff_ci_text, groups, label, mean_ci_text, second_half_values

HERE = Path("docs/results/paper/beta")
SWEEPS = [HERE / "beta0.5" / "sweep", HERE / "beta5" / "sweep", Path("docs/results/paper/budget/stage_1M/sweep")]
BASE = "res_qmix[res_beta=0.05]"
KEYS = {"test_return_mean": "greedy test return", "return_mean": "training return (ε-greedy)",
        "bias": "bias vs the cut return", "bias_value": "bias vs the continued value"}


def seed_values(runs) -> dict[str, list[float]]:
    """{quantity: per-seed second-half means} of one arm."""
    out = {name: second_half_values(runs, key) for key, name in KEYS.items()}
    horizons = [target_horizon(r) for r in runs]
    out["Q_tot"] = [h["q_tot"] for h in horizons]
    out["k-step value"] = [h["k_step"] for h in horizons]
    out["Q_tot − k-step value"] = [h["q_tot"] - h["k_step"] for h in horizons]
    return out


def main() -> None:
    arms = groups(collect(SWEEPS).runs)["predator_prey"]
    values = {arm: seed_values(runs) for arm, runs in arms.items()}
    print(f"| quantity | arm | 2nd-half mean | minus {label(BASE)} |")
    print("|---|---|---|---|")
    for quantity in values[BASE]:
        for arm, v in values.items():
            diff = "" if arm == BASE else diff_ci_text(v[quantity], values[BASE][quantity])
            print(f"| {quantity} | {label(arm)} | {mean_ci_text(v[quantity])} | {diff} |")


if __name__ == "__main__":
    main()
