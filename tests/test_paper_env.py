"""res_core.app.envs.paper against the reference episodes recorded from the authors' code
(tests/data/paper_mpe, see its README.md) and against hand-computed cases of the spec."""

from __future__ import annotations

import glob
import math
import os

import numpy as np
import pytest

from res_core.app.envs.paper import (
    ACTION_ORDERS,
    SCENARIO_OF,
    TASK_NAMES,
    PaperVecEnv,
    get_task,
    replay,
    world_actions,
)
from res_core.app.envs.paper import physics
from res_core.app.envs.base import EnvInfo

DATA = os.path.join(os.path.dirname(__file__), "data", "paper_mpe")
TASK_OF = {scenario: task for task, scenario in SCENARIO_OF.items()}
FILES = sorted(os.path.basename(p) for p in glob.glob(os.path.join(DATA, "*.npz")))
ATOL = 1e-9  # the data README's tolerance for floats; discrete values must be equal


def load(name: str) -> dict[str, np.ndarray]:
    with np.load(os.path.join(DATA, name)) as f:
        return {k: f[k] for k in f.files}


def data_limit(d: dict) -> int | None:
    return None if int(d["episode_limit"]) < 0 else int(d["episode_limit"])


def test_every_public_set_is_present():
    expected = {f"{s}_public.npz" for s in SCENARIO_OF.values()} | {
        "simple_tag_long.npz", "simple_tag_opponent.npz", "simple_world_opponent.npz",
        "simple_adversary_opponent.npz", "simple_adversary_opponent_byrole.npz",
        "simple_crypto_opponent.npz", "simple_crypto_opponent_byrole.npz",
    }
    assert expected <= set(FILES)


# ------------------------------------------------------------------ replay parity
FLOAT_KEYS = ("init_pos", "init_vel", "init_comm", "init_state", "pos", "vel", "comm", "state",
              "rewards", "team_reward")
DISCRETE_KEYS = ("done", "limit_flag", "goal_idx", "key_idx")


@pytest.mark.parametrize("physics_backend", ["native", "numpy"])
@pytest.mark.parametrize("name", FILES)
def test_replay_matches_reference(name, physics_backend):
    d = load(name)
    task = TASK_OF[str(d["task"])]
    out = replay(task, d["seeds"], d["actions"], episode_limit=data_limit(d),
                 physics=physics_backend)
    for key in FLOAT_KEYS:
        assert out[key].shape == d[key].shape, key
        assert out[key].dtype == np.float64, key
        np.testing.assert_allclose(out[key], d[key], rtol=0, atol=ATOL, err_msg=key)
    for key in DISCRETE_KEYS:
        if key in d:
            np.testing.assert_array_equal(out[key], d[key], err_msg=key)
    assert ("goal_idx" in out) == ("goal_idx" in d) and ("key_idx" in out) == ("key_idx" in d)
    # discrete parts of the float arrays must be exact
    if task == "covert_communication":
        for key in ("rewards", "team_reward", "comm", "state", "init_state"):
            np.testing.assert_array_equal(out[key], d[key], err_msg=key)
    if task == "world":
        slices = d["obs_slices"]
        for i, (s, _) in enumerate(slices):
            flag = slice(s + 28, s + 30) if i < 4 else slice(s + 26, s + 28)  # in-forest flags
            np.testing.assert_array_equal(out["state"][..., flag], d["state"][..., flag])


def test_long_set_runs_past_the_limit_without_done():
    d = load("simple_tag_long.npz")
    assert int(d["T"]) == 100 and int(d["episode_limit"]) == -1
    out = replay("predator_prey", d["seeds"], d["actions"], episode_limit=None)
    assert not out["done"].any()
    np.testing.assert_allclose(out["pos"][:, 99], d["pos"][:, 99], rtol=0, atol=ATOL)


