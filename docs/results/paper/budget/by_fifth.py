#!/usr/bin/env python
"""Predator-prey at the paper's budget, by fifth of the run and at the three stages, from the
committed metrics.

    python docs/results/paper/budget/by_fifth.py > docs/results/paper/budget/by_fifth.md     # from the repository's root
    python docs/results/paper/budget/by_fifth.py SWEEP_DIR

SWEEP_DIR defaults to docs/results/paper/budget/sweep (QMIX and RES-QMIX, 3 seeds x 5 M steps).
Two tables and per-seed lines, each cell the mean ± 95 % t-interval half-width over seeds (n seeds), the differences
RES-QMIX − QMIX as Welch intervals:

1. per fifth of the run, [k T/5, (k+1) T/5) with T = the runs' t_max, each seed's mean over the
   test rounds (or, for the training return, the logged rows) inside it: the greedy test return,
   the ε-greedy training return, the bias against the cut return (Q_tot minus the discounted
   return cut at the 25-step limit) and against the continued value (the same greedy episodes
   continued 458 steps past the limit, measured every 5th test round);
2. at each stage S of 1 M, 2.5 M and 5 M steps, over the test rounds of (S − 200k, S]: Q_tot next
   to the k-step value, the value k target updates can have backed up (r̄ (1 − γ^k)/(1 − γ),
   res_core.app.analysis.horizon.target_horizon), the cut return and the continued value;
3. per seed, the bias against the cut return by fifth and its growth from one fifth to the next,
   the mean log growth of the last fifth over the fourth, and at 5 M Q_tot minus each baseline
   (per-seed differences, so a one-sample interval);
4. the Claims list (res_core.app.report.claims): per fifth, each method's value (with its
   per-seed values; for a bias, against 0) and RES-QMIX − QMIX in every quantity; per method, every pair of fifths in the greedy test return
   (the same seed's difference, a one-sample interval); at 5 M, Q_tot minus each baseline.
"""
from __future__ import annotations

import math
import sys
from itertools import combinations
from pathlib import Path

from res_core.app.analysis.horizon import target_horizon
from res_core.app.report import collect, diff_ci_text, groups, label, mean_ci_text, window_values
from res_core.app.report.fifths import fifth_bounds
from res_core.app.report.claims import HEADER, by_seed, one_arm, pair

SWEEP = Path("docs/results/paper/budget/sweep")
METHODS = ["qmix", "res_qmix"]
KEYS = {"test_return_mean": "greedy test return", "return_mean": "training return (ε-greedy)",
        "bias": "bias vs the cut return", "bias_value": "bias vs the continued value"}
STAGES = [1_000_000, 2_500_000, 5_000_000]
STAGE_WINDOW = 200_000
HORIZON_KEYS = {"q_tot": "Q_tot", "k_step": "k-step value", "cut_return": "cut return",
                "continued_value": "continued value"}


def fifths_table(methods: dict) -> list[str]:
    t_max = max(r.t_max or r.t_env for rs in methods.values() for r in rs)
    bounds = fifth_bounds(t_max)
    heads = [f"{int(lo / 1000)}k–{int(min(hi, t_max) / 1000)}k" for lo, hi in bounds]
    out = ["| quantity | method | " + " | ".join(heads) + " |", "|---|---|" + "---|" * 5]
    for key, name in KEYS.items():
        per = {m: [window_values(methods[m], key, lo, hi) for lo, hi in bounds] for m in METHODS}
        for m in METHODS:
            out.append(f"| {name} | {label(m)} | " + " | ".join(mean_ci_text(v) for v in per[m]) + " |")
        out.append(f"| {name} | RES-QMIX − QMIX | "
                   + " | ".join(diff_ci_text(a, b) for a, b in zip(per["res_qmix"], per["qmix"])) + " |")
    return out


def stages_table(methods: dict) -> list[str]:
    out = ["| stage | method | " + " | ".join(HORIZON_KEYS.values()) + " |", "|---|---|" + "---|" * len(HORIZON_KEYS)]
    for stage in STAGES:
        for m in METHODS:
            rows = [target_horizon(r, stage - STAGE_WINDOW + 1, stage + 1) for r in methods[m]]
            out.append(f"| {stage / 1e6:g} M | {label(m)} | "
                       + " | ".join(mean_ci_text([row[k] for row in rows]) for k in HORIZON_KEYS) + " |")
    return out


