"""The four particle tasks of the RES paper (spec §3): entities, resets, observations, rewards.

Each task is a :class:`PaperTask` holding the static entity tables of the authors' scenario and
three vectorised rules:

* ``draw_reset(rs)``: one environment's reset from a seeded legacy ``np.random.RandomState``,
  drawing in the scenario's order (§3);
* the observation layout, compiled once into a gather index over a per-step feature vector, so
  the global state (N, S) is one ``take`` (§3, §4.2);
* ``rewards(world)``: every agent's reward (N, Na), accumulated in the scenario code's order.

Our names map to the authors' scenarios: predator_prey = simple_tag, world = simple_world,
physical_deception = simple_adversary, covert_communication = simple_crypto.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from res_core.app.envs.paper import physics

__all__ = [
    "TASK_NAMES",
    "SCENARIO_OF",
    "WorldArrays",
    "PaperTask",
    "get_task",
    "bound",
]

TASK_NAMES: tuple[str, ...] = ("predator_prey", "world", "physical_deception", "covert_communication")
#: our task name -> the authors' scenario name
SCENARIO_OF: dict[str, str] = {
    "predator_prey": "simple_tag",
    "world": "simple_world",
    "physical_deception": "simple_adversary",
    "covert_communication": "simple_crypto",
}


@dataclass
class WorldArrays:
    """The mutable state of N environments (float64 everywhere).

    Attributes:
        pos: (N, Ne, 2) entity positions.
        vel: (N, Na, 2) agent velocities (landmarks never move, so theirs are always 0).
        comm: (N, Na, dc) communication states.
        goal_idx: (N,) int64 goal landmark index (adversary, crypto; zeros otherwise).
        key_idx: (N,) int64 key landmark index (crypto; zeros otherwise).
        rel: (N, Na, Ne, 2) ``p_j − p_i`` (agent i to entity j) of the current positions.
        dist: (N, Na, Ne) ``|p_j − p_i|`` of the current positions.
    """

    pos: np.ndarray
    vel: np.ndarray
    comm: np.ndarray
    goal_idx: np.ndarray
    key_idx: np.ndarray
    rel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))


def bound(x: np.ndarray) -> np.ndarray:
    """The out-of-arena penalty of spec §0 for x = |coordinate| >= 0, elementwise float64.

    ``0`` if x < 0.9; ``(x − 0.9)·10`` if 0.9 <= x < 1.0; ``min(exp(2x − 2), 10)`` otherwise.
    """
    # exp(min(2x − 2, 50)) equals exp(2x − 2) wherever the cap of 10 does not apply (e^50 > 10),
    # and never overflows.
    if not (x >= 0.9).any():
        return np.zeros_like(x)
    far = np.minimum(np.exp(np.minimum(2 * x - 2, 50.0)), 10.0)
    return np.where(x < 0.9, 0.0, np.where(x < 1.0, (x - 0.9) * 10, far))


class _Layout:
    """Compiles per-agent observation layouts into one gather index over the feature vector

    ``features = [rel (Na·Ne·2) | vel (Na·2) | pos (Ne·2) | comm (Na·dc) | extra (X)]``

    (per environment, C order). Items: ``("rel", j, i)`` = p_j − p_i for agent i, ``("vel", i)``,
    ``("pos", e)``, ``("comm", i)``, ``("extra", start, width)``.
    """

    def __init__(self, n_entities: int, n_agents: int, dim_c: int) -> None:
        self.ne, self.na, self.dc = n_entities, n_agents, dim_c
        self.off_vel = n_agents * n_entities * 2
        self.off_pos = self.off_vel + n_agents * 2
        self.off_comm = self.off_pos + n_entities * 2
        self.off_extra = self.off_comm + n_agents * dim_c

    def index(self, item: tuple) -> list[int]:
        kind = item[0]
        if kind == "rel":  # p_j − p_i = rel[i, j]
            j, i = item[1], item[2]
            assert i < self.na
            base = (i * self.ne + j) * 2
            return [base, base + 1]
        if kind == "vel":
            return [self.off_vel + 2 * item[1], self.off_vel + 2 * item[1] + 1]
        if kind == "pos":
            return [self.off_pos + 2 * item[1], self.off_pos + 2 * item[1] + 1]
        if kind == "comm":
            start = self.off_comm + self.dc * item[1]
            return list(range(start, start + self.dc))
        if kind == "extra":
            return list(range(self.off_extra + item[1], self.off_extra + item[1] + item[2]))
        raise AssertionError(kind)


class PaperTask:
    """Static description and rules of one task (subclassed per scenario).

    Attributes (all read-only arrays):
        name, scenario: our name and the authors' scenario name.
        entity_names: (Ne,) the authors' names, agents then landmarks.
        size: (Ne,) float64 radii; movable (Ne,), collide (Ne,) bool.
        accel: (Na,) float64 (NaN = unset); max_speed: (Na,) float64 (NaN = no cap).
        adversary, silent: (Na,) bool.
        dim_c, n_actions: dc and K.
        learner_world_idx (nL,), opponent_world_idx (nO,): int64 world indices by role.
        team_reward_index: 0 or −1 (§4.2).
        obs_dims: (Na,) int64; obs_slices: (Na, 2) int64 [start, end) inside the state.
        n_colliders: colliding entities, a prefix of the entity order (0 = no contacts).
        n_extra: width of the task's extra feature block.
    """

    name: str
    scenario: str
    entity_names: tuple[str, ...]
    size: np.ndarray
    movable: np.ndarray
    collide: np.ndarray
    accel: np.ndarray
    max_speed: np.ndarray
    adversary: np.ndarray
    silent: np.ndarray
    dim_c: int
    n_actions: int
    learner_world_idx: np.ndarray
    opponent_world_idx: np.ndarray
    team_reward_index: int
    n_extra: int = 0

    def __init__(self) -> None:
        self.n_agents_world: int = int(self.accel.shape[0])
        self.n_entities: int = len(self.entity_names)
        layouts = self.obs_layouts()
        lay = _Layout(self.n_entities, self.n_agents_world, self.dim_c)
        per_agent = [[k for item in items for k in lay.index(item)] for items in layouts]
        self.obs_dims = np.array([len(p) for p in per_agent], dtype=np.int64)
        ends = np.cumsum(self.obs_dims)
        self.obs_slices = np.stack([ends - self.obs_dims, ends], axis=1).astype(np.int64)
        self.state_gather = np.array([k for p in per_agent for k in p], dtype=np.int64)  # (S,)
        self.state_dim = int(ends[-1])
        col = np.flatnonzero(self.collide)
        self.n_colliders = int(col.size)
        assert np.array_equal(col, np.arange(col.size)), "colliders must be an entity prefix"
        for arr in (self.size, self.movable, self.collide, self.accel, self.max_speed,
                    self.adversary, self.silent, self.learner_world_idx, self.opponent_world_idx,
                    self.obs_dims, self.obs_slices, self.state_gather):
            arr.setflags(write=False)

    # ----------------------------------------------------------------- per task
    def draw_reset(self, rs: np.random.RandomState) -> tuple[np.ndarray, int, int]:
        """One environment's reset draws, in the scenario's order (§3).

        Returns ``(pos (Ne, 2) float64, goal_idx, key_idx)`` (indices 0 where unused).
        """
        raise NotImplementedError

    def obs_layouts(self) -> list[list[tuple]]:
        """Per world agent, its observation as a list of :class:`_Layout` items (§3)."""
        raise NotImplementedError

    def extra_features(self, w: WorldArrays) -> np.ndarray:
        """(N, n_extra) float64 task-specific features used by the layout."""
        return np.zeros((w.pos.shape[0], 0))

    def rewards(self, w: WorldArrays) -> np.ndarray:
        """(N, Na) float64 every agent's reward from the current (post-step) state (§3)."""
        raise NotImplementedError

    def state(self, w: WorldArrays) -> np.ndarray:
        """(N, S) float64 global state = all agents' observations concatenated in world order."""
        n = w.pos.shape[0]
        features = np.concatenate(
            [
                w.rel.reshape(n, -1),  # (N, Na·Ne·2)
                w.vel.reshape(n, -1),  # (N, Na·2)
                w.pos.reshape(n, -1),  # (N, Ne·2)
                w.comm.reshape(n, -1),  # (N, Na·dc)
                self.extra_features(w),  # (N, X)
            ],
            axis=1,
        )
        return features[:, self.state_gather]  # (N, S)

    def contact_dist(self) -> np.ndarray:
        """(Na, n_colliders) float64 ``s_a + s_b`` (the contact threshold r_min)."""
        na, nc = self.n_agents_world, self.n_colliders
        return self.size[:na, None] + self.size[None, :nc]

    def force_table(self) -> np.ndarray:
        """(Na, K, 2) float64 action force of every (agent, action), spec §1.3."""
        na = self.n_agents_world
        return physics.action_force_table(self.accel, self.movable[:na], self.n_actions)

    def speed_caps(self) -> np.ndarray:
        """(Na,) float64 speed caps with +inf for an uncapped agent (``max_speed`` NaN), §1.5."""
        return np.nan_to_num(self.max_speed, nan=np.inf)