@pytest.mark.parametrize("name", [f for f in FILES if "_opponent" in f])
def test_opponent_sets_obs_and_action_order(name):
    """The opponents' inputs are our world_obs (float32), and the stored world-order actions are
    world_actions(learner_actions, opp_actions) in the set's order (spec §6)."""
    d = load(name)
    task = TASK_OF[str(d["task"])]
    order = "by_role" if str(d["mode"]) == "opp_byrole" else "authors"
    n_ep, n_steps = d["actions"].shape[:2]
    env = PaperVecEnv(task, n_ep)
    env.reset(d["seeds"])
    for t in range(n_steps):
        obs = env.world_obs()
        for k, j in enumerate(env.opponent_world_idx):
            np.testing.assert_array_equal(obs[j].astype(np.float32), d["opp_obs"][:, t, k])
        joint = world_actions(task, d["learner_actions"][:, t], d["opp_actions"][:, t], order)
        np.testing.assert_array_equal(joint, d["actions"][:, t])
        env.step_world(joint)
    np.testing.assert_allclose(env.state_float64(), d["state"][:, -1], rtol=0, atol=ATOL)


# ------------------------------------------------------------------ static tables
@pytest.mark.parametrize("scenario", list(TASK_OF))
def test_task_tables_match_reference(scenario):
    d = load(f"{scenario}_public.npz")
    spec = get_task(TASK_OF[scenario])
    assert spec.scenario == scenario
    assert list(spec.entity_names) == d["entity_names"].tolist()
    np.testing.assert_array_equal(spec.size, d["entity_size"])
    np.testing.assert_array_equal(spec.movable, d["entity_movable"])
    np.testing.assert_array_equal(spec.collide, d["entity_collide"])
    np.testing.assert_array_equal(spec.accel, d["agent_accel"])  # NaN == NaN here
    np.testing.assert_array_equal(spec.max_speed, d["agent_max_speed"])
    np.testing.assert_array_equal(spec.adversary, d["agent_adversary"])
    np.testing.assert_array_equal(spec.obs_dims, d["obs_dims"])
    np.testing.assert_array_equal(spec.obs_slices, d["obs_slices"])
    np.testing.assert_array_equal(spec.learner_world_idx, d["learner_world_idx"])
    np.testing.assert_array_equal(spec.opponent_world_idx, d["opponent_world_idx"])
    assert (spec.dim_c, spec.n_actions, spec.team_reward_index) == (
        int(d["dim_c"]), int(d["n_actions"]), int(d["team_reward_index"]))


# spec §4.1: (n_agents, n_actions, obs_shape, state_shape), n_world_agents, opponent obs length
INTERFACE = {
    "predator_prey": ((3, 5, 16, 62), 4, 14),
    "world": ((4, 5, 34, 200), 6, 32),
    "physical_deception": ((2, 5, 10, 28), 3, 8),
    "covert_communication": ((2, 4, 8, 20), 3, 4),
}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_interface_numbers_and_dtypes(task):
    (n_agents, n_actions, obs_dim, state_dim), n_world, opp_dim = INTERFACE[task]
    env = PaperVecEnv(task, 3)
    assert env.info == EnvInfo(n_agents, n_actions, obs_dim, state_dim, 25)
    assert env.n_world_agents == n_world and env.opponent_obs_dim == opp_dim
    d = load(f"{SCENARIO_OF[task]}_public.npz")
    env.reset(d["seeds"][:3])
    obs, state = env.get_obs(), env.get_state()
    assert obs.shape == (3, n_agents, obs_dim) and obs.dtype == np.float32
    assert state.shape == (3, state_dim) and state.dtype == np.float32
    avail = env.get_avail_actions()
    assert avail.shape == (3, n_agents, n_actions) and avail.dtype == bool and avail.all()
    ref = d["init_state"][:3]
    np.testing.assert_array_equal(state, ref.astype(np.float32))
    for k, j in enumerate(env.learner_world_idx):  # learners by role
        s, e = d["obs_slices"][j]
        np.testing.assert_array_equal(obs[:, k], ref[:, s:e].astype(np.float32))
    world = env.world_obs()
    assert [o.shape[1] for o in world] == d["obs_dims"].tolist()
    assert all(o.dtype == np.float64 for o in world)


