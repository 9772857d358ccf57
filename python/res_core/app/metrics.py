"""The metrics of a run: the keys of metrics.jsonl's rows, the display labels, the normalized bias.

One owner for the metric schema and the names shown in plots and reports; the run directory
(``rundir``) owns the files they are written to.
"""
from __future__ import annotations

import math
from typing import Any, Optional

# Metrics that measure time, not learning (they differ between otherwise identical runs).
TIMING_KEYS = ("steps_per_s", "update_ms", "rollout_ms", "test_ms", "time_s", "cpu_s")

# Metrics of a test round: their step is the row's ``test_t_env`` (rows between test rounds repeat
# the last round's values). The true_value keys are null on the rounds that did not measure it
# (the loop measures it every ``true_value_interval``-th test round and at the end, paper suite only).
CUT_RETURN_KEYS = ("q_estimate", "true_return", "bias", "normalized_bias")
TRUE_VALUE_KEYS = ("true_value", "bias_value", "normalized_bias_value")
# The share of a test round's episodes whose battle the team won (smax suite, SMAC's test win rate;
# null on suites without battles).
BATTLE_WON_KEY = "test_battle_won_mean"
TEST_ROUND_KEYS = ("test_return_mean", "test_return_std", *CUT_RETURN_KEYS, *TRUE_VALUE_KEYS, BATTLE_WON_KEY)
# A row's keys whose value was non-finite (NaN or inf): written as null, and named in this list so
# that a reader tells "non-finite" from "not measured".
NON_FINITE_KEY = "non_finite"
# A baseline this close to 0 is 0: what is left when rewards of opposite sign cancel (float32
# sums: 5e-8 seen in covert communication), far below any task's reward per step.
ZERO_BASELINE = 1e-4


def normalized_bias(bias: Any, baseline: Any) -> Optional[float]:
    """bias / |baseline| (the paper's normalized bias), None when either is not a finite number (a
    null or foreign metrics value included) or |baseline| <= ZERO_BASELINE (the ratio would only
    measure float residue). The one rule for ``normalized_bias`` (baseline ``true_return``) and
    ``normalized_bias_value`` (``true_value``)."""
    def finite(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not (finite(bias) and finite(baseline)):
        return None
    return bias / abs(baseline) if abs(baseline) > ZERO_BASELINE else None


# Legend texts of the two baselines of q_estimate (res-plot and res-report).
TRUE_RETURN_LABEL = "true return (cut at the episode limit)"
TRUE_VALUE_LABEL = "true value (episode continued past the limit)"

# Display names of the presets and tasks (reports, figures, legends).
PRESET_LABELS = {
    "qmix": "QMIX", "vdn": "VDN", "s_qmix": "S-QMIX", "re_qmix": "RE-QMIX", "res_qmix": "RES-QMIX",
    "res_vdn": "RES-VDN", "re_plus_qmix": "RE+-QMIX", "res_plus_qmix": "RES+-QMIX",
    "re_qmix_agentwise": "RE-QMIX (softmax on Q_a)", "res_qmix_single": "RES-QMIX (single)",
    "qmix_single": "QMIX (single)", "res_qmix_full": "RES-QMIX (full space)",
}
TASK_LABELS = {"predator_prey": "predator-prey", "physical_deception": "physical deception",
               "world": "world", "covert_communication": "covert communication"}


def preset_label(algo: str) -> str:
    """Display name of a preset (``res_qmix`` -> ``RES-QMIX``); unknown names are returned as is."""
    return PRESET_LABELS.get(algo, algo)


def task_label(env: str) -> str:
    """Display name of a task (``predator_prey`` -> ``predator-prey``)."""
    return TASK_LABELS.get(env, env)