def seed_lines(methods: dict) -> list[str]:
    """Table 3 of the module docstring, as plain lines."""
    out = []
    for m in METHODS:
        runs = sorted(methods[m], key=lambda r: r.seed)
        per_seed = [[window_values([r], "bias", lo, hi)[0] for lo, hi in fifth_bounds(r.t_max or r.t_env)] for r in runs]
        for r, b in zip(runs, per_seed):
            growth = ", ".join(f"x{b2 / b1:.2f}" for b1, b2 in zip(b, b[1:])) if min(b) > 0 else "n/a (not all positive)"
            out.append(f"{label(m)} s{r.seed}: bias by fifth {', '.join(f'{x:+.1f}' for x in b)}; growth {growth}")
        if all(b[3] > 0 and b[4] > 0 for b in per_seed):
            out.append(f"{label(m)}: log(last fifth / fourth) {mean_ci_text([math.log(b[4] / b[3]) for b in per_seed])}")
        rows = [target_horizon(r, STAGES[-1] - STAGE_WINDOW + 1, STAGES[-1] + 1) for r in runs]
        q_tot = ", ".join(f"{row['q_tot']:.1f}" for row in rows)
        out.append(f"{label(m)} at 5 M: Q_tot per seed {q_tot}")
        for key in ("k_step", "cut_return", "continued_value"):
            out.append(f"{label(m)} at 5 M: Q_tot − {HORIZON_KEYS[key]} "
                       f"{mean_ci_text([row['q_tot'] - row[key] for row in rows])}")
    return out


FIFTH_NAMES = ["first fifth", "second fifth", "third fifth", "fourth fifth", "last fifth"]


def claims(methods: dict) -> list[str]:
    """Part 4 of the module docstring."""
    out = ["## Claims", "", *HEADER]
    runs = {m: sorted(methods[m], key=lambda r: r.seed) for m in METHODS}
    bounds = fifth_bounds(max(r.t_max or r.t_env for rs in runs.values() for r in rs))
    per = {(m, key, k): by_seed(runs[m], window_values(runs[m], key, lo, hi))
           for m in METHODS for key in KEYS for k, (lo, hi) in enumerate(bounds)}
    for k, window in enumerate(FIFTH_NAMES):
        for key, name in KEYS.items():
            out += [one_arm(name, label(m), window, per[m, key, k]) for m in METHODS]
            out.append(pair(name, label("res_qmix"), label("qmix"), window, per["res_qmix", key, k], per["qmix", key, k]))
    for m in METHODS:
        for i, j in combinations(range(5), 2):
            later, earlier = per[m, "test_return_mean", j], per[m, "test_return_mean", i]
            diff = {s: later[s] - earlier[s] for s in later if s in earlier}
            out.append(one_arm(f"greedy test return, {FIFTH_NAMES[j]} − {FIFTH_NAMES[i]}", label(m), "paired by seed", diff))
    for m in METHODS:
        rows = [target_horizon(r, STAGES[-1] - STAGE_WINDOW + 1, STAGES[-1] + 1) for r in runs[m]]
        for key in ("k_step", "cut_return", "continued_value"):
            out.append(one_arm(f"Q_tot − {HORIZON_KEYS[key]}", label(m), "4.8 M–5 M",
                               by_seed(runs[m], [row["q_tot"] - row[key] for row in rows])))
    return out


def main() -> None:
    sweep = Path(sys.argv[1]) if len(sys.argv) > 1 else SWEEP
    methods = groups(collect([sweep]).runs)["predator_prey"]
    print("Printed by `python docs/results/paper/budget/by_fifth.py`"
          " from the committed metrics (do not edit; rerun it).\n")
    print("\n".join(fifths_table(methods)))
    print()
    print("\n".join(stages_table(methods)))
    print()
    print("```\n" + "\n".join(seed_lines(methods)) + "\n```")
    print()
    print("\n".join(claims(methods)))


if __name__ == "__main__":
    main()