# ------------------------------------------------------------------ physics, hand-computed
# spec §1.5: from rest, action 1 (+x) every step, no contact: (v_x, x) after steps 1..4
TABLE_15 = {
    "predator": [(0.9, 0.09), (1.0, 0.19), (1.0, 0.29), (1.0, 0.39)],
    "prey": [(1.3, 0.13), (1.3, 0.26), (1.3, 0.39), (1.3, 0.52)],
    "adversary agent": [(0.5, 0.05), (0.875, 0.1375), (1.15625, 0.253125), (1.3671875, 0.38984375)],
}


def test_action_forces_square_accel():
    tag = get_task("predator_prey")
    table = physics.action_force_table(tag.accel, tag.movable[:4], 5)
    np.testing.assert_array_equal(table[0, 1], [9.0, 0.0])  # accel 3 -> 9·δ
    np.testing.assert_array_equal(table[3, 4], [0.0, -16.0])  # accel 4 -> 16·δ, action 4 = −y
    np.testing.assert_array_equal(table[1, 2], [-9.0, 0.0])  # action 2 = −x
    np.testing.assert_array_equal(table[2, 0], [0.0, 0.0])
    adv = get_task("physical_deception")
    np.testing.assert_array_equal(physics.action_force_table(adv.accel, adv.movable[:3], 5)[0, 3],
                                  [0.0, 5.0])  # no accel: gain 5, +y


@pytest.mark.parametrize("who,force,cap", [("predator", 9.0, 1.0), ("prey", 16.0, 1.3),
                                           ("adversary agent", 5.0, np.inf)])
def test_integration_table_15(who, force, cap):
    pos = np.zeros((1, 1, 2))
    vel = np.zeros((1, 1, 2))
    f = np.array([[[force, 0.0]]])
    cap_arr = np.array([cap])
    for vx, x in TABLE_15[who]:
        pos, vel = physics.integrate(pos, vel, f, cap_arr, np.where(np.isinf(cap_arr), 1.0, cap_arr))
        assert vel[0, 0, 0] == pytest.approx(vx, abs=1e-12) and vel[0, 0, 1] == 0.0
        assert pos[0, 0, 0] == pytest.approx(x, abs=1e-12) and pos[0, 0, 1] == 0.0


def test_adversary_env_moves_as_table_15():
    """physical_deception has no contacts: every agent pushed +x from rest follows the table."""
    env = PaperVecEnv("physical_deception", 2)
    env.reset(np.array([3, 4]))
    x0 = env.positions()[:, :3, 0]
    for vx, x in TABLE_15["adversary agent"]:
        env.step_world(np.ones((2, 3), dtype=np.int64))
        np.testing.assert_allclose(env.velocities()[:, :3, 0], vx, rtol=0, atol=1e-12)
        np.testing.assert_allclose(env.positions()[:, :3, 0] - x0, x, rtol=0, atol=1e-12)


def test_contact_example_14():
    """Two predators at rest overlapping by 0.01 u (r = 0.14, r_min = 0.15): pen = 0.0100000454,
    force magnitude 1.00 each, pushing apart; after one step they separate at 0.1 u/s each."""
    pos = np.array([[[0.0, 0.0], [0.14, 0.0]]])  # (1, 2, 2)
    rel, dist = physics.pairwise_geometry(pos, 2)
    contact_dist = np.full((2, 2), 0.075 + 0.075)
    force = physics.add_contact_forces(np.zeros((1, 2, 2)), rel, dist, 2, contact_dist, np.eye(2))
    pen = 0.001 * math.log1p(math.exp(-(0.14 - 0.15) / 0.001))  # independent scalar softplus
    assert pen == pytest.approx(0.0100000454, abs=1e-10)
    np.testing.assert_allclose(force[0], [[-100 * pen, 0.0], [100 * pen, 0.0]], rtol=1e-14, atol=0)
    assert abs(force[0, 0, 0]) == pytest.approx(1.00, abs=1e-5)
    _, vel = physics.integrate(pos, np.zeros((1, 2, 2)), force, np.array([1.0, 1.0]), np.ones(2))
    np.testing.assert_allclose(vel[0, :, 0], [-0.1, 0.1], atol=1e-6)


