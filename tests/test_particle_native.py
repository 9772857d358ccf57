"""The native physics step (`_core.particle_step`, rust/kernels/src/particle.rs) against its numpy
transcription `res_core.app.envs.paper.physics` (itself checked against the authors' recorded
episodes in test_paper_env.py): bit for bit, on crowded worlds where every contact and speed cap
is exercised, and through whole environments; plus its input checks."""

from __future__ import annotations

import numpy as np
import pytest

from res_core import _core
from res_core.app.envs.paper import TASK_NAMES, PaperVecEnv, get_task
from res_core.app.envs.paper import physics

MOVING_TASKS = [t for t in TASK_NAMES if get_task(t).movable[: get_task(t).n_agents_world].all()]


def task_tables(task: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(force_table (Na, K, 2), contact_dist (Na, nC), max_speed (Na,)) as the env builds them."""
    spec = get_task(task)
    return spec.force_table(), spec.contact_dist(), spec.speed_caps()


def numpy_step(task, pos, vel, actions):
    """The numpy transcription's step, as PaperVecEnv(physics="numpy") runs it."""
    spec = get_task(task)
    na = spec.n_agents_world
    force_table, contact_dist, max_speed = task_tables(task)
    rel, dist = physics.pairwise_geometry(pos, na)
    force = force_table[np.arange(na)[None, :], actions]  # (N, Na, 2)
    if spec.n_colliders:
        force = physics.add_contact_forces(force, rel, dist, spec.n_colliders, contact_dist,
                                           np.eye(na, spec.n_colliders))
    cap_divisor = np.where(np.isinf(max_speed), 1.0, max_speed)
    new_agents, new_vel = physics.integrate(pos[:, :na], vel, force, max_speed, cap_divisor)
    new_pos = pos.copy()
    new_pos[:, :na] = new_agents
    rel, dist = physics.pairwise_geometry(new_pos, na)
    return new_pos, new_vel, rel, dist


@pytest.mark.parametrize("task", MOVING_TASKS)
@pytest.mark.parametrize("box", [0.15, 1.0])
def test_native_step_is_bit_identical_to_numpy(task, box):
    """Worlds packed into a small box (box = 0.15: most pairs overlap, so the soft contacts and
    their ordered fold matter) or spread out, at speeds up to 3 (above every cap)."""
    spec = get_task(task)
    na, ne, k = spec.n_agents_world, spec.n_entities, spec.n_actions
    rng = np.random.default_rng(17)
    n = 64
    pos = rng.uniform(-box, box, size=(n, ne, 2))
    vel = rng.uniform(-3.0, 3.0, size=(n, na, 2))
    vel[:4] = 0.0  # from rest: the one-step acceleration of §1.5
    actions = rng.integers(0, k, size=(n, na))
    force_table, contact_dist, max_speed = task_tables(task)
    got = _core.particle_step(pos, vel, actions, force_table, contact_dist, max_speed)
    want = numpy_step(task, pos, vel, actions)
    for name, g, w in zip(("pos", "vel", "rel", "dist"), got, want):
        assert g.shape == w.shape and g.dtype == np.float64, name
        np.testing.assert_array_equal(g, w, err_msg=name)
    # the check has teeth: the crowded box really has contacts and capped agents
    if box < 0.5 and spec.n_colliders:
        _, dist = physics.pairwise_geometry(pos, na)
        overlaps = dist[:, :, : spec.n_colliders] < contact_dist
        overlaps[:, np.arange(na), np.arange(na)] = False
        assert overlaps.sum() > n
    speed = np.hypot(*np.moveaxis(got[1], -1, 0))  # (N, Na)
    capped = np.isfinite(max_speed)
    assert not capped.any() or np.any(np.isclose(speed[:, capped], max_speed[capped], rtol=1e-12))


@pytest.mark.parametrize("task", TASK_NAMES)
def test_native_and_numpy_envs_agree_bit_for_bit(task):
    """Two environments, one per backend, driven by the same random actions past the limit:
    every position, velocity, reward and state is equal at every step."""
    spec = get_task(task)
    n, steps = 16, 60
    native = PaperVecEnv(task, n, episode_limit=None)
    reference = PaperVecEnv(task, n, episode_limit=None, physics="numpy")
    seeds = np.arange(100, 100 + n)
    native.reset(seeds)
    reference.reset(seeds)
    rng = np.random.default_rng(3)
    for _ in range(steps):
        a = rng.integers(0, spec.n_actions, size=(n, spec.n_agents_world))
        team_n, _, _ = native.step_world(a)
        team_r, _, _ = reference.step_world(a)
        np.testing.assert_array_equal(team_n, team_r)
        np.testing.assert_array_equal(native.rewards, reference.rewards)
        np.testing.assert_array_equal(native.positions(), reference.positions())
        np.testing.assert_array_equal(native.velocities(), reference.velocities())
        np.testing.assert_array_equal(native.state_float64(), reference.state_float64())
        np.testing.assert_array_equal(native.get_obs(), reference.get_obs())


def test_free_agent_hand_computed():
    """One predator far from everything pushes +x from rest: F = accel² = 9, v = 9·dt = 0.9 is
    under the cap 1.0, p += 0.09; a second moving at 2 along y with no-op keeps 0.75·2 = 1.5, capped
    to 1.0 along y (spec §1.5, Table 15)."""
    force_table, contact_dist, max_speed = task_tables("predator_prey")
    ne = get_task("predator_prey").n_entities
    pos = np.zeros((1, ne, 2))
    pos[0, :, 0] = np.arange(ne) * 10.0  # far apart: no contact
    vel = np.zeros((1, 4, 2))
    vel[0, 1] = [0.0, 2.0]
    new_pos, new_vel, rel, dist = _core.particle_step(pos, vel, np.array([[1, 0, 0, 0]]),
                                                      force_table, contact_dist, max_speed)
    np.testing.assert_allclose(new_vel[0, 0], [0.9, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(new_vel[0, 1], [0.0, 1.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(new_pos[0, 0], [0.09, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(new_pos[0, 1], [10.0, 0.1], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(new_pos[0, 4:], pos[0, 4:])  # landmarks stay
    np.testing.assert_array_equal(rel[0, 2, 0], new_pos[0, 0] - new_pos[0, 2])
    assert dist[0, 0, 1] == pytest.approx(np.hypot(*(new_pos[0, 1] - new_pos[0, 0])), abs=1e-15)


# ------------------------------------------------------------------ bad input
def good_args(n: int = 2):
    force_table, contact_dist, max_speed = task_tables("predator_prey")
    ne = get_task("predator_prey").n_entities
    pos = np.random.default_rng(0).uniform(-1, 1, size=(n, ne, 2))
    return dict(pos=pos, vel=np.zeros((n, 4, 2)), actions=np.zeros((n, 4), dtype=np.int64),
                force_table=force_table, contact_dist=contact_dist, max_speed=max_speed)


def call(**overrides):
    args = good_args()
    args.update(overrides)
    return _core.particle_step(args["pos"], args["vel"], args["actions"], args["force_table"],
                               args["contact_dist"], args["max_speed"])


@pytest.mark.parametrize("name,bad,exc", [
    ("pos", np.zeros((2, 6, 2), dtype=np.float32), TypeError),
    ("pos", np.zeros((2, 6)), ValueError),
    ("pos", np.asfortranarray(np.zeros((2, 6, 2))), ValueError),
    ("pos", np.full((2, 6, 2), np.nan), ValueError),
    ("pos", np.zeros((2, 3, 2)), ValueError),  # fewer entities than agents
    ("vel", np.zeros((3, 4, 2)), ValueError),  # N disagrees with pos
    ("vel", np.zeros((2, 4, 3)), ValueError),
    ("vel", np.full((2, 4, 2), np.inf), ValueError),
    ("actions", np.zeros((2, 4), dtype=np.int32), TypeError),
    ("actions", np.full((2, 4), 5, dtype=np.int64), ValueError),
    ("actions", np.full((2, 4), -1, dtype=np.int64), ValueError),
    ("actions", np.zeros((2, 3), dtype=np.int64), ValueError),
    ("force_table", np.zeros((4, 5, 3)), ValueError),
    ("force_table", np.full((4, 5, 2), np.nan), ValueError),
    ("contact_dist", np.zeros((4, 2)), ValueError),  # colliders must include every agent
    ("contact_dist", np.zeros((3, 6)), ValueError),
    ("contact_dist", np.full((4, 6), -0.1), ValueError),
    ("max_speed", np.zeros(4), ValueError),
    ("max_speed", np.full(4, np.nan), ValueError),
    ("max_speed", np.ones(3), ValueError),
    ("pos", [[0.0]], TypeError),
])
def test_bad_input_names_the_argument(name, bad, exc):
    with pytest.raises(exc, match=name):
        call(**{name: bad})


def test_action_error_says_where():
    a = np.zeros((2, 4), dtype=np.int64)
    a[1, 2] = 7
    with pytest.raises(ValueError, match=r"actions: action indices must be in \[0, 5\), got 7 "
                                         r"\(env 1, agent 2\)"):
        call(actions=a)


def test_no_worlds_and_no_contacts():
    args = good_args(0)
    out = _core.particle_step(*args.values())
    assert [o.shape for o in out] == [(0, 6, 2), (0, 4, 2), (0, 4, 6, 2), (0, 4, 6)]
    # nC = 0 (physical deception's table): agents pass through each other
    args = good_args(1)
    args["pos"][0, :4] = 0.0
    args["contact_dist"] = np.zeros((4, 0))
    new_pos, new_vel, _, _ = _core.particle_step(*args.values())
    np.testing.assert_array_equal(new_vel, 0.0)
    np.testing.assert_array_equal(new_pos, args["pos"])


def test_env_rejects_unknown_physics():
    with pytest.raises(ValueError, match="physics"):
        PaperVecEnv("predator_prey", 2, physics="torch")


def test_colliders_at_the_same_position_are_refused():
    """The numpy transcription turns a contact at distance 0 into 0/0 = NaN, which would reach every
    observation; the native step refuses it, naming the env and the pair (found by fuzzing)."""
    pos = good_args()["pos"].copy()
    pos[1, 3] = pos[1, 0]  # predator_prey: agent 0 and agent 3 (the prey, a collider) coincide
    with np.errstate(invalid="ignore"):
        want = numpy_step("predator_prey", pos, np.zeros((2, 4, 2)), np.zeros((2, 4), dtype=np.int64))
    assert np.isnan(want[1][1]).any() and np.isfinite(want[1][0]).all()  # the NaN is env 1's alone
    with pytest.raises(ValueError, match=r"pos: agent 0 and collider 3 of env 1 are at the same position"):
        call(pos=pos)