def _agents(n: int) -> tuple[str, ...]:
    return tuple(f"agent {i}" for i in range(n))


def _arr(values, dtype=np.float64) -> np.ndarray:
    return np.array(values, dtype=dtype)


class _Tag(PaperTask):
    """simple_tag (§3.1): predators 0..2 (learners), prey 3 (opponent), obstacles 4, 5."""

    name = "predator_prey"
    scenario = "simple_tag"
    entity_names = _agents(4) + ("landmark 0", "landmark 1")
    size = _arr([0.075, 0.075, 0.075, 0.05, 0.2, 0.2])
    movable = _arr([True] * 4 + [False] * 2, bool)
    collide = _arr([True] * 6, bool)
    accel = _arr([3.0, 3.0, 3.0, 4.0])
    max_speed = _arr([1.0, 1.0, 1.0, 1.3])
    adversary = _arr([True, True, True, False], bool)
    silent = _arr([True] * 4, bool)
    dim_c = 2
    n_actions = 5
    learner_world_idx = _arr([0, 1, 2], np.int64)
    opponent_world_idx = _arr([3], np.int64)
    team_reward_index = 0

    def draw_reset(self, rs):
        # one uniform(lo, hi, (k, 2)) call draws the same doubles as k calls of uniform(lo, hi, 2)
        agents = rs.uniform(-1, +1, (4, 2))  # p_0..p_3, x then y each
        landmarks = rs.uniform(-0.9, +0.9, (2, 2))  # L_0, L_1
        return np.concatenate([agents, landmarks]), 0, 0

    def obs_layouts(self):
        out = []
        for i in range(4):
            items = [("vel", i), ("pos", i), ("rel", 4, i), ("rel", 5, i)]
            items += [("rel", j, i) for j in range(4) if j != i]
            items += [("vel", j) for j in range(4) if j != i and not self.adversary[j]]
            out.append(items)
        return out

    # Terms of the two reward sums, in the scenario's statement order (§3.1):
    #   predator: −0.1·d(i, prey) for i = 0, 1, 2, then +10 per touching predator i = 0, 1, 2;
    #   prey:     +0.1·d(prey, i) for i = 0, 1, 2, −10 per touch, −bound(|x|), −bound(|y|).
    # columns of [0.1·d (3) | 10·touch (3) | bound (2)], one row per reward
    _SIGNS = np.array([[-1, -1, -1, 1, 1, 1, 0, 0], [1, 1, 1, -1, -1, -1, -1, -1]], dtype=np.float64)
    _ROWS = np.array([0, 0, 0, 1])  # world agent -> reward row (predators share one)

    def rewards(self, w):
        d = w.dist[:, 3, :3]  # (N, 3): d(prey, predator i)
        touch10 = np.where(d < 0.075 + 0.05, 10.0, 0.0)  # (N, 3): collides(prey, predator i)
        b = bound(np.abs(w.pos[:, 3]))  # (N, 2)
        terms = np.concatenate([0.1 * d, touch10, b], axis=1)[:, None, :] * self._SIGNS  # (N, 2, 8)
        r = physics.ordered_sum(terms)  # (N, 2): predator, prey
        return r[:, self._ROWS]  # (N, 4)


