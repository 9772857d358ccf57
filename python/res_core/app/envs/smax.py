"""SMAX, JaxMARL 0.2.0's ``HeuristicEnemySMAX`` with its defaults, natively in the Rust kernels.

The battles are jaxmarl's own episodes: the same seed and ally actions give the same states,
observations, available actions and rewards (tests/test_smax_replay.py replays episodes recorded
with jaxmarl 0.2.0 and jax 0.10.2: discrete values equal and floats within 1e-4; the recorded
episodes are in fact equal bit for bit on every map, the kernel following the float32 operations
XLA's CPU compiler emits, fused multiply-adds included: docs/environments.md). The
defaults: unit_list observations, discrete actions (0-3 move north, east, south, west; 4 stop;
5 + k attack enemy k), 8 world steps per env step, walls kill, the heuristic enemy shoots the
closest ally in range, won-battle bonus 1, max_steps 100. Maps: jaxmarl's table without SMACv2
(:data:`MAPS`).

``SmaxVecEnv`` is the team env (the ``smax`` suite of ``res-train``): the allies learn, the state
is SMAX's world_state on the scale of its own observations (``state="smac"``, the default:
:func:`smac_scaled_state`) or as jaxmarl returns it (``state="world_state"``), the team reward is
the allies' reward times ``reward_scale``. A finished
battle (a team dead) is terminal; the time limit is truncation (bootstrapped from the real last
state). jaxmarl's time limit ends an episode on step 101, not 100: its ``is_terminal`` compares
the step count from before the step with max_steps, so the episode limit here is 101.
"""
from __future__ import annotations

import math
import numbers
from typing import Optional

import numpy as np

from res_core import _core
from res_core.app.envs.registry import SMAX_STATES
from res_core.app.envs.base import EnvInfo, Observation, SeedsLike, StepResult, as_episode_seeds, check_seeds, check_team_actions

__all__ = ["MAPS", "STATES", "SmaxVecEnv", "replay", "make_smax_team_env", "smac_scaled_state"]

#: The maps, in jaxmarl's table order.
MAPS: tuple[str, ...] = tuple(_core.SMAX_MAPS)
#: What the team env's state is: "smac" (SMAX's world state on the scale of its observations,
#: like SMAC's state) or "world_state" (jaxmarl's get_world_state as it is).
STATES: tuple[str, ...] = SMAX_STATES


def smac_scaled_state(world_state: np.ndarray, unit_weapon_cooldowns, map_size: float, n_unit_types: int) -> np.ndarray:
    """SMAX's world state with every feature in [0, 1], as SMAX scales its own observations.

    jaxmarl's world state (N, 12·U) float32 holds, per unit, 10 features (health fraction, x, y,
    weapon cooldown in seconds, unit type one-hot of 6; zeros for a dead unit), then the U teams
    (0/1) and the U type indices (0-5). Its positions (0-32) and type indices put a QMIX mixer's
    hypernetworks, fed the raw state, at Q_tot of tens at initialisation against returns of at most 2
    (20 with reward_scale 10). Here, as in jaxmarl's observations (and SMAC's state):

        x' = x / map_size,  y' = y / map_size,  cooldown' = clip(cooldown / weapon_cooldown(type), 0, 1),
        type index' = type index / (n_unit_types - 1);   everything else unchanged (dead units stay 0)

    Args: world_state (N, 12·U) float32; unit_weapon_cooldowns (U,) seconds per unit, allies first;
    map_size the map's side; n_unit_types the number of unit types. Returns a new (N, 12·U) float32.
    """
    cooldowns = np.asarray(unit_weapon_cooldowns, np.float32)  # (U,)
    u = cooldowns.size
    n_features = 4 + n_unit_types
    out = np.array(world_state, np.float32, copy=True)
    units = out[:, : n_features * u].reshape(out.shape[0], u, n_features)  # (N, U, 10), a view
    units[:, :, 1:3] /= np.float32(map_size)
    units[:, :, 3] = np.clip(units[:, :, 3] / cooldowns, 0.0, 1.0)
    out[:, n_features * u + u:] /= np.float32(n_unit_types - 1)  # (N, U): the type indices
    return out


