"""N lockstep environments of one paper task (spec §1-§4), float64.

One :class:`PaperVecEnv` holds N copies of the world as stacked arrays and advances them together.
The physics step (§1.3-§1.5) runs in the Rust kernels (``_core.particle_step``, one call for all N
worlds) or, with ``physics="numpy"``, in its numpy transcription (:mod:`.physics`), which is the
reference: both give bit-identical worlds. Rewards, observations and state are numpy; their only
Python loops are the short ordered folds whose order matters for bit-exactness (the terms of each
reward sum), each iteration one numpy operation over all N environments. Resets loop over the N
seeds.
"""

from __future__ import annotations

import numbers

import numpy as np

from res_core import _core
from res_core.app.envs.paper import physics as numpy_physics
from res_core.app.envs.paper.tasks import PaperTask, WorldArrays, get_task
from res_core.app.envs.base import MAX_SEED, EnvInfo, check_actions, check_seeds  # noqa: F401 - re-exported

__all__ = [
    "PaperVecEnv", "EPISODE_LIMIT", "MAX_SEED", "PHYSICS_BACKENDS", "check_seeds",
    "check_episode_limit",
]

EPISODE_LIMIT: int = 25  #: the wrapper's limit (§4.3)
#: ``native``: the Rust kernel (default); ``numpy``: the reference transcription. Bit-identical.
PHYSICS_BACKENDS: tuple[str, ...] = ("native", "numpy")


def check_episode_limit(episode_limit: object) -> int | None:
    """``None`` (no limit) or a positive int; TypeError/ValueError naming ``episode_limit``."""
    if episode_limit is None:
        return None
    if isinstance(episode_limit, bool) or not isinstance(episode_limit, numbers.Integral):
        raise TypeError(f"episode_limit: expected a positive int or None, got {episode_limit!r}")
    if int(episode_limit) < 1:
        raise ValueError(f"episode_limit: expected a positive int or None, got {episode_limit!r}")
    return int(episode_limit)