class _World(PaperTask):
    """simple_world (§3.2): predators 0..3 (learners), prey 4, 5 (opponents), obstacle 6,
    food 7, 8, forests 9, 10. Every agent is a silent leader (no forest masking)."""

    name = "world"
    scenario = "simple_world"
    entity_names = _agents(6) + ("landmark 0", "food 0", "food 1", "forest 0", "forest 1")
    size = _arr([0.075] * 4 + [0.045] * 2 + [0.2, 0.03, 0.03, 0.3, 0.3])
    movable = _arr([True] * 6 + [False] * 5, bool)
    collide = _arr([True] * 7 + [False] * 4, bool)
    accel = _arr([3.0] * 4 + [4.0] * 2)
    max_speed = _arr([1.0] * 4 + [1.3] * 2)
    adversary = _arr([True] * 4 + [False] * 2, bool)
    silent = _arr([True] * 6, bool)
    dim_c = 4
    n_actions = 5
    learner_world_idx = _arr([0, 1, 2, 3], np.int64)
    opponent_world_idx = _arr([4, 5], np.int64)
    team_reward_index = 0
    n_extra = 12  # in-forest flags f_k(i), (Na, 2) flattened

    def draw_reset(self, rs):
        pos = np.empty((11, 2))
        pos[:6] = rs.uniform(-1, +1, (6, 2))  # agents
        pos[6:11] = rs.uniform(-0.9, +0.9, (5, 2))  # obstacle, food0, food1, forest0, forest1
        pos[7:9] = rs.uniform(-0.9, +0.9, (2, 2))  # food again (this draw is kept)
        pos[9:11] = rs.uniform(-0.9, +0.9, (2, 2))  # forests again (kept)
        return pos, 0, 0

    def obs_layouts(self):
        out = []
        for i in range(6):
            items = [("vel", i), ("pos", i)] + [("rel", e, i) for e in range(6, 11)]
            items += [("rel", j, i) for j in range(6) if j != i]
            items += [("vel", j) for j in range(6) if j != i and not self.adversary[j]]
            items += [("extra", 2 * i, 2), ("comm", 0)]
            out.append(items)
        return out

    def extra_features(self, w):
        thr = self.size[:6, None] + self.size[None, 9:11]  # (6, 2) s_i + 0.3
        inside = w.dist[:, :6, 9:11] < thr  # (N, 6, 2)
        return np.where(inside, 1.0, -1.0).reshape(w.pos.shape[0], 12)  # (N, 12)

    def rewards(self, w):
        """Terms in the scenario's statement order (§3.2). Predators (shared):
        −0.1·min_g d(i, g) for i = 0..3, then +5 per (prey g, predator i) contact, g-major.
        Prey g: +0.1·d(g, i) for i = 0..3, −5 per contact, −2·bound(|x|), −2·bound(|y|),
        +2 per food touched (food 0, 1), +0.05·min_f d(f, g)."""
        n = w.pos.shape[0]
        d_prey = w.dist[:, 4:6, :4]  # (N, 2, 4): d(prey g, predator i)
        touch5 = np.where(d_prey < 0.045 + 0.075, 5.0, 0.0)  # (N, 2, 4)
        nearest = np.minimum(d_prey[:, 0], d_prey[:, 1])  # (N, 4): min over prey
        pred_terms = np.concatenate([-(0.1 * nearest), touch5.reshape(n, 8)], axis=1)  # (N, 12)
        r_pred = physics.ordered_sum(pred_terms)  # (N,)
        b = bound(np.abs(w.pos[:, 4:6]))  # (N, 2 prey, 2 coords)
        d_food = w.dist[:, 4:6, 7:9]  # (N, 2 prey, 2 food)
        eat2 = np.where(d_food < 0.045 + 0.03, 2.0, 0.0)  # (N, 2, 2)
        food_min = 0.05 * np.minimum(d_food[:, :, 0], d_food[:, :, 1])  # (N, 2)
        prey_terms = np.concatenate(
            [0.1 * d_prey, -touch5, -(2 * b), eat2, food_min[:, :, None]], axis=2
        )  # (N, 2, 13)
        out = np.empty((n, 6))
        out[:, :4] = r_pred[:, None]
        out[:, 4:] = physics.ordered_sum(prey_terms)
        return out


