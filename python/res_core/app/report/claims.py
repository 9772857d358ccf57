"""The "Claims" list: one table row per comparison a results page may quote.

    | quantity | arms | window | difference ± interval | verdict | per seed |

- one arm: the mean over seeds of its per-run values with the t-interval (``stats.mean_ci_text``)
  and where that interval lies (``stats.interval_side``): above 0, below 0, or containing 0;
  per seed, the run's value;
- a pair of arms A − B: the Welch difference (``stats.diff_ci_text``) and whether its interval
  excludes 0; per seed, A's value minus B's for each seed both have (the seeds of two arms are not
  paired by the learner: these show whether a direction holds "in every seed", nothing more).

``res-report`` writes one such table per task (:func:`report_claims`) from the same per-run values
as its tables (``final_values``, ``second_half_values``); the docs scripts lay out their own
windows (fifths of a run, one arm per beta) with :func:`one_arm`, :func:`pair` and
:func:`every_pair`, so every Claims list has one format and one verdict rule.
"""
from __future__ import annotations

import math
from itertools import combinations
from typing import Mapping, Sequence

from res_core.app.metrics import BATTLE_WON_KEY
from res_core.app.report.aggregate import Collection, Run, final_values, groups, second_half_values
from res_core.app.report.labels import label, method_key, task_label
from res_core.app.report.stats import diff_ci_text, interval_side, level_text, mean_ci, mean_ci_text, welch_diff_ci

__all__ = ["HEADER", "by_seed", "one_arm", "pair", "every_pair", "report_claims"]

#: The table's head (two Markdown lines).
HEADER = ("| quantity | arms | window | difference ± interval | verdict | per seed |", "|---|---|---|---|---|---|")

#: What the report lists, per task: (metric key, quantity, whether one arm against 0 means something).
REPORT_QUANTITIES = ((BATTLE_WON_KEY, "test win rate", False),
                     ("test_return_mean", "greedy test return", False),
                     ("return_mean", "training return (ε-greedy)", False),
                     ("bias", "bias vs the cut return (Q_tot − true_return)", True),
                     ("bias_value", "bias vs the continued value (Q_tot − true_value)", True))


def by_seed(runs: Sequence[Run], values: Sequence[float]) -> dict[int, float]:
    """{seed: value} of ``runs`` and their per-run ``values`` (finite ones only)."""
    return {r.seed: float(v) for r, v in zip(runs, values) if v is not None and math.isfinite(v)}


def _seeds(values: Mapping[int, float]) -> str:
    """'s0: +1.00, s1: -2.50' (by seed)."""
    return ", ".join(f"s{seed}: {x:+.2f}" for seed, x in sorted(values.items()))


def one_arm(quantity: str, arm: str, window: str, values: Mapping[int, float], confidence: float = 0.95) -> str:
    """The row of one arm's per-seed ``values`` ({seed: value}) against 0: '+m ± h (n=N)' and
    'above 0' / 'below 0' / 'contains 0, not distinguishable' ('one seed, no interval' for n = 1)."""
    v = list(values.values())
    m, h, _ = mean_ci(v, confidence)
    verdict = {1: "above 0", -1: "below 0", 0: "contains 0, not distinguishable",
               None: "no data" if not v else "one seed, no interval"}[interval_side(m, h)]
    return f"| {quantity} | {arm} | {window} | {mean_ci_text(v, confidence)} | {verdict} | {_seeds(values)} |"


def pair(quantity: str, arm_a: str, arm_b: str, window: str, a: Mapping[int, float], b: Mapping[int, float],
         confidence: float = 0.95) -> str:
    """The row of arm A − arm B, each given as {seed: value}: the Welch difference '+d ± h' and
    'distinguishable (A higher)' / 'distinguishable (A lower)' / 'not distinguishable'."""
    d, h = welch_diff_ci(list(a.values()), list(b.values()), confidence)
    side = interval_side(d, h)
    verdict = ("no data" if not math.isfinite(d) else "no interval (one seed)" if side is None
               else "not distinguishable" if side == 0 else f"distinguishable ({arm_a} {'higher' if side > 0 else 'lower'})")
    figure = diff_ci_text(list(a.values()), list(b.values()), confidence, verdict=False)
    per_seed = {s: a[s] - b[s] for s in a if s in b}
    return f"| {quantity} | {arm_a} − {arm_b} | {window} | {figure} | {verdict} | {_seeds(per_seed)} |"


def every_pair(quantity: str, window: str, arms: Mapping[str, Mapping[int, float]], confidence: float = 0.95) -> list[str]:
    """The rows of every pair of ``arms`` ({arm: {seed: value}}, baseline first): each later arm
    minus each earlier one."""
    return [pair(quantity, b, a, window, arms[b], arms[a], confidence) for a, b in combinations(arms, 2)]


def _windows(key: str, final_window: int) -> dict[str, str]:
    """{"final": its name, "2nd half": its name} for metric ``key``: what final_values takes of a
    run (its last test rounds; the training return's last log rows; for the true_value keys the
    latest rounds that measured it) and second_half_values."""
    k = "" if final_window == 1 else f"{final_window} "
    s = "" if final_window == 1 else "s"
    final = {"return_mean": f"last {k}log row{s}", "bias_value": f"latest {k}round{s} measuring true_value"}.get(
        key, f"last {k}test round{s}")
    return {"final": final, "2nd half": "2nd half (t_env ≥ t_max/2)"}


def report_claims(col: Collection, confidence: float, final_window: int = 1) -> list[str]:
    """REPORT.md's "## Claims": per task a table, from the per-run values of its final and
    second-half tables: each arm's bias against 0, and for every pair of arms (each arm minus the
    arms after it in the paper's order: RES-QMIX − QMIX) the test and training returns and both biases."""
    L = ["## Claims", "",
         f"One row per comparison, from the per-run values of the tables above: an arm against 0 (mean over seeds, "
         f"{level_text(confidence)} t-interval) or arm A − arm B ({level_text(confidence)} Welch interval); the verdict "
         "says where the interval lies. Per seed: the arm's value, or A's minus B's for each seed both have (seeds "
         "of two arms are not paired).", ""]
    for task, methods in groups(col.runs).items():
        L += [f"### {task_label(task)}", "", *HEADER]
        arms = sorted(methods, key=method_key, reverse=True)  # the baseline (QMIX) first: later minus earlier
        for key, quantity, against_zero in REPORT_QUANTITIES:
            for window, name in _windows(key, final_window).items():
                values = {label(a): by_seed(methods[a], final_values(methods[a], key, final_window) if window == "final"
                                            else second_half_values(methods[a], key)) for a in arms}
                values = {a: v for a, v in values.items() if v}
                if against_zero:
                    L += [one_arm(quantity, a, name, v, confidence) for a, v in reversed(values.items())]
                L += every_pair(quantity, name, values, confidence)
        L.append("")
    return L
