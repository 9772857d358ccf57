"""The report's by-fifth section, for runs that fight battles (the smax suite): the test win rate and the
greedy test return by fifth of the run, with every pair of arms compared in each fifth.

    fifth k of a run of T steps: the test rounds at k T/5 <= test_t_env < (k+1) T/5 (the last one open),
    a run's value in it: the mean of the metric over those rounds (``aggregate.window_values``)

Each cell is the mean over seeds ± the t-interval half-width (``stats.mean_ci_text``); the
differences are Welch intervals in the Claims format (``claims.every_pair``).
"""
from __future__ import annotations

import math
from typing import Sequence

from res_core.app.metrics import BATTLE_WON_KEY
from res_core.app.report.aggregate import Collection, Run, groups, window_values
from res_core.app.report.claims import HEADER, by_seed, every_pair
from res_core.app.report.labels import label, method_key, task_label
from res_core.app.report.stats import level_text, mean_ci_text

__all__ = ["BY_FIFTH_KEYS", "fights_battles", "fifth_bounds", "fifth_values", "by_fifth_section"]

#: The quantities of the by-fifth tables: metric key -> its name.
BY_FIFTH_KEYS = {BATTLE_WON_KEY: "test win rate", "test_return_mean": "greedy test return"}


def fights_battles(runs: Sequence[Run]) -> bool:
    """Whether any run logged a test win rate (its env reports ``battle_won``)."""
    return any(r.series(BATTLE_WON_KEY)[0].size for r in runs)


def fifth_bounds(t_max: float) -> list[tuple[float, float]]:
    """[lo, hi) of the five fifths of a run of ``t_max`` steps, [k t_max/5, (k+1) t_max/5), the last one open."""
    return [(k * t_max / 5, (k + 1) * t_max / 5 if k < 4 else math.inf) for k in range(5)]


def fifth_values(runs: Sequence[Run], key: str, t_max: float) -> list[list[float]]:
    """[fifth][run]: each run's mean of ``key`` over its test rounds in each fifth of ``t_max``."""
    return [window_values(runs, key, lo, hi) for lo, hi in fifth_bounds(t_max)]


def _heads(t_max: float) -> list[str]:
    return [f"{lo / 1e3:g}k–{min(hi, t_max) / 1e3:g}k" for lo, hi in fifth_bounds(t_max)]


def by_fifth_section(col: Collection, confidence: float) -> list[str]:
    """``## By fifth of the run``: per task, a table of each arm's win rate and test return per
    fifth (the fifths of the longest run's t_max), then the Claims rows of every pair of arms
    (the baseline first, so RES-QMIX − QMIX) in every fifth."""
    pct = level_text(confidence)
    L = ["## By fifth of the run", "",
         f"Per run, the mean over its test rounds inside each fifth of the run; mean ± the {pct} t-interval "
         f"half-width over seeds; below each table, every pair of arms ({pct} Welch interval).", ""]
    for task, methods in groups(col.runs).items():
        t_max = max(r.t_max or r.t_env for rs in methods.values() for r in rs)
        arms = sorted(methods, key=method_key, reverse=True)
        L += [f"### {task_label(task)}", "", "| quantity | arm | " + " | ".join(_heads(t_max)) + " |",
              "|---|---|" + "---|" * 5]
        per = {(key, a): fifth_values(methods[a], key, t_max) for key in BY_FIFTH_KEYS for a in arms}
        for key, name in BY_FIFTH_KEYS.items():
            L += [f"| {name} | {label(a)} | " + " | ".join(mean_ci_text(v, confidence) for v in per[key, a]) + " |"
                  for a in arms]
        L += ["", *HEADER]
        for key, name in BY_FIFTH_KEYS.items():
            for k, head in enumerate(_heads(t_max)):
                values = {label(a): by_seed(methods[a], per[key, a][k]) for a in arms}
                L += every_pair(name, f"fifth {k + 1} ({head})", {a: v for a, v in values.items() if v}, confidence)
        L.append("")
    return L
