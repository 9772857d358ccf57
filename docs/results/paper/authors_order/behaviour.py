#!/usr/bin/env python
"""What a trained team does in physical deception and covert communication, from its checkpoint.

    python docs/results/paper/authors_order/behaviour.py RUN_DIR [RUN_DIR ...] [--episodes 64]

Runs each run's greedy policy for the probe episodes (``res-analyze``'s seeds) and prints one
Markdown row per run, computed from the observations and actions the rollout recorded:

- covert communication: how often Bob's and Eve's symbols are the goal, per step. The learner
  slots see Bob's and Alice's observations in both orders. By role they say Bob's and Alice's
  symbols, and the MADDPG Eve says symbol 1. In the authors' order slot 0 says Eve's symbol and
  slot 1 Bob's. The team reward per step is 2·(Bob right − Eve right), which the script checks
  against the recorded rewards.
- physical deception: the adversary's and the nearer good agent's distances from the goal at
  the last step, read off slot 0's observation (good agent 1: [0:2] goal − p_1, [6:8] p_adv − p_1)
  and slot 1's (good agent 2: [0:2] goal − p_2).

Needs the checkpoints, so run it on a sweep directory before they are discarded.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from res_core.app.analysis.runs import load_trained, probe_env, probe_episodes, run_dirs


def covert_row(obs: np.ndarray, actions: np.ndarray, reward: np.ndarray, order: str) -> dict[str, float]:
    """obs (E, T+1, 2, 8), actions (E, T, 2), reward (E, T): Bob's and Eve's hit rates."""
    goal = obs[:, 0, 1, 0:4].argmax(-1)[:, None]  # (E, 1): Alice's goal colour, 0 or 1
    if order == "authors":
        eve, bob = actions[..., 0], actions[..., 1]  # (E, T)
    else:
        bob, eve = actions[..., 0], np.ones_like(actions[..., 0])  # the MADDPG Eve says symbol 1
    bob_right, eve_right = (bob == goal), (eve == goal)  # (E, T)
    if not np.allclose(2.0 * (bob_right.astype(float) - eve_right), reward):
        raise SystemExit("behaviour.py: the symbols do not explain the rewards; is the action order right?")
    return {"Bob says the goal": bob_right.mean(), "Eve says the goal": eve_right.mean()}


def deception_row(obs: np.ndarray) -> dict[str, float]:
    """obs (E, T+1, 2, 10): distances from the goal after the last step (E episodes' means)."""
    last = obs[:, -1]  # (E, 2, 10)
    adversary = np.linalg.norm(last[:, 0, 6:8] - last[:, 0, 0:2], axis=-1)  # (E,)
    good = np.minimum(np.linalg.norm(last[:, 0, 0:2], axis=-1), np.linalg.norm(last[:, 1, 0:2], axis=-1))
    return {"adversary's distance from the goal": adversary.mean(), "nearer good agent's distance": good.mean()}


def row(run_dir: Path, n_episodes: int) -> tuple[str, dict[str, float]]:
    run = load_trained(run_dir)
    env = probe_env(run, n_episodes)
    try:
        ro = probe_episodes(run, env)
    finally:
        env.close()
    b = ro.batch
    obs, actions, reward = b.obs.numpy(), b.actions.numpy(), b.reward.numpy()
    if run.cfg.env == "covert_communication":
        values = covert_row(obs, actions, reward, run.cfg.action_order)
    elif run.cfg.env == "physical_deception":
        values = deception_row(obs)
    else:
        raise SystemExit(f"behaviour.py: {run_dir} is {run.cfg.env}, not physical_deception or covert_communication")
    values["greedy return"] = float(np.mean(ro.returns))
    return f"{run.cfg.env} {run.cfg.algo} s{run.cfg.seed} ({run.cfg.action_order})", values


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", type=Path, help="run or sweep directories with checkpoints")
    p.add_argument("--episodes", type=int, default=64, help="probe episodes per run (default 64)")
    a = p.parse_args()
    rows = [row(d, a.episodes) for d in run_dirs(a.paths, need_checkpoint=True)]
    for task in dict.fromkeys(name.split()[0] for name, _ in rows):
        mine = [(n, v) for n, v in rows if n.startswith(task)]
        cols = list(mine[0][1])
        print(f"| run | {' | '.join(cols)} |\n|---|{'---|' * len(cols)}")
        for name, v in mine:
            print(f"| {name} | {' | '.join(f'{v[c]:.2f}' for c in cols)} |")
        print()


if __name__ == "__main__":
    main()