def test_contact_accumulates_in_pair_order():
    """Three overlapping agents: the total force on each equals the scalar fork loop over pairs
    (a, b), a < b, in lexicographic order (a transcription of spec §1.4), bit for bit."""
    rng = np.random.default_rng(5)
    pos = rng.uniform(-0.1, 0.1, size=(1, 3, 2))
    action = rng.integers(-9, 10, size=(1, 3, 2)).astype(np.float64)
    size = 0.075
    ref = [action[0, i].copy() for i in range(3)]
    for a in range(3):
        for b in range(a + 1, 3):
            dp = pos[0, a] - pos[0, b]
            r = np.sqrt(np.sum(np.square(dp)))
            pen = np.logaddexp(0, -(r - 2 * size) / 0.001) * 0.001
            f = 100.0 * dp / r * pen
            ref[a] = f + ref[a]
            ref[b] = -f + ref[b]
    rel, dist = physics.pairwise_geometry(pos, 3)
    got = physics.add_contact_forces(action, rel, dist, 3, np.full((3, 3), 2 * size), np.eye(3))
    np.testing.assert_array_equal(got[0], np.stack(ref))


# ------------------------------------------------------------------ resets
RESET_RANGES = {  # (agent half-range, landmark half-range) of spec §3
    "predator_prey": (1.0, 0.9),
    "world": (1.0, 0.9),
    "physical_deception": (1.0, 1.0),
    "covert_communication": (1.0, 1.0),
}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_reset_distribution(task):
    n = 4000
    env = PaperVecEnv(task, n)
    env.reset(np.arange(10_000, 10_000 + n))
    pos = env.positions()
    na = env.n_world_agents
    agent_half, landmark_half = RESET_RANGES[task]
    assert np.all(np.abs(pos[:, :na]) <= agent_half) and np.all(np.abs(pos[:, na:]) <= landmark_half)
    # uniform: mean 0, variance half²/3, within 5 standard errors
    for block, half in ((pos[:, :na], agent_half), (pos[:, na:], landmark_half)):
        se_mean = half / math.sqrt(3 * n)
        assert np.all(np.abs(block.mean(axis=0)) < 5 * se_mean)
        assert np.all(np.abs(block.var(axis=0) - half**2 / 3) < 5 * half**2 * math.sqrt(4 / 45 / n))
    assert np.all(env.velocities() == 0) and np.all(env.comm_state() == 0)
    tol = 4 * math.sqrt(0.25 / n)  # binomial(n, 1/2), 4 standard deviations
    if task in ("physical_deception", "covert_communication"):
        goal = env.goal_idx()
        assert set(np.unique(goal).tolist()) == {0, 1} and abs(goal.mean() - 0.5) < tol
    if task == "covert_communication":
        key = env.key_idx()
        assert abs(key.mean() - 0.5) < tol and abs((key == goal).mean() - 0.5) < tol


def test_reset_is_the_legacy_global_stream():
    """init_pos equals the spec's draws from np.random.seed(seed) (global legacy RNG), world's
    food and forests drawn twice with the second draw kept (spec §3.2)."""
    seeds = np.array([0, 7, 2**32 - 1])
    env = PaperVecEnv("world", 3)
    env.reset(seeds)
    state = np.random.get_state()
    try:
        for e, seed in enumerate(seeds.tolist()):
            np.random.seed(seed)
            agents = [np.random.uniform(-1, +1, 2) for _ in range(6)]
            landmarks = [np.random.uniform(-0.9, +0.9, 2) for _ in range(5)]
            landmarks[1:3] = [np.random.uniform(-0.9, +0.9, 2) for _ in range(2)]
            landmarks[3:5] = [np.random.uniform(-0.9, +0.9, 2) for _ in range(2)]
            np.testing.assert_array_equal(env.positions()[e], np.stack(agents + landmarks))
    finally:
        np.random.set_state(state)