def _check_map(map_name: object) -> str:
    if map_name not in MAPS:
        raise ValueError(f"map_name: unknown SMAX map {map_name!r}; valid maps: {', '.join(MAPS)}")
    return str(map_name)


class SmaxVecEnv:
    """N lockstep SMAX battles of one map, seen from the allies (the team-env protocol).

    Args:
        map_name: one of :data:`MAPS`, e.g. "3m".
        n_envs: N >= 1.
        reward_scale: the team reward is SMAX's ally reward times this (finite, > 0; 1: SMAX's
            own scale, a return of at most 2).
        state: one of :data:`STATES`: "smac" (default, :func:`smac_scaled_state`) or
            "world_state" (jaxmarl's, positions in map units).

    ``reset(seeds)``: episode e is jaxmarl's episode of ``jax.random.PRNGKey(seeds.env[e])`` (the
    heuristic enemy draws from that same stream, as in jaxmarl; the opponent and sticky seeds are
    unused). ``observe()``: obs (N, n_allies, obs_dim) float32, state (N, 12·U) float32 (the world
    state, scaled as ``state`` says), avail (N, n_allies, n_enemies + 5) bool. ``step(actions)``: (N, n_allies) int64, each
    available to its ally (ValueError otherwise); an episode that has ended ignores its actions.
    ``battle_won`` (N,) bool: the allies won the battle of the episode so far (every enemy dead,
    an ally alive).
    """

    can_continue = False

    def __init__(self, map_name: str, n_envs: int, *, reward_scale: float = 1.0, state: str = "smac"):
        self.map_name = _check_map(map_name)
        if state not in STATES:
            raise ValueError(f"state: expected one of {', '.join(STATES)}, got {state!r}")
        self.state_kind = state
        if isinstance(n_envs, bool) or not isinstance(n_envs, numbers.Integral) or n_envs < 1:
            raise ValueError(f"n_envs: expected an int >= 1, got {n_envs!r}")
        if (isinstance(reward_scale, bool) or not isinstance(reward_scale, numbers.Real)
                or not math.isfinite(reward_scale) or reward_scale <= 0):
            raise ValueError(f"reward_scale: expected a finite number > 0, got {reward_scale!r}")
        self.reward_scale = float(reward_scale)
        self.n_envs = int(n_envs)
        self._batch = _core.SmaxBatch(self.map_name, self.n_envs)
        b = self._batch
        # smac_scaled_state's constants, read once: each getter builds a new list
        self._state_scale = (np.asarray(b.unit_weapon_cooldowns, np.float32), b.map_size, b.n_unit_types)
        self.info = EnvInfo(n_agents=b.n_allies, n_actions=b.n_actions, obs_dim=b.obs_dim, state_dim=b.state_dim,
                            episode_limit=b.episode_limit)
        self.battle_won = np.zeros(self.n_envs, np.bool_)
        self._running = np.zeros(self.n_envs, np.bool_)
        self._started = False

    def reset(self, seeds: SeedsLike) -> None:
        s = as_episode_seeds(seeds, self.n_envs)
        self._batch.reset(np.ascontiguousarray(s.env, np.int64))
        self.battle_won = np.zeros(self.n_envs, np.bool_)
        self._running = np.ones(self.n_envs, np.bool_)
        self._started = True

    def observe(self) -> Observation:
        obs, state, avail = self._batch.observe()
        if self.state_kind == "smac":
            state = smac_scaled_state(state, *self._state_scale)
        return Observation(obs, state, avail)

    def step(self, actions: np.ndarray) -> StepResult:
        if not self._started:
            raise RuntimeError("SmaxVecEnv.step before reset(seeds)")
        a = check_team_actions(actions, self.n_envs, self.info)  # (N, n)
        running = self._running.copy()
        reward, done, battle_over, won = self._batch.step(a)
        self._running = running & ~done
        self.battle_won = won
        terminated = running & battle_over
        truncated = running & done & ~battle_over
        return StepResult(reward.astype(np.float64) * self.reward_scale, terminated, truncated)

    def close(self) -> None:
        """Nothing to release."""