class PaperVecEnv:
    """N lockstep copies of one paper task, reset from per-environment seeds.

    Args:
        task: our task name: ``predator_prey`` (simple_tag), ``world`` (simple_world),
            ``physical_deception`` (simple_adversary), ``covert_communication`` (simple_crypto).
        n_envs: N >= 1.
        episode_limit: 25 (PyMARL's limit: the step that reaches it reports
            ``episode_limit_reached``; stepping further raises), or None for no limit (run past 25).
        physics: ``native`` (the Rust kernel; a whole predator_prey step at N = 8 takes ~84 µs
            against ~152 µs) or ``numpy`` (the reference transcription of the fork's
            ``core.py``); the two are bit-identical.

    Attributes:
        info: :class:`~res_core.app.envs.base.EnvInfo` of the learner team (n_agents = learners,
            obs_dim = their common observation length, state_dim = S, episode_limit).
        n_envs: N.
        n_world_agents: Na.
        learner_world_idx: (nL,) int64 world indices of the learners, by role.
        opponent_world_idx: (nO,) int64 world indices of the opponents, by role.
        opponent_obs_dim: observation length of every opponent.
        rewards: (N, Na) float64 per-agent rewards of the last step (zeros after a reset).
        t: steps taken since the last reset (the same for every environment).

    The episode structure is PyMARL's (§4.3): ``terminated`` is always False and the episode ends
    only by the limit, which is a truncation (bootstrap from the post-limit state).
    """

    def __init__(
        self,
        task: str,
        n_envs: int,
        *,
        episode_limit: int | None = EPISODE_LIMIT,
        physics: str = "native",
    ) -> None:
        self.task: PaperTask = get_task(task)
        if isinstance(n_envs, bool) or not isinstance(n_envs, numbers.Integral) or int(n_envs) < 1:
            raise ValueError(f"n_envs: expected a positive int, got {n_envs!r}")
        if physics not in PHYSICS_BACKENDS:
            raise ValueError(f"physics: expected one of {PHYSICS_BACKENDS}, got {physics!r}")
        self.physics: str = physics
        self.n_envs: int = int(n_envs)
        limit = check_episode_limit(episode_limit)
        spec = self.task
        self.n_world_agents: int = spec.n_agents_world
        self.learner_world_idx: np.ndarray = spec.learner_world_idx
        self.opponent_world_idx: np.ndarray = spec.opponent_world_idx
        learner_dims = spec.obs_dims[spec.learner_world_idx]
        opponent_dims = spec.obs_dims[spec.opponent_world_idx]
        assert np.all(learner_dims == learner_dims[0]) and np.all(opponent_dims == opponent_dims[0])
        self.opponent_obs_dim: int = int(opponent_dims[0])
        self.info: EnvInfo = EnvInfo(
            n_agents=int(spec.learner_world_idx.size),
            n_actions=spec.n_actions,
            obs_dim=int(learner_dims[0]),
            state_dim=spec.state_dim,
            episode_limit=limit,
        )
        self.rewards: np.ndarray = np.zeros((self.n_envs, self.n_world_agents))
        self.t: int = 0
        # static step tables
        na = self.n_world_agents
        self._agent_rows = np.arange(na)[None, :]  # (1, Na)
        self._force_table = spec.force_table()  # (Na, K, 2)
        self._any_movable = bool(spec.movable[:na].any())
        assert not self._any_movable or bool(spec.movable[:na].all()), "all agents move or none"
        self._contact_dist = spec.contact_dist()  # (Na, nC)
        self._self_pair_one = np.eye(na, spec.n_colliders)  # (Na, nC)
        self._max_speed = spec.speed_caps()  # (Na,), inf = no cap
        self._cap_divisor = np.where(np.isinf(self._max_speed), 1.0, self._max_speed)  # (Na,)
        self._speakers = np.flatnonzero(~spec.silent)  # agents whose comm = onehot(action)
        self._onehot = np.eye(spec.dim_c)  # (dc, dc)
        slices = spec.obs_slices
        self._learner_gather = np.concatenate(
            [np.arange(slices[i, 0], slices[i, 1]) for i in spec.learner_world_idx]
        )  # (nL·obs_dim,)
        self._rs = np.random.RandomState(0)
        self._w: WorldArrays | None = None
        self._state: np.ndarray | None = None  # (N, S) float64 of the current world

    # -------------------------------------------------------------- lifecycle
    def reset(self, seeds: np.ndarray) -> None:
        """Reset every environment: env e replays ``np.random.seed(seeds[e]); reset_world()``.

        Args:
            seeds: (N,) integers in [0, 2**32 − 1]; env e draws its reset from the legacy
                MT19937 stream of ``np.random.RandomState(seeds[e])`` in the scenario's order (§3).
        """
        seeds = check_seeds(seeds, "seeds", self.n_envs)
        spec = self.task
        n, na = self.n_envs, self.n_world_agents
        pos = np.empty((n, spec.n_entities, 2))  # (N, Ne, 2)
        goal = np.zeros(n, dtype=np.int64)
        key = np.zeros(n, dtype=np.int64)
        for e, seed in enumerate(seeds.tolist()):
            self._rs.seed(seed)  # == np.random.RandomState(seed): MT19937 init_genrand(seed)
            pos[e], goal[e], key[e] = spec.draw_reset(self._rs)
        w = WorldArrays(
            pos=pos,
            vel=np.zeros((n, na, 2)),
            comm=np.zeros((n, na, spec.dim_c)),
            goal_idx=goal,
            key_idx=key,
        )
        w.rel, w.dist = numpy_physics.pairwise_geometry(w.pos, na)
        self._w = w
        self._state = spec.state(w)
        self.rewards = np.zeros((n, na))
        self.t = 0

    def step_world(self, world_actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One env step of every environment (§1.2), actions in world order.

        Args:
            world_actions: (N, Na) integer, fork encoding (0 no-op, 1 +x, 2 −x, 3 +y, 4 −y;
                crypto: the message symbol 0..3). Entry i drives world agent i.

        Returns:
            ``(team_reward, terminated, episode_limit_reached)``: (N,) float64 =
            ``rewards[:, team_reward_index]`` (§4.2); (N,) bool, always False; (N,) bool, True
            for all envs on the step that reaches the limit (never with ``episode_limit=None``).
            Per-agent rewards are in :attr:`rewards`.

        Raises:
            RuntimeError: before :meth:`reset` or after the episode limit was reached.
            TypeError/ValueError: ``world_actions`` not integer, of the wrong shape or out of range.
        """
        w = self._require_world()
        limit = self.info.episode_limit
        if limit is not None and self.t >= limit:
            raise RuntimeError(f"episode is over (episode_limit={limit}): call reset(seeds)")
        spec = self.task
        a = check_actions(world_actions, "world_actions", (self.n_envs, self.n_world_agents),
                          spec.n_actions)
        if self._any_movable and self.physics == "native":
            w.pos, w.vel, w.rel, w.dist = _core.particle_step(
                w.pos, w.vel, a, self._force_table, self._contact_dist, self._max_speed
            )  # (N, Ne, 2), (N, Na, 2), (N, Na, Ne, 2), (N, Na, Ne)
        elif self._any_movable:
            force = self._force_table[self._agent_rows, a]  # (N, Na, 2)
            if spec.n_colliders:
                force = numpy_physics.add_contact_forces(
                    force, w.rel, w.dist, spec.n_colliders, self._contact_dist,
                    self._self_pair_one,
                )
            na = self.n_world_agents
            new_pos, w.vel = numpy_physics.integrate(
                w.pos[:, :na], w.vel, force, self._max_speed, self._cap_divisor
            )
            w.pos[:, :na] = new_pos
            w.rel, w.dist = numpy_physics.pairwise_geometry(w.pos, na)
        if self._speakers.size:
            w.comm[:, self._speakers] = self._onehot[a[:, self._speakers]]  # (N, nS, dc)
        self._state = spec.state(w)
        self.rewards = spec.rewards(w)
        self.t += 1
        reached = limit is not None and self.t >= limit
        team = self.rewards[:, spec.team_reward_index].copy()
        return team, np.zeros(self.n_envs, dtype=bool), np.full(self.n_envs, reached)

    # ------------------------------------------------------------ observation
    def world_obs(self) -> list[np.ndarray]:
        """Per world agent i, its raw observation (N, obs_dim_i) float64 (§3) -- the opponents'
        network inputs are ``world_obs()[j]`` for j in :attr:`opponent_world_idx`."""
        state = self._require_state()
        return [state[:, s:e] for s, e in self.task.obs_slices.tolist()]

    def get_obs(self) -> np.ndarray:
        """(N, n_agents, obs_dim) float32: learner k's row is the observation of world agent
        ``learner_world_idx[k]`` (by role, §4.2)."""
        state = self._require_state()
        obs = state[:, self._learner_gather]  # (N, nL·obs_dim)
        return obs.reshape(self.n_envs, self.info.n_agents, self.info.obs_dim).astype(np.float32)

    def get_state(self) -> np.ndarray:
        """(N, state_dim) float32 global state: all agents' observations in world order (§4.2)."""
        return self._require_state().astype(np.float32)

    def state_float64(self) -> np.ndarray:
        """(N, state_dim) float64 global state (a copy; what the reference data records)."""
        return self._require_state().copy()

    def get_avail_actions(self) -> np.ndarray:
        """(N, n_agents, n_actions) bool, all True (no action is ever masked, §4.2)."""
        return np.ones((self.n_envs, self.info.n_agents, self.info.n_actions), dtype=bool)

    # ---------------------------------------------------------- world arrays
    def positions(self) -> np.ndarray:
        """(N, Ne, 2) float64 entity positions (a copy)."""
        return self._require_world().pos.copy()

    def velocities(self) -> np.ndarray:
        """(N, Ne, 2) float64 entity velocities (landmarks: always 0)."""
        w = self._require_world()
        vel = np.zeros_like(w.pos)
        vel[:, : self.n_world_agents] = w.vel
        return vel

    def comm_state(self) -> np.ndarray:
        """(N, Na, dc) float64 communication states (a copy)."""
        return self._require_world().comm.copy()

    def goal_idx(self) -> np.ndarray:
        """(N,) int64 goal landmark index (physical_deception, covert_communication; else 0)."""
        return self._require_world().goal_idx.copy()

    def key_idx(self) -> np.ndarray:
        """(N,) int64 key landmark index (covert_communication; else 0)."""
        return self._require_world().key_idx.copy()

    def _require_world(self) -> WorldArrays:
        if self._w is None:
            raise RuntimeError("call reset(seeds) first")
        return self._w

    def _require_state(self) -> np.ndarray:
        if self._state is None:
            raise RuntimeError("call reset(seeds) first")
        return self._state