# ------------------------------------------------------------------ limit semantics
def test_episode_limit_semantics():
    env = PaperVecEnv("predator_prey", 2)
    env.reset(np.array([1, 2]))
    for t in range(1, 26):
        team, terminated, reached = env.step_world(np.zeros((2, 4), dtype=np.int64))
        assert team.shape == (2,) and team.dtype == np.float64
        np.testing.assert_array_equal(team, env.rewards[:, 0])
        assert not terminated.any() and terminated.dtype == bool
        assert reached.tolist() == [t == 25] * 2
    with pytest.raises(RuntimeError, match="reset"):
        env.step_world(np.zeros((2, 4), dtype=np.int64))
    env.reset(np.array([1, 2]))  # a reset starts a fresh 25-step episode
    assert env.t == 0
    unlimited = PaperVecEnv("predator_prey", 2, episode_limit=None)
    assert unlimited.info.episode_limit is None
    unlimited.reset(np.array([1, 2]))
    for _ in range(40):
        _, terminated, reached = unlimited.step_world(np.zeros((2, 4), dtype=np.int64))
        assert not reached.any() and not terminated.any()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_batch_equals_single_env_runs(task):
    n, steps = 5, 30
    seeds = np.array([11, 0, 99, 5, 2**31])
    rng = np.random.default_rng(1)
    spec = get_task(task)
    actions = rng.integers(spec.n_actions, size=(n, steps, spec.n_agents_world))
    batch = replay(task, seeds, actions, episode_limit=None)
    for e in range(n):
        single = replay(task, seeds[e:e + 1], actions[e:e + 1], episode_limit=None)
        for key, value in single.items():
            np.testing.assert_array_equal(batch[key][e:e + 1], value, err_msg=key)


def test_team_reward_index():
    """team reward = rewards[0] (tag, world) or rewards[-1] (adversary, crypto), spec §4.2."""
    for task, idx in (("predator_prey", 0), ("world", 0), ("physical_deception", 2),
                      ("covert_communication", 2)):
        d = load(f"{SCENARIO_OF[task]}_public.npz")
        out = replay(task, d["seeds"][:4], d["actions"][:4])
        np.testing.assert_array_equal(out["team_reward"], out["rewards"][..., idx])


# ------------------------------------------------------------------ action order
def test_world_actions_orders():
    la = np.array([[1, 2], [3, 4]])
    oa = np.array([[0], [2]])
    np.testing.assert_array_equal(world_actions("physical_deception", la, oa, "by_role"),
                                  [[0, 1, 2], [2, 3, 4]])
    np.testing.assert_array_equal(world_actions("physical_deception", la, oa, "authors"),
                                  [[1, 2, 0], [3, 4, 2]])
    np.testing.assert_array_equal(world_actions("covert_communication", la % 4, oa, "by_role"),
                                  [[0, 1, 2], [2, 3, 0]])
    lt, ot = np.array([[4, 3, 2]]), np.array([[1]])
    for order in ACTION_ORDERS:  # tag/world: the learners come first in world order anyway
        np.testing.assert_array_equal(world_actions("predator_prey", lt, ot, order), [[4, 3, 2, 1]])
    np.testing.assert_array_equal(
        world_actions("world", np.array([[1, 2, 3, 4]]), np.array([[0, 1]]), "by_role"),
        [[1, 2, 3, 4, 0, 1]])
    assert world_actions("physical_deception", la, oa).dtype == np.int64  # default by_role


# ------------------------------------------------------------------ bad input
def tag_actions(e=2, t=3):
    return np.zeros((e, t, 4), dtype=np.int64)


