"""How far the softmax over the greedy subspace is from the max, on a trained run."""
from __future__ import annotations

from typing import Any, Optional

import torch

import res_core
from res_core.app.analysis.runs import load_trained, probe_env, probe_episodes
from res_core.app.buffer import EpisodeBatch
from res_core.app.learner import Learner

__all__ = ["subspace_softmax_stats", "softmax_weights"]


@torch.no_grad()
def subspace_softmax_stats(learner: Learner, batch: EpisodeBatch, beta: float) -> dict[str, float]:
    """The RES operator's weights at every real state s_t of ``batch`` (B, T+1, ...), current network.

    For the joint actions u of the greedy subspace (agent a's available k, the others greedy: the
    n·K entries the learner's target counts, unavailable ones left out) Q_tot(s, u) through the
    learner's mixer, w = softmax(β·Q_tot), and the means over states of: ``spread`` max − min Q_tot,
    ``w_max`` the largest weight (1/(n·K) when uniform), ``effective`` exp(−Σ w log w) (the
    effective number of joint actions), ``taken_off`` max Q_tot − Σ w·Q_tot (what the softmax takes
    off the max). ``joint``: n·K.
    """
    qs = learner.agent_qs(learner.agent, batch)[:, :-1]  # (B, T, n, K) at s_0 .. s_{T-1}
    B, T, n, K = qs.shape
    avail = batch.avail[:, :-1]  # (B, T, n, K)
    greedy = res_core.greedy_actions(qs, avail)  # (B, T, n)
    utilities = res_core.subspace_utilities(qs, greedy)  # (B, T, n, K, n)
    counted = res_core.subspace_mask(greedy, avail)  # (B, T, n, K)
    states = batch.state[:, :-1, None, None, :].expand(B, T, n, K, batch.state.shape[-1])  # (B, T, n, K, S)
    q_tot = learner.mix(learner.mixer, utilities, states).double()  # (B, T, n, K)
    real = batch.filled.bool()  # (B, T)
    q_tot, counted = q_tot[real].reshape(-1, n * K), counted[real].reshape(-1, n * K)  # (M, n·K)
    w = torch.softmax((beta * q_tot).masked_fill(~counted, float("-inf")), dim=-1)  # (M, n·K)
    entropy = -(w * w.clamp_min(1e-300).log()).sum(-1)  # (M,)
    q_max = q_tot.masked_fill(~counted, float("-inf")).max(-1).values
    q_min = q_tot.masked_fill(~counted, float("inf")).min(-1).values
    return {"spread": float((q_max - q_min).mean()), "w_max": float(w.max(-1).values.mean()),
            "effective": float(entropy.exp().mean()), "taken_off": float((q_max - (w * q_tot).sum(-1)).mean()),
            "joint": n * K}


def softmax_weights(run_dir, n_episodes: int = 64, beta: Optional[float] = None) -> dict[str, Any]:
    """``subspace_softmax_stats`` of a run at its checkpoint on n greedy probe episodes; beta the
    run's res_beta unless given. Adds the run's algo, seed, env, beta and t_env."""
    run = load_trained(run_dir)
    cfg = run.cfg
    b = cfg.res_beta if beta is None else beta
    env = probe_env(run, n_episodes)
    stats = subspace_softmax_stats(run.learner, probe_episodes(run, env).batch, b)
    env.close()
    return {"algo": cfg.algo, "seed": cfg.seed, "env": cfg.env, "beta": b, "t_env": run.t_env, **stats}
