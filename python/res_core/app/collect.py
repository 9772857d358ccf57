"""The one rollout: N episodes of any team env in lockstep, recorded as the replay buffer stores them."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from res_core.app.buffer import EpisodeBatch
from res_core.app.controller import Controller
from res_core.app.envs.base import SeedsLike

__all__ = ["Rollout", "collect"]


@dataclass
class Rollout:
    """N episodes collected in lockstep.

    batch: the first T steps as the replay buffer stores them, (N, T+1, ...) (``EpisodeBatch``):
        observations up to the s' of each episode's last step, zero padding after it, ``filled``
        1 on real steps, ``terminated`` 1 on a terminal step (0 on a cut one: bootstrap).
    returns: (N,) float64 undiscounted team return of the recorded steps.
    continued_reward, continued_mask: (N, T+H) float64 team rewards and real-step mask, including
        the H steps past the time limit (H = 0: just the T steps).
    """

    batch: EpisodeBatch
    returns: np.ndarray
    continued_reward: np.ndarray
    continued_mask: np.ndarray


@torch.no_grad()
def collect(env, controller: Controller, seeds: SeedsLike, *, explore_seeds: Optional[np.ndarray] = None,
            epsilon: float = 0.0, extra_steps: int = 0, restart_every: Optional[int] = None) -> Rollout:
    """N = env.n_envs episodes of ``env`` (a TeamVecEnv) acted by ``controller``, in lockstep.

    The first T = env.info.episode_limit steps are recorded, epsilon-greedy with ``explore_seeds``
    (None: greedy). ``extra_steps`` (H > 0, envs that ``can_continue`` only) more are taken greedily
    past the limit and only their rewards kept. restart_every (R): in the continuation the agents'
    recurrent state and last actions restart at steps T, T+R, T+2R, ... (the DRQN never runs
    longer on one state than it was trained to), the world runs on; None: never.
    """
    info, N = env.info, env.n_envs
    n, K, d, S, T = info.n_agents, info.n_actions, info.obs_dim, info.state_dim, info.episode_limit
    if extra_steps and not env.can_continue:
        raise ValueError(f"extra_steps={extra_steps}: this env cannot run past its episode limit")
    L = T + int(extra_steps)
    obs_rec = np.zeros((N, T + 1, n, d), np.float32)
    state_rec = np.zeros((N, T + 1, S), np.float32)
    avail_rec = np.ones((N, T + 1, n, K), np.bool_)
    actions_rec = np.zeros((N, T, n), np.int64)
    terminated_rec = np.zeros((N, T), np.float32)
    rewards = np.zeros((N, L), np.float64)  # (N, T+H)
    real = np.zeros((N, L), np.float64)  # (N, T+H): 1 while the episode runs
    active = np.ones(N, np.bool_)  # (N,)
    env.reset(seeds)
    controller.start(explore_seeds, epsilon, T)
    ob = env.observe()
    obs_rec[:, 0], state_rec[:, 0], avail_rec[:, 0] = ob.obs, ob.state, ob.avail
    for t in range(L):
        if restart_every is not None and t >= T and (t - T) % restart_every == 0:
            controller.restart_memory()  # a fresh episode of the policy, from the world as it is
        chosen = controller.act(ob.obs, ob.avail, t)  # (N, n)
        res = env.step(chosen)
        rewards[:, t] = np.where(active, res.reward, 0.0)
        real[:, t] = active
        if t < T:
            actions_rec[:, t] = chosen if active.all() else np.where(active[:, None], chosen, 0)
            terminated_rec[:, t] = active & res.terminated
        ob = env.observe()
        if t < T:  # s_{t+1} of every episode that took step t (the s' of its last step included)
            if active.all():
                obs_rec[:, t + 1], state_rec[:, t + 1], avail_rec[:, t + 1] = ob.obs, ob.state, ob.avail
            else:
                obs_rec[active, t + 1], state_rec[active, t + 1], avail_rec[active, t + 1] = (
                    ob.obs[active], ob.state[active], ob.avail[active])
        active = active & ~np.asarray(res.terminated, np.bool_)
        if not extra_steps:
            active = active & ~np.asarray(res.truncated, np.bool_)
        if not active.any():
            break
    batch = EpisodeBatch(
        obs=torch.from_numpy(obs_rec), state=torch.from_numpy(state_rec), avail=torch.from_numpy(avail_rec),
        actions=torch.from_numpy(actions_rec), reward=torch.from_numpy(rewards[:, :T].astype(np.float32)),
        terminated=torch.from_numpy(terminated_rec), filled=torch.from_numpy(real[:, :T].astype(np.float32)))
    return Rollout(batch=batch, returns=rewards[:, :T].sum(axis=1), continued_reward=rewards, continued_mask=real)