@pytest.mark.parametrize("kwargs,exc,match", [
    (dict(task="simple_tag"), ValueError, "task"),
    (dict(task=3), ValueError, "task"),
    (dict(seeds=np.array([0.0, 1.0])), TypeError, "seeds"),
    (dict(seeds=np.array([True, False])), TypeError, "seeds"),
    (dict(seeds=np.array([0, -1])), ValueError, "seeds"),
    (dict(seeds=np.array([0, 2**32])), ValueError, "seeds"),
    (dict(seeds=np.array([[0, 1]])), ValueError, "seeds"),
    (dict(actions=tag_actions(3)), ValueError, "actions"),
    (dict(actions=np.zeros((2, 3, 3), dtype=np.int64)), ValueError, "actions"),
    (dict(actions=np.zeros((2, 3), dtype=np.int64)), ValueError, "actions"),
    (dict(actions=np.zeros((2, 0, 4), dtype=np.int64)), ValueError, "actions"),
    (dict(actions=tag_actions().astype(np.float64)), TypeError, "actions"),
    (dict(actions=tag_actions() + 5), ValueError, "actions"),
    (dict(actions=tag_actions() - 1), ValueError, "actions"),
    (dict(actions=tag_actions(t=26)), ValueError, "episode_limit"),
    (dict(episode_limit=0), ValueError, "episode_limit"),
    (dict(episode_limit=2.5), TypeError, "episode_limit"),
    (dict(episode_limit=True), TypeError, "episode_limit"),
])
def test_replay_bad_input(kwargs, exc, match):
    args = dict(task="predator_prey", seeds=np.array([0, 1]), actions=tag_actions())
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        replay(**args)


def test_crypto_action_range_is_four():
    with pytest.raises(ValueError, match=r"actions.*\[0, 4\)"):
        replay("covert_communication", np.array([0]), np.full((1, 2, 3), 4))


def test_vec_env_bad_input():
    with pytest.raises(ValueError, match="task"):
        PaperVecEnv("tag", 2)
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="n_envs"):
            PaperVecEnv("predator_prey", bad)
    with pytest.raises(ValueError, match="episode_limit"):
        PaperVecEnv("predator_prey", 2, episode_limit=-3)
    env = PaperVecEnv("predator_prey", 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step_world(np.zeros((2, 4), dtype=np.int64))
    with pytest.raises(RuntimeError, match="reset"):
        env.get_obs()
    with pytest.raises(ValueError, match="seeds"):
        env.reset(np.array([0, 1, 2]))
    env.reset(np.array([0, 1]))
    with pytest.raises(ValueError, match="world_actions"):
        env.step_world(np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(TypeError, match="world_actions"):
        env.step_world(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="world_actions"):
        env.step_world(np.full((2, 4), 5))


def test_world_actions_bad_input():
    la, oa = np.zeros((2, 2), dtype=np.int64), np.zeros((2, 1), dtype=np.int64)
    with pytest.raises(ValueError, match="action_order"):
        world_actions("physical_deception", la, oa, "pymarl")
    with pytest.raises(ValueError, match="task"):
        world_actions("simple_adversary", la, oa)
    with pytest.raises(ValueError, match="learner_actions"):
        world_actions("physical_deception", np.zeros((2, 3), dtype=np.int64), oa)
    with pytest.raises(ValueError, match="learner_actions"):
        world_actions("physical_deception", np.zeros(2, dtype=np.int64), oa)
    with pytest.raises(ValueError, match="opponent_actions"):
        world_actions("physical_deception", la, np.zeros((3, 1), dtype=np.int64))
    with pytest.raises(ValueError, match="opponent_actions"):
        world_actions("physical_deception", la, oa + 5)
    with pytest.raises(TypeError, match="learner_actions"):
        world_actions("physical_deception", la.astype(float), oa)


def test_softplus_cut_is_exact():
    """Contacts skip logaddexp below SOFTPLUS_ZERO_BELOW: there it is exactly 0 (exp underflows)."""
    x = np.linspace(-2000.0, physics.SOFTPLUS_ZERO_BELOW, 10_001)
    assert np.all(np.logaddexp(0.0, x) == 0.0)
    assert np.logaddexp(0.0, -700.0) > 0.0  # and the cut is not far above the underflow
