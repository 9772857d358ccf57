#!/usr/bin/env python
"""What the greedy policy earns past the 25-step limit: the mean team reward per step, in blocks of
25 steps, of E greedy test-style episodes continued H steps past the limit, for every run of a
sweep (its final checkpoint), with the recurrent state restarted every 25 steps (the default of
``true_value_recurrent``) and carried on.

    python docs/results/paper/continuation_blocks.py SWEEP_DIR [--episodes 64] [--extra 200]

Prints a markdown table (one row per run and continuation). The episodes use seeds 5000.. and
7000.. (other than any run's test seeds), so the numbers are the same on every machine.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from res_core.app import rundir
from res_core.app.envs.paper import PaperVecEnv, make_paper_opponent
from res_core.app.config import from_dict, upgrade_saved_config
from res_core.app.learner import Learner
from res_core.app.report.labels import label
from res_core.app.loop import paper_to_world, run_paper_episodes

T = 25  # the paper suite's episode limit


class PositionRecorder:
    """A PaperVecEnv that also keeps the agents' positions after every step: (steps, N, Na, 2)."""

    def __init__(self, env: PaperVecEnv):
        self.env, self.positions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, seeds):
        self.positions = []
        self.env.reset(seeds)

    def step_world(self, actions):
        out = self.env.step_world(actions)
        self.positions.append(self.env.positions().copy())
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--extra", type=int, default=200, help="steps past the limit (a multiple of 25)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    E, H = a.episodes, a.extra
    blocks = (T + H) // T
    head = " | ".join(f"{k * T}–{k * T + T - 1}" for k in range(blocks))
    print(f"| run | recurrent state | quantity | {head} |")
    print("|---|---|---|" + "---|" * blocks)
    for d in sorted(p for p in a.sweep.iterdir() if (p / rundir.CHECKPOINT).exists()):
        ck = rundir.load_checkpoint(d / rundir.CHECKPOINT)
        cfg = from_dict(upgrade_saved_config(ck["config"]))
        env = PaperVecEnv(cfg.env, E, episode_limit=None)
        info = env.info
        learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
        learner.load_state_dict(ck["learner"])
        for restart in (T, None):
            rec = PositionRecorder(env)
            ro = run_paper_episodes(rec, learner.agent, make_paper_opponent(cfg.env, cfg.opponent), paper_to_world(cfg),
                                    env_seeds=np.arange(5000, 5000 + E), opponent_seeds=np.arange(7000, 7000 + E),
                                    n_steps=T, n_extra_steps=H, restart_every=restart)
            name = f"| {label(cfg.algo)} s{cfg.seed} | {'restart' if restart else 'carry'} |"
            per_block = ro.continued_reward[:, :blocks * T].reshape(E, blocks, T).mean(axis=(0, 2))  # (blocks,)
            print(f"{name} team reward per step | " + " | ".join(f"{v:.2f}" for v in per_block) + " |")
            if cfg.env == "predator_prey":  # where the prey goes, and how far the predators are from it
                pos = np.stack(rec.positions)[:blocks * T]  # (L, E, Na, 2)
                prey = int(env.opponent_world_idx[0])
                preds = [j for j in range(pos.shape[2]) if j != prey]
                prey_r = np.linalg.norm(pos[:, :, prey], axis=-1)  # (L, E)
                gap = np.linalg.norm(pos[:, :, preds] - pos[:, :, prey:prey + 1], axis=-1).mean(axis=2)  # (L, E)
                for what, v in (("prey's distance from the centre", prey_r), ("predator-prey distance", gap)):
                    b = v.reshape(blocks, T, E).mean(axis=(1, 2))  # (blocks,)
                    print(f"{name} {what} | " + " | ".join(f"{x:.2f}" for x in b) + " |")


if __name__ == "__main__":
    main()
