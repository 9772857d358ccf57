"""The one test round: greedy episodes, their returns, and Q_tot against the return they collected.

For every suite: ``evaluate`` collects E greedy episodes (``collect``), continued past the
time limit where the env can (true_value), and measures the paper's section-4 quantities with
``value_estimates``.
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
import torch

import res_core
from res_core.app.collect import collect
from res_core.app.controller import Controller
from res_core.app.envs.base import SeedsLike
from res_core.app.learner import Learner
from res_core.app.metrics import BATTLE_WON_KEY, normalized_bias

__all__ = ["evaluate", "random_team_returns", "value_estimates"]


@torch.no_grad()
def evaluate(env, learner: Learner, seeds: SeedsLike, *, continue_steps: int = 0,
               restart_every: Optional[int] = None) -> dict[str, Any]:
    """E = env.n_envs greedy episodes of ``env`` from ``seeds``, continued ``continue_steps`` steps past
    the limit (0: not continued, true_value None).

    Returns test_return_mean / test_return_std (of the undiscounted returns of the recorded steps),
    test_battle_won_mean (the share of the E episodes whose battle the team won, from the env's
    ``battle_won`` (E,) bool; None for an env without one) and ``value_estimates`` of the learner's
    Q_tot on them (learner.cfg's gamma and backend).
    """
    cfg = learner.cfg
    ro = collect(env, Controller(learner.agent, env.n_envs, cfg.backend), seeds, extra_steps=continue_steps,
                 restart_every=restart_every)
    q_tot = learner.chosen_q_tot(ro.batch)  # (E, T)
    continued = {}
    if continue_steps > 0:
        continued = {"continued_reward": torch.from_numpy(ro.continued_reward),
                     "continued_mask": torch.from_numpy(ro.continued_mask)}
    est = value_estimates(q_tot, ro.batch.reward, ro.batch.filled, cfg.gamma, cfg.backend, **continued)
    won = getattr(env, "battle_won", None)  # (E,) bool of the episodes just collected
    return {"test_return_mean": float(np.mean(ro.returns)), "test_return_std": float(np.std(ro.returns)),
            BATTLE_WON_KEY: None if won is None else float(np.mean(won)), **est}


def value_estimates(q_tot: torch.Tensor, reward: torch.Tensor, mask: torch.Tensor, gamma: float,
                    backend: str = "auto", continued_reward: torch.Tensor | None = None,
                    continued_mask: torch.Tensor | None = None) -> dict[str, float | None]:
    """The paper's section-4 measure on (greedy test) episodes, and its time-limit-consistent variant.

    q_tot, reward, mask (E, T): Q_tot of the joint action actually taken at each step, the team
    reward, and 1 for real steps. q_estimate is the mean of Q_tot(s_t, u_t) over all real steps;
    true_return the mean over the same steps of the discounted return actually collected from t,
    R_t = sum_{k >= t} gamma^(k-t) r_k (res_core.discounted_returns), cut at the episode's end;
    bias = q_estimate - true_return; normalized_bias = bias / |true_return| (None when true_return is 0:
    res_core.app.metrics.normalized_bias).

    continued_reward, continued_mask (E, T + H): the same episodes' team rewards continued H steps
    past the time limit with the same greedy policy. Q_tot bootstraps through the limit,
    so it estimates V_t = sum_{k=t}^{T+H-1} gamma^(k-t) r_k over the continued trajectory:
    true_value is the mean of V_t over the real steps t < T, bias_value = q_estimate - true_value,
    normalized_bias_value = bias_value / |true_value|. Without them these three are None.
    """
    returns = res_core.discounted_returns(reward, mask, gamma, backend=backend)  # (E, T)
    n = mask.sum()
    none = {"q_estimate": None, "true_return": None, "bias": None, "normalized_bias": None,
            "true_value": None, "bias_value": None, "normalized_bias_value": None}
    if float(n) == 0:
        return none
    q_est = float((q_tot * mask).sum() / n)
    true = float((returns * mask).sum() / n)
    bias = q_est - true
    out = {
        **none,
        "q_estimate": q_est,
        "true_return": true,
        "bias": bias,
        "normalized_bias": normalized_bias(bias, true),
    }
    if continued_reward is not None:
        T = reward.shape[1]
        if continued_mask is None or continued_reward.shape != continued_mask.shape or continued_reward.shape[1] < T:
            raise ValueError(f"continued_reward and continued_mask must both be (E, T + H) with T = {T}, got "
                             f"{tuple(continued_reward.shape)} and {None if continued_mask is None else tuple(continued_mask.shape)}")
        continued = res_core.discounted_returns(continued_reward, continued_mask, gamma, backend=backend)[:, :T]  # (E, T)
        value = float((continued * mask.to(continued.dtype)).sum() / n)
        out["true_value"] = value
        out["bias_value"] = q_est - value
        out["normalized_bias_value"] = normalized_bias(q_est - value, value)
    return out


def random_team_returns(env, seeds: SeedsLike, team_seed: int = 7) -> np.ndarray:
    """The undiscounted returns (E,) float64 of E = env.n_envs episodes in which every agent of the
    team picks uniformly among its available actions, from ``numpy.random.default_rng(team_seed)``:
    the score of a team that learned nothing, for any TeamVecEnv (opponents and sticky actions are
    the env's own). Episodes end at their limit (or earlier, on termination)."""
    rng = np.random.default_rng(team_seed)
    env.reset(seeds)
    N, T = env.n_envs, env.info.episode_limit
    returns, running = np.zeros(N), np.ones(N, bool)
    for _ in range(T):
        avail = env.observe().avail  # (N, n, K)
        actions = np.where(avail, rng.random(avail.shape), -1.0).argmax(axis=2)  # (N, n): uniform among the available
        res = env.step(actions)
        returns += np.where(running, res.reward, 0.0)
        running &= ~(res.terminated | res.truncated)
        if not running.any():
            break
    return returns