class _Adversary(PaperTask):
    """simple_adversary (§3.3): adversary 0 (opponent), good agents 1, 2 (learners),
    landmarks 3, 4 (one is the goal). Gain 5, no speed cap, no contacts."""

    name = "physical_deception"
    scenario = "simple_adversary"
    entity_names = _agents(3) + ("landmark 0", "landmark 1")
    size = _arr([0.15] * 3 + [0.08] * 2)
    movable = _arr([True] * 3 + [False] * 2, bool)
    collide = _arr([False] * 5, bool)
    accel = _arr([np.nan] * 3)
    max_speed = _arr([np.nan] * 3)
    adversary = _arr([True, False, False], bool)
    silent = _arr([True] * 3, bool)
    dim_c = 2
    n_actions = 5
    learner_world_idx = _arr([1, 2], np.int64)
    opponent_world_idx = _arr([0], np.int64)
    team_reward_index = -1
    n_extra = 4  # goal − p_g for g = 1, 2

    def draw_reset(self, rs):
        goal = int(rs.randint(2))  # == np.random.choice(landmarks)
        pos = rs.uniform(-1, +1, (5, 2))  # p_0..p_2, then L_0, L_1 (the same range)
        return pos, goal, 0

    def obs_layouts(self):
        adv = [("rel", 3, 0), ("rel", 4, 0), ("rel", 1, 0), ("rel", 2, 0)]
        good = []
        for g in (1, 2):
            items = [("extra", 2 * (g - 1), 2), ("rel", 3, g), ("rel", 4, g)]
            items += [("rel", j, g) for j in range(3) if j != g]
            good.append(items)
        return [adv] + good

    def extra_features(self, w):
        n = w.pos.shape[0]
        goal_ent = 3 + w.goal_idx  # (N,)
        goal_minus = w.rel[np.arange(n), 1:3, goal_ent]  # (N, 2 good, 2): p_goal − p_g
        return goal_minus.reshape(n, 4)

    def rewards(self, w):
        n = w.pos.shape[0]
        rows = np.arange(n)
        goal_ent = 3 + w.goal_idx  # (N,)
        d_goal = w.dist[rows, :3, goal_ent]  # (N, 3): d(agent i, goal)
        dg = w.rel[rows, 0, goal_ent]  # (N, 2): p_goal − p_0 (squares: sign-symmetric)
        r_adv = -(dg[:, 0] * dg[:, 0] + dg[:, 1] * dg[:, 1])  # −|p_0 − p_G|²
        r_good = -np.minimum(d_goal[:, 1], d_goal[:, 2]) + d_goal[:, 0]
        return np.stack([r_adv, r_good, r_good], axis=1)  # (N, 3)


