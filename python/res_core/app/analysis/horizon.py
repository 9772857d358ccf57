"""How far a learner's bootstrapping can have reached: Q_tot against the k-step value (metrics only)."""
from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from res_core.app.report.aggregate import Run, window_values

__all__ = ["k_step_value", "target_horizon"]


def k_step_value(mean_reward: np.ndarray, gamma: float, k: np.ndarray) -> np.ndarray:
    """r̄·(1 − γ^k)/(1 − γ) (k·r̄ at γ = 1): the value of earning r̄ per step for k steps."""
    mean_reward, k = np.asarray(mean_reward, float), np.asarray(k, float)
    if gamma == 1.0:
        return mean_reward * k
    return mean_reward * (1.0 - gamma ** k) / (1.0 - gamma)


def target_horizon(run: Run, start: Optional[float] = None, stop: float = math.inf) -> dict[str, Any]:
    """For one run, over its test rounds at ``start`` <= t_env < ``stop`` (default: the second half
    of training, t_env >= t_max / 2).

    A frozen target network backs the value up by one Bellman step per target period: after k
    target updates a team earning r̄ per step is valued at most at about the k-step value, not the
    infinite-horizon r̄/(1 − γ) the continued value measures. k = episodes // target_update_interval
    before each test round, r̄ = the greedy test return / the episode length (t_env / episode of
    the run's rows). Returns the means of Q_tot, the k-step value, the cut return and the continued
    value (NaN where not measured), and the target updates by t_max.
    """
    gamma, period = run.config["gamma"], run.config["target_update_interval"]
    last = run.rows[-1]
    steps_per_episode = last["t_env"] / max(last["episode"], 1)
    x, ret = run.series("test_return_mean")  # (rounds,)
    k = np.floor(x / steps_per_episode) // period  # target updates before each test round
    reach = k_step_value(ret / steps_per_episode, gamma, k)  # (rounds,)
    start = (run.t_max or run.t_env) / 2 if start is None else start
    inside = (x >= start) & (x < stop)  # (rounds,)
    q, cut, value = (window_values([run], key, start, stop)[0] for key in ("q_estimate", "true_return", "true_value"))
    return {"algo": run.algo, "seed": run.seed, "env": run.env, "updates_by_t_max": int(((run.t_max or run.t_env) / steps_per_episode) // period),
            "q_tot": q, "k_step": float(np.mean(reach[inside])) if np.any(inside) else math.nan,
            "cut_return": cut, "continued_value": value}
