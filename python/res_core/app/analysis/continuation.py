"""What the greedy policy earns past the time limit, in blocks of one episode length."""
from __future__ import annotations

from typing import Any

import numpy as np

from res_core.app.analysis.runs import load_trained, probe_env, probe_episodes

__all__ = ["PositionRecorder", "reward_blocks", "continuation_blocks"]


class PositionRecorder:
    """A team env that also keeps the world's positions (N, Ne, 2) after every step (paper suite:
    ``env.world.positions()``); every other call goes to the env."""

    def __init__(self, env):
        self.env, self.positions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, seeds) -> None:
        self.positions = []
        self.env.reset(seeds)

    def step(self, actions):
        out = self.env.step(actions)
        self.positions.append(self.env.world.positions().copy())
        return out


def reward_blocks(continued_reward: np.ndarray, block: int) -> np.ndarray:
    """(E, L) team rewards -> (L // block,) the mean reward per step of each block of ``block`` steps."""
    E, L = continued_reward.shape
    n = L // block
    return continued_reward[:, : n * block].reshape(E, n, block).mean(axis=(0, 2))


def continuation_blocks(run_dir, n_episodes: int = 64, extra_steps: int = 200) -> list[dict[str, Any]]:
    """For a run at its checkpoint: n greedy probe episodes continued ``extra_steps`` past the limit
    T, with the recurrent state restarted every T steps and carried on; per block of T steps, the
    mean team reward per step and, on predator_prey, the prey's distance from the centre and the
    mean predator-prey distance. One row per (continuation, quantity): {"recurrent", "quantity",
    "blocks": [...]} with the run's algo, seed, env and t_env."""
    run = load_trained(run_dir)
    cfg, T = run.cfg, run.episode_limit
    if not run.can_continue:
        raise ValueError(f"{run_dir}: {cfg.env_suite} episodes cannot run past their limit (the paper suite's can)")
    rows = []
    for restart in (T, None):
        env = probe_env(run, n_episodes, extra_steps)
        rec = PositionRecorder(env) if hasattr(env, "world") else None
        ro = probe_episodes(run, rec or env, extra_steps=extra_steps, restart_every=restart)
        env.close()
        meta = {"algo": cfg.algo, "seed": cfg.seed, "env": cfg.env, "t_env": run.t_env,
                "recurrent": "restart" if restart else "carry"}
        rows.append({**meta, "quantity": "team reward per step", "blocks": reward_blocks(ro.continued_reward, T).tolist()})
        if cfg.env == "predator_prey" and rec is not None:
            rows.extend({**meta, **q} for q in _prey_distances(np.stack(rec.positions), env, T))
    return rows


def _prey_distances(pos: np.ndarray, env, T: int) -> list[dict[str, Any]]:
    """pos (L, E, Na, 2) -> the prey's distance from the centre and the predators' from it, per block."""
    n = pos.shape[0] // T
    prey = int(env.world.opponent_world_idx[0])
    preds = [j for j in range(pos.shape[2]) if j != prey]
    prey_r = np.linalg.norm(pos[:, :, prey], axis=-1)  # (L, E)
    gap = np.linalg.norm(pos[:, :, preds] - pos[:, :, prey:prey + 1], axis=-1).mean(axis=2)  # (L, E)
    return [{"quantity": what, "blocks": v[: n * T].reshape(n, T, -1).mean(axis=(1, 2)).tolist()}
            for what, v in (("prey's distance from the centre", prey_r), ("predator-prey distance", gap))]