class _Crypto(PaperTask):
    """simple_crypto (§3.4): Eve 0 (opponent), Bob 1 and Alice 2 (learners). Nobody moves;
    every agent speaks (its comm state is the one-hot of its action)."""

    name = "covert_communication"
    scenario = "simple_crypto"
    entity_names = _agents(3) + ("landmark 0", "landmark 1")
    size = _arr([0.05] * 5)
    movable = _arr([False] * 5, bool)
    collide = _arr([False] * 5, bool)
    accel = _arr([np.nan] * 3)
    max_speed = _arr([np.nan] * 3)
    adversary = _arr([True, False, False], bool)
    silent = _arr([False] * 3, bool)
    dim_c = 4
    n_actions = 4
    learner_world_idx = _arr([1, 2], np.int64)
    opponent_world_idx = _arr([0], np.int64)
    team_reward_index = -1
    n_extra = 8  # goal colour (4), key (4)

    def draw_reset(self, rs):
        goal = int(rs.randint(2))
        key = int(rs.randint(2))
        pos = rs.uniform(-1, +1, (5, 2))  # p_0..p_2, then L_0, L_1 (drawn, never used)
        return pos, goal, key

    def obs_layouts(self):
        eve = [("comm", 2)]
        bob = [("extra", 4, 4), ("comm", 2)]
        alice = [("extra", 0, 4), ("extra", 4, 4)]
        return [eve, bob, alice]

    def extra_features(self, w):
        eye = np.eye(4)
        return np.concatenate([eye[w.goal_idx], eye[w.key_idx]], axis=1)  # (N, 8)

    def rewards(self, w):
        goal_color = np.eye(4)[w.goal_idx]  # (N, 4)

        def err(c: np.ndarray) -> np.ndarray:  # (N, 4) -> (N,), 0 where c is all zero ("skip")
            e = np.sum(np.square(c - goal_color), axis=1)
            return np.where(np.any(c != 0, axis=1), e, 0.0)

        e_eve = err(w.comm[:, 0])
        e_bob = err(w.comm[:, 1])
        r_eve = 0.0 - e_eve
        r_good = e_eve + (0.0 - e_bob)
        return np.stack([r_eve, r_good, r_good], axis=1)  # (N, 3)


_TASKS: dict[str, PaperTask] = {t.name: t for t in (_Tag(), _World(), _Adversary(), _Crypto())}
assert tuple(sorted(_TASKS)) == tuple(sorted(TASK_NAMES))


def get_task(task: object) -> PaperTask:
    """The :class:`PaperTask` of our task name; ValueError naming ``task`` otherwise."""
    if not isinstance(task, str) or task not in _TASKS:
        raise ValueError(f"task: unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}")
    return _TASKS[task]
