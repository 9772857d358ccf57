"""The checkable contract: replay recorded world-order actions from per-episode seeds (spec §8)."""

from __future__ import annotations

import numpy as np

from res_core.app.envs.paper.tasks import get_task
from res_core.app.envs.paper.vec_env import (
    EPISODE_LIMIT,
    PaperVecEnv,
    check_actions,
    check_episode_limit,
    check_seeds,
)

__all__ = ["replay"]


def replay(
    task: str,
    seeds: np.ndarray,
    actions: np.ndarray,
    episode_limit: int | None = EPISODE_LIMIT,
    *,
    physics: str = "native",
) -> dict[str, np.ndarray]:
    """Reset E episodes from ``seeds`` and replay ``actions``, recording what the data README lists.

    Episode e is ``np.random.seed(seeds[e]); reset_world()`` followed by T steps of
    ``actions[e, t]`` (world order, fork encoding), all E run in lockstep by one
    :class:`PaperVecEnv`.

    Args:
        task: our task name (predator_prey, world, physical_deception, covert_communication).
        seeds: (E,) integers in [0, 2**32 − 1].
        actions: (E, T, Na) integers in [0, K), T >= 1.
        episode_limit: 25 (then T <= 25 and ``done[:, t]`` is True when t + 1 reaches it), or None
            (no limit: any T, ``done`` all False).
        physics: :class:`PaperVecEnv`'s physics backend, ``native`` or ``numpy`` (bit-identical).

    Returns:
        dict of numpy arrays, shapes as in the reference data:
        ``init_pos`` (E, Ne, 2), ``init_vel`` (E, Ne, 2), ``init_comm`` (E, Na, dc),
        ``init_state`` (E, S), ``pos``/``vel`` (E, T, Ne, 2), ``comm`` (E, T, Na, dc),
        ``state`` (E, T, S), ``rewards`` (E, T, Na), ``team_reward`` (E, T) -- all float64 --
        ``done``/``limit_flag`` (E, T) bool, and ``goal_idx`` (E,) int64 (physical_deception,
        covert_communication) and ``key_idx`` (E,) int64 (covert_communication).

    Raises:
        ValueError/TypeError naming the argument for an unknown task, wrong shapes/dtypes, action
        indices out of range, seeds that are not integers in [0, 2**32 − 1], T above the limit.
    """
    spec = get_task(task)
    limit = check_episode_limit(episode_limit)
    seeds = check_seeds(seeds, "seeds")
    n_ep = seeds.shape[0]
    a = np.asarray(actions)
    if a.ndim != 3 or a.shape[0] != n_ep or a.shape[2] != spec.n_agents_world or a.shape[1] < 1:
        raise ValueError(
            f"actions: expected shape (E={n_ep}, T>=1, Na={spec.n_agents_world}), got {a.shape}"
        )
    n_steps = a.shape[1]
    a = check_actions(a, "actions", a.shape, spec.n_actions)
    if limit is not None and n_steps > limit:
        raise ValueError(
            f"actions: T={n_steps} steps exceed episode_limit={limit} (use episode_limit=None)"
        )
    env = PaperVecEnv(task, n_ep, episode_limit=limit, physics=physics)
    env.reset(seeds)
    ne, na, dc, s = spec.n_entities, spec.n_agents_world, spec.dim_c, spec.state_dim
    out: dict[str, np.ndarray] = {
        "init_pos": env.positions(),
        "init_vel": env.velocities(),
        "init_comm": env.comm_state(),
        "init_state": env.state_float64(),
        "pos": np.empty((n_ep, n_steps, ne, 2)),
        "vel": np.empty((n_ep, n_steps, ne, 2)),
        "comm": np.empty((n_ep, n_steps, na, dc)),
        "state": np.empty((n_ep, n_steps, s)),
        "rewards": np.empty((n_ep, n_steps, na)),
        "team_reward": np.empty((n_ep, n_steps)),
        "done": np.empty((n_ep, n_steps), dtype=bool),
    }
    for t in range(n_steps):
        team, _terminated, reached = env.step_world(a[:, t])
        out["pos"][:, t] = env.positions()
        out["vel"][:, t] = env.velocities()
        out["comm"][:, t] = env.comm_state()
        out["state"][:, t] = env.state_float64()
        out["rewards"][:, t] = env.rewards
        out["team_reward"][:, t] = team
        out["done"][:, t] = reached
    out["limit_flag"] = out["done"].copy()
    if spec.name in ("physical_deception", "covert_communication"):
        out["goal_idx"] = env.goal_idx()
    if spec.name == "covert_communication":
        out["key_idx"] = env.key_idx()
    return out
