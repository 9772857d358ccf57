#!/usr/bin/env python
"""How far the softmax over the greedy subspace is from the max, on a sweep's final checkpoints.

    python docs/results/paper/softmax_weights.py SWEEP_DIR [--episodes 64] [--beta B]

For E greedy test-style episodes of every run (seeds 5000.., opponents 7000..), at every state the
current network's Q_tot over the n·K joint actions of the greedy subspace (res_core.subspace_utilities
and the run's mixer), the softmax weights w = softmax(beta·Q_tot) over them (the RES operator's
weights, beta the run's res_beta unless given), and per run the mean over states of: the spread
max Q_tot − min Q_tot, the largest weight (1/(n·K) when uniform), the effective number of joint
actions exp(entropy of w), and max Q_tot − sum w·Q_tot, what the softmax takes off the max. Prints
a markdown table.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import res_core
from res_core.app import rundir
from res_core.app.envs.paper import PaperVecEnv, make_paper_opponent
from res_core.app.config import from_dict, upgrade_saved_config
from res_core.app.learner import Learner
from res_core.app.report.labels import label
from res_core.app.loop import paper_to_world, run_paper_episodes

T = 25  # the paper suite's episode limit


@torch.no_grad()
def subspace_stats(learner: Learner, batch, beta: float) -> dict[str, float]:
    qs = learner.agent_qs(learner.agent, batch)[:, :-1]  # (E, T, n, K) current network at s_0..s_{T-1}
    E, L, n, K = qs.shape
    greedy = res_core.greedy_actions(qs, batch.avail[:, :-1])  # (E, T, n)
    utilities = res_core.subspace_utilities(qs, greedy)  # (E, T, n, K, n)
    states = batch.state[:, :-1, None, None, :].expand(E, L, n, K, batch.state.shape[-1])  # (E, T, n, K, S)
    q_tot = learner.mix(learner.mixer, utilities, states).reshape(E * L, n * K).double()  # (E*T, n*K)
    w = torch.softmax(beta * q_tot, dim=-1)  # (E*T, n*K)
    entropy = -(w * w.clamp_min(1e-300).log()).sum(-1)  # (E*T,)
    q_max = q_tot.max(-1).values
    return {"spread": float((q_max - q_tot.min(-1).values).mean()), "w_max": float(w.max(-1).values.mean()),
            "effective": float(entropy.exp().mean()), "taken_off": float((q_max - (w * q_tot).sum(-1)).mean()),
            "joint": n * K}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--beta", type=float, default=None, help="default: each run's res_beta")
    a = ap.parse_args()
    torch.set_num_threads(1)
    E = a.episodes
    print("| run | beta | joint actions n·K | Q_tot spread (max − min) | largest weight | effective joint actions "
          "| max Q_tot − softmax mean |")
    print("|---|---|---|---|---|---|---|")
    for d in sorted(p for p in a.sweep.iterdir() if (p / rundir.CHECKPOINT).exists()):
        ck = rundir.load_checkpoint(d / rundir.CHECKPOINT)
        cfg = from_dict(upgrade_saved_config(ck["config"]))
        env = PaperVecEnv(cfg.env, E)
        info = env.info
        learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
        learner.load_state_dict(ck["learner"])
        ro = run_paper_episodes(env, learner.agent, make_paper_opponent(cfg.env, cfg.opponent), paper_to_world(cfg),
                                env_seeds=np.arange(5000, 5000 + E), opponent_seeds=np.arange(7000, 7000 + E), n_steps=T)
        beta = cfg.res_beta if a.beta is None else a.beta
        s = subspace_stats(learner, ro.batch, beta)
        print(f"| {label(cfg.algo)} s{cfg.seed} | {beta:g} | {s['joint']} | {s['spread']:.2f} | {s['w_max']:.3f} "
              f"| {s['effective']:.2f} | {s['taken_off']:.2f} |")


if __name__ == "__main__":
    main()