def make_smax_team_env(options, n_envs: int, *, horizon: Optional[int], sticky_prob: float) -> SmaxVecEnv:
    """The registry's factory (``res_core.app.envs.registry.make_team_env``)."""
    if horizon is not None and horizon != _core.SmaxBatch(options.env, 1).episode_limit:
        raise ValueError(f"horizon: SMAX episodes cannot run past their limit, got horizon={horizon}")
    if sticky_prob:
        raise ValueError(f"sticky_prob: the smax suite has no sticky actions, got {sticky_prob}")
    return SmaxVecEnv(options.env, n_envs, reward_scale=options.reward_scale, state=options.smax_state)


def replay(map_name: str, seed: int, actions: np.ndarray, *, check_avail: bool = False) -> dict:
    """jaxmarl's SMAX episode of ``seed`` under the allies' ``actions``, natively.

    Equal to (jaxmarl 0.2.0, jax 0.10 with partitionable threefry)::

        env = jaxmarl.make("HeuristicEnemySMAX", scenario=map_name_to_scenario(map_name))
        key = jax.random.PRNGKey(seed); key, k = jax.random.split(key); obs, state = env.reset(k)
        for a in actions:                     # stops at done["__all__"]
            key, k = jax.random.split(key)
            obs, state, rew, done, info = env.step_env(k, state, {agent: a[i] for i, agent in enumerate(env.agents)})

    Args:
        map_name: one of :data:`MAPS`.
        seed: an int in [0, 2**32 - 1].
        actions: (T, n_allies) ints in [0, n_enemies + 5), T >= 1; the rows after the episode's
            end are not used. jaxmarl executes unavailable actions too (an attack out of range or
            on a dead enemy does nothing, the unit stands still); so does this unless
            ``check_avail`` (then an unavailable action is a ValueError).

    Returns:
        dict with T' = the steps taken (T, or fewer if the episode ended first):
        ``obs`` (T'+1, n_allies, obs_dim) float32, ``avail`` (T'+1, n_allies, K) bool,
        ``world_state`` (T'+1, 12·U) float32, ``unit_positions`` (T'+1, U, 2) float32,
        ``unit_health`` (T'+1, U) float32, ``unit_alive`` (T'+1, U) bool,
        ``unit_weapon_cooldowns`` (T'+1, U) float32 (U units, allies first), ``reward``
        (T', n_allies) float32 (every ally gets the team's), ``done`` (T',) bool, ``won`` bool
        (every enemy dead and an ally alive at the end).
    """
    map_name = _check_map(map_name)
    seed_arr = check_seeds([seed], "seed")
    batch = _core.SmaxBatch(map_name, 1)
    a = np.asarray(actions)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"actions: expected integer actions, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != batch.n_allies:
        raise ValueError(f"actions: expected shape (T>=1, n_allies={batch.n_allies}), got {a.shape}")
    if a.min() < 0 or a.max() >= batch.n_actions:
        raise ValueError(f"actions: action indices must be in [0, {batch.n_actions}), got {a[(a < 0) | (a >= batch.n_actions)][0]}")
    batch.reset(seed_arr)
    rows: dict[str, list] = {k: [] for k in ("obs", "world_state", "avail", "unit_positions", "unit_health", "unit_alive",
                                               "unit_weapon_cooldowns")}

    def record() -> None:
        obs, state, avail = batch.observe()
        pos, health, alive, cooldown, _ = batch.units()
        for k, v in zip(rows, (obs, state, avail, pos, health, alive, cooldown)):
            rows[k].append(v[0])

    record()
    reward, done = [], []
    for row in np.ascontiguousarray(a, np.int64):
        r, d, _, won = batch.step(row[None], check_avail)
        reward.append(np.full(batch.n_allies, r[0], np.float32))
        done.append(bool(d[0]))
        record()
        if d[0]:
            break
    out = {k: np.stack(v) for k, v in rows.items()}
    out.update(reward=np.stack(reward), done=np.array(done, np.bool_), won=bool(won[0]))
    return out
