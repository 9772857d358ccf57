"""Tests of the environment layer (res_core.app.envs) against independent mpe2 references.

Only numpy, mpe2, pytest and res_core.app.envs are imported, so this file runs
without the compiled res_core kernels.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mpe2 import simple_adversary_v3, simple_crypto_v3, simple_tag_v3, simple_world_comm_v3

from res_core.app.envs import ENV_NAMES, OPPONENT_NAMES, EnvInfo, TeamEnv, make_env
from res_core.app.envs.opponents import (
    MOVE_DIRECTIONS,
    ForagingEvaders,
    FleeingPrey,
    GoalInferringAdversary,
    PlaintextEve,
    move_toward,
)

MODULES = {
    "predator_prey": simple_tag_v3,
    "physical_deception": simple_adversary_v3,
    "world": simple_world_comm_v3,
    "covert_communication": simple_crypto_v3,
}
CONTROLLED = {
    "predator_prey": ("adversary_0", "adversary_1", "adversary_2"),
    "physical_deception": ("agent_0", "agent_1"),
    "world": ("leadadversary_0", "adversary_0", "adversary_1", "adversary_2"),
    "covert_communication": ("bob_0", "alice_0"),
}
# (n_agents, n_actions, obs_dim, state_dim) as measured from mpe2 (paper Table 2
# has obs/state columns swapped and world state 200).
DIMS = {
    "predator_prey": (3, 5, 16, 62),
    "physical_deception": (2, 5, 10, 28),
    "world": (4, 5, 34, 192),
    "covert_communication": (2, 4, 8, 20),
}


def _reference(name: str):
    return MODULES[name].parallel_env(max_cycles=25, continuous_actions=False)


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.sum(np.square(a - b))))


def _collides(a, b) -> bool:
    return _dist(a.state.p_pos, b.state.p_pos) < a.size + b.size


def _documented_team_reward(name: str, world) -> float:
    """Team reward recomputed from the mpe2 world state with the documented formulas."""
    agents = {a.name: a for a in world.agents}
    if name == "predator_prey":
        prey = agents["agent_0"]
        preds = [agents[f"adversary_{i}"] for i in range(3)]
        return 10.0 * sum(_collides(prey, p) for p in preds)
    if name == "physical_deception":
        adv = agents["adversary_0"]
        goal = adv.goal_a.state.p_pos
        good = min(_dist(agents[a].state.p_pos, goal) for a in ("agent_0", "agent_1"))
        return -good + _dist(adv.state.p_pos, goal)
    if name == "world":
        goods = [agents["agent_0"], agents["agent_1"]]
        advs = [a for a in world.agents if a.adversary]
        leader = agents["leadadversary_0"]
        hits = sum(_collides(g, a) for g in goods for a in advs)
        return 5.0 * hits - 0.1 * min(_dist(g.state.p_pos, leader.state.p_pos) for g in goods)
    assert name == "covert_communication"
    goal = agents["bob_0"].goal_a.color
    bob = -float(np.sum(np.square(agents["bob_0"].state.c - goal)))
    eve = float(np.sum(np.square(agents["eve_0"].state.c - goal)))
    return bob + eve


def _random_actions(env: TeamEnv, rng: np.random.Generator) -> np.ndarray:
    avail = env.get_avail_actions()
    return np.array([rng.choice(np.flatnonzero(m)) for m in avail], dtype=np.int64)


def _rollout(env: TeamEnv, seed: int, action_seed: int) -> dict[str, list]:
    rng = np.random.default_rng(action_seed)
    env.reset(seed)
    out: dict[str, list] = {"obs": [env.get_obs()], "state": [env.get_state()], "r": [], "raw": []}
    while True:
        r, _, info = env.step(_random_actions(env, rng))
        out["obs"].append(env.get_obs())
        out["state"].append(env.get_state())
        out["r"].append(r)
        out["raw"].append(dict(env.last_step.raw_actions))
        if info["episode_limit"]:
            return out


# ---------------------------------------------------------------- shapes
@pytest.mark.parametrize("name", ENV_NAMES)
def test_shapes_dtypes_and_info(name: str) -> None:
    env = make_env(name, seed=3)
    n, k, obs_dim, state_dim = DIMS[name]
    assert env.info == EnvInfo(n, k, obs_dim, state_dim, 25)
    ref = _reference(name)
    assert state_dim == sum(ref.observation_space(a).shape[0] for a in ref.possible_agents)
    assert env.agent_names == CONTROLLED[name]
    obs, state, avail = env.get_obs(), env.get_state(), env.get_avail_actions()
    assert obs.shape == (n, obs_dim) and obs.dtype == np.float32
    assert state.shape == (state_dim,) and state.dtype == np.float32
    assert avail.shape == (n, k) and avail.dtype == np.bool_
    r, term, info = env.step(np.zeros(n, dtype=np.int64))
    assert isinstance(r, float) and term is False and info == {"episode_limit": False}
    assert env.get_obs().shape == (n, obs_dim) and env.get_obs().dtype == np.float32
    env.close()


def test_names_constants() -> None:
    assert ENV_NAMES == ("predator_prey", "physical_deception", "world", "covert_communication")
    assert OPPONENT_NAMES == ("scripted", "random")


# --------------------------------------- state / obs / reward vs mpe2 replay
@pytest.mark.parametrize("name", ENV_NAMES)
@pytest.mark.parametrize("opponent,sticky", [("scripted", 0.0), ("random", 0.5)])
def test_replay_matches_raw_mpe2(name: str, opponent: str, sticky: float) -> None:
    """Replaying the executed raw actions in a fresh mpe2 env reproduces obs,
    state (= concat of ALL raw observations) and the documented team reward."""
    env = make_env(name, opponent=opponent, sticky_prob=sticky, seed=11)
    ref = _reference(name)
    ref_obs, _ = ref.reset(seed=11)
    rng = np.random.default_rng(0)
    world = ref.unwrapped.world
    for _ in range(25):
        expected_state = np.concatenate([ref_obs[a] for a in ref.possible_agents])
        np.testing.assert_array_equal(env.get_state(), expected_state)
        obs = env.get_obs()
        for i, a in enumerate(CONTROLLED[name]):
            np.testing.assert_array_equal(obs[i], ref_obs[a])
        r, _, _ = env.step(_random_actions(env, rng))
        ref_obs, ref_rew, _, _, _ = ref.step(env.last_step.raw_actions)
        team = [ref_rew[a] for a in CONTROLLED[name]]
        if name == "world":
            assert r == ref_rew["leadadversary_0"]
        else:  # every controlled agent gets the same raw reward
            assert all(t == team[0] for t in team)
            assert r == team[0]
        assert math.isclose(r, _documented_team_reward(name, world), abs_tol=1e-9)
    np.testing.assert_array_equal(
        env.get_state(), np.concatenate([ref_obs[a] for a in ref.possible_agents])
    )


def test_world_leader_only_moves() -> None:
    env = make_env("world", seed=5)
    rng = np.random.default_rng(1)
    for _ in range(25):
        env.step(_random_actions(env, rng))
        raw = env.last_step.raw_actions["leadadversary_0"]
        assert 0 <= raw < 5  # say_0 x movement
        assert raw == env.last_step.executed_actions[0]
    # the leader's broadcast (last 4 entries of every adversary's obs) is symbol 0
    np.testing.assert_array_equal(env.get_obs()[:, -4:], np.tile([1.0, 0.0, 0.0, 0.0], (4, 1)))


# ---------------------------------------------------------------- masks
@pytest.mark.parametrize("name", ENV_NAMES)
def test_avail_actions_and_action_validation(name: str) -> None:
    env = make_env(name)
    n, k = env.info.n_agents, env.info.n_actions
    avail = env.get_avail_actions()
    assert avail.all()
    avail[0, 0] = False  # a copy: mutating it must not change the env
    assert env.get_avail_actions().all()
    with pytest.raises(ValueError):
        env.step(np.full(n, k, dtype=np.int64))
    with pytest.raises(ValueError):
        env.step(np.full(n, -1, dtype=np.int64))
    with pytest.raises(ValueError):
        env.step(np.zeros(n + 1, dtype=np.int64))
    with pytest.raises(ValueError):
        env.step(np.zeros(n, dtype=np.float32))
    assert env.t == 0  # rejected steps did not advance the episode
    env.step(np.full(n, k - 1, dtype=np.int64))
    assert env.t == 1


# -------------------------------------------------------- determinism
@pytest.mark.parametrize("name", ENV_NAMES)
def test_same_seed_same_trajectory_different_seed_differs(name: str) -> None:
    env = make_env(name, opponent="random", sticky_prob=0.3)
    a = _rollout(env, seed=7, action_seed=1)
    _rollout(env, seed=8, action_seed=2)  # an episode in between must not leak
    b = _rollout(env, seed=7, action_seed=1)
    other = make_env(name, opponent="random", sticky_prob=0.3, seed=99)
    c = _rollout(other, seed=7, action_seed=1)
    for x in (b, c):
        np.testing.assert_array_equal(np.stack(a["state"]), np.stack(x["state"]))
        np.testing.assert_array_equal(np.stack(a["obs"]), np.stack(x["obs"]))
        assert a["r"] == x["r"] and a["raw"] == x["raw"]
    d = _rollout(env, seed=8, action_seed=1)
    assert not np.array_equal(np.stack(a["state"]), np.stack(d["state"]))


@pytest.mark.parametrize("name", ENV_NAMES)
def test_opponent_randomness_follows_seed(name: str) -> None:
    """With a fixed team policy, opponents' actions depend only on the seed."""
    env = make_env(name, opponent="random")
    runs = []
    for seed in (4, 4, 5):
        env.reset(seed)
        acts = []
        for _ in range(25):
            env.step(np.zeros(env.info.n_agents, dtype=np.int64))
            acts.append([env.last_step.raw_actions[o] for o in env.opponent_names])
        runs.append(acts)
    assert runs[0] == runs[1] and runs[0] != runs[2]


# --------------------------------------------------------- episode limit
@pytest.mark.parametrize("name", ENV_NAMES)
def test_episode_limit(name: str) -> None:
    env = make_env(name, seed=2)
    zeros = np.zeros(env.info.n_agents, dtype=np.int64)
    for t in range(1, 26):
        _, terminated, info = env.step(zeros)
        assert terminated is False
        assert info["episode_limit"] is (t == 25)
    assert env.get_obs().shape == (env.info.n_agents, env.info.obs_dim)  # last obs still there
    with pytest.raises(RuntimeError):
        env.step(zeros)
    env.reset(3)
    _, _, info = env.step(zeros)
    assert info["episode_limit"] is False


# ------------------------------------------------------------ sticky
@pytest.mark.parametrize("name", ["predator_prey", "covert_communication"])
def test_sticky_actions(name: str) -> None:
    n, k = DIMS[name][0], DIMS[name][1]
    chosen = [np.array([(t + i) % k for i in range(n)], dtype=np.int64) for t in range(25)]

    always = make_env(name, sticky_prob=1.0, seed=1)
    never = make_env(name, sticky_prob=0.0, seed=1)
    for t, a in enumerate(chosen):
        always.step(a)
        never.step(a)
        np.testing.assert_array_equal(always.last_step.chosen_actions, a)
        # p = 1: the first executed action is repeated forever
        np.testing.assert_array_equal(always.last_step.executed_actions, chosen[0])
        # p = 0: the chosen action is always executed (it changes every step)
        np.testing.assert_array_equal(never.last_step.executed_actions, a)
        for i, agent in enumerate(CONTROLLED[name]):
            assert always.last_step.raw_actions[agent] == chosen[0][i]
            assert never.last_step.raw_actions[agent] == a[i]

    half = make_env(name, sticky_prob=0.5, seed=1)
    stuck = total = 0
    for ep in range(5):
        half.reset(ep)
        prev = None
        for a in chosen:
            half.step(a)
            ex = half.last_step.executed_actions
            if prev is not None:
                assert np.all((ex == a) | (ex == prev))
                stuck += int(np.sum(ex == prev))
                total += n
            prev = ex
    assert 0.4 < stuck / total < 0.6


# ----------------------------------------------------------- opponents
def test_move_toward() -> None:
    assert move_toward(np.array([0.0, 0.0])) == 0
    assert move_toward(np.array([-1.0, 0.2])) == 1
    assert move_toward(np.array([1.0, -0.2])) == 2
    assert move_toward(np.array([0.1, -1.0])) == 3
    assert move_toward(np.array([0.1, 1.0])) == 4


def _prey_obs(pos: np.ndarray, preds: np.ndarray) -> np.ndarray:
    lms = np.array([[0.9, 0.9], [-0.9, -0.9]]) - pos
    return np.concatenate([[0.0, 0.0], pos, lms.ravel(), (preds - pos).ravel()]).astype(np.float32)


def test_scripted_prey_flees_nearest_predator_in_mpe2() -> None:
    """Played in real mpe2 physics, the scripted prey gets away from the nearest predator."""
    ref = _reference("predator_prey")
    ref.reset(seed=0)
    world = ref.unwrapped.world
    agents = {a.name: a for a in world.agents}
    for i, lm in enumerate(world.landmarks):  # obstacles out of the way
        lm.state.p_pos = np.array([5.0, 5.0 + i])
    preds = np.array([[0.25, 0.1], [-0.7, 0.6], [0.3, -0.8]])
    for i in range(3):
        agents[f"adversary_{i}"].state.p_pos = preds[i].copy()
    agents["agent_0"].state.p_pos = np.zeros(2)
    prey = FleeingPrey(["agent_0"], {"agent_0": 5}, flee_prob=1.0)
    prey.reset(np.random.default_rng(0))

    def nearest() -> float:
        return min(_dist(agents["agent_0"].state.p_pos, p) for p in preds)

    d0 = nearest()
    first = None
    for _ in range(4):
        obs = ref.unwrapped.observe("agent_0")
        act = prey.act({"agent_0": obs})["agent_0"]
        first = act if first is None else first
        ref.step({"adversary_0": 0, "adversary_1": 0, "adversary_2": 0, "agent_0": act})
    assert first == 1  # nearest predator is at +x: move left
    assert nearest() > d0 + 0.05


def test_scripted_prey_details() -> None:
    prey = FleeingPrey(["agent_0"], {"agent_0": 5}, flee_prob=1.0)
    preds = np.array([[0.0, 0.3], [0.8, -0.8], [-0.8, -0.8]])
    obs = _prey_obs(np.array([0.0, 0.0]), preds)
    assert prey.flee_action(obs) == 3  # nearest predator above -> move down
    # beyond the soft edge with no predator close, it heads back into the arena
    far = np.array([[-0.5, 0.5], [-0.5, -0.5], [0.0, 0.9]])
    assert prey.flee_action(_prey_obs(np.array([1.2, 0.0]), far)) == 1
    # default flee probability 0.5: P(action == flee action) = 0.5 + 0.5 / 5
    default = FleeingPrey(["agent_0"], {"agent_0": 5})
    default.reset(np.random.default_rng(0))
    hits = sum(default.act({"agent_0": obs})["agent_0"] == 3 for _ in range(3000))
    assert abs(hits / 3000 - 0.6) < 0.04


def test_goal_inferring_adversary() -> None:
    adv = GoalInferringAdversary(["adversary_0"], {"adversary_0": 5})
    lms = np.array([[0.5, 0.0], [-0.5, 0.0]])
    near0 = np.array([[0.45, 0.1], [-0.1, 0.9]])
    obs = np.concatenate([lms.ravel(), near0.ravel()]).astype(np.float32)
    assert adv.target_landmark(obs) == 0
    assert adv.act({"adversary_0": obs})["adversary_0"] == 2  # landmark 0 is at +x
    near1 = np.array([[0.1, 0.9], [-0.55, -0.05]])
    obs = np.concatenate([lms.ravel(), near1.ravel()]).astype(np.float32)
    assert adv.act({"adversary_0": obs})["adversary_0"] == 1
    # standing on the believed goal: no-op
    obs = np.array([0.01, 0.0, -1.0, 0.0, 0.0, 0.1, 0.5, 0.9], dtype=np.float32)
    assert adv.target_landmark(obs) == 0
    assert adv.act({"adversary_0": obs})["adversary_0"] == 0


def test_goal_inferring_adversary_in_env_heads_to_goal_when_team_gives_it_away() -> None:
    """If both good agents rush to the goal, the scripted adversary ends up near it."""
    env = make_env("physical_deception", seed=21)
    ref = _reference("physical_deception")
    ref.reset(seed=21)
    for _ in range(25):
        acts = [move_toward(o[0:2]) if np.linalg.norm(o[0:2]) > 0.05 else 0 for o in env.get_obs()]
        env.step(np.array(acts, dtype=np.int64))
        ref.step(env.last_step.raw_actions)
    adv = [a for a in ref.unwrapped.world.agents if a.name == "adversary_0"][0]
    assert _dist(adv.state.p_pos, adv.goal_a.state.p_pos) < 0.3


def _evader_obs(pos: np.ndarray, advs_rel: np.ndarray, food_rel: np.ndarray) -> np.ndarray:
    parts = [
        [0.0, 0.0], pos, [0.7, 0.7], food_rel.ravel(), [0.5, -0.5, -0.5, 0.5],
        advs_rel.ravel(), [0.9, 0.0], [-1.0, -1.0], [0.0, 0.0],
    ]
    obs = np.concatenate([np.asarray(p, dtype=np.float64) for p in parts]).astype(np.float32)
    assert obs.shape == (28,)
    return obs


def test_foraging_evaders() -> None:
    ev = ForagingEvaders(["agent_0"], {"agent_0": 5}, scripted_prob=1.0)
    food = np.array([[0.0, 0.6], [0.0, -0.8]])
    far = np.array([[0.9, 0.9], [-0.9, 0.9], [0.9, -0.9], [-0.9, -0.9]])
    assert ev.script_action(_evader_obs(np.zeros(2), far, food)) == 4  # nearest food is up
    close = far.copy()
    close[2] = [0.2, 0.0]
    assert ev.script_action(_evader_obs(np.zeros(2), close, food)) == 1  # flee left
    hidden = far.copy()
    hidden[2] = [0.0, 0.0]  # hidden by a forest: ignored
    assert ev.script_action(_evader_obs(np.zeros(2), hidden, food)) == 4


def test_plaintext_eve() -> None:
    eve = PlaintextEve(["eve_0"], {"eve_0": 4})
    eve.reset(np.random.default_rng(0))
    for j in range(4):
        comm = np.eye(4, dtype=np.float32)[j]
        assert eve.act({"eve_0": comm})["eve_0"] == j % 2
    guesses = {eve.act({"eve_0": np.zeros(4, dtype=np.float32)})["eve_0"] for _ in range(50)}
    assert guesses == {0, 1}


@pytest.mark.parametrize("name", ENV_NAMES)
def test_random_opponent_is_uniform_over_its_actions(name: str) -> None:
    env = make_env(name, opponent="random")
    ref = _reference(name)
    seen: dict[str, set[int]] = {o: set() for o in env.opponent_names}
    for ep in range(4):
        env.reset(ep)
        for _ in range(25):
            env.step(np.zeros(env.info.n_agents, dtype=np.int64))
            for o in env.opponent_names:
                seen[o].add(env.last_step.raw_actions[o])
    for o in env.opponent_names:
        assert seen[o] == set(range(int(ref.action_space(o).n)))


def test_scripted_opponents_used_by_default() -> None:
    env = make_env("covert_communication", seed=0)
    for _ in range(25):
        obs_eve = env.raw_observations()["eve_0"]
        env.step(np.array([0, 3], dtype=np.int64))
        if obs_eve.max() > 0:  # Alice said 3 -> plaintext Eve reads bit 1
            assert env.last_step.raw_actions["eve_0"] == 1
    prey = FleeingPrey(["agent_0"], {"agent_0": 5}, flee_prob=1.0)
    env = make_env("predator_prey", seed=0)
    agree = 0
    for _ in range(25):
        flee = prey.flee_action(env.raw_observations()["agent_0"])
        env.step(np.zeros(3, dtype=np.int64))
        agree += int(env.last_step.raw_actions["agent_0"] == flee)
    assert agree >= 8  # ~60% expected; a random prey agrees ~20%


# ------------------------------------------------- something to learn
def _heuristic(name: str, obs: np.ndarray) -> list[int]:
    if name == "predator_prey":  # chase the prey
        return [move_toward(o[12:14] + 0.2 * o[14:16]) for o in obs]
    if name == "physical_deception":  # closer agent takes the goal, the other the decoy
        acts = []
        for o in obs:
            goal, lms, other = o[0:2], o[2:6].reshape(2, 2), o[8:10]
            if np.linalg.norm(goal) <= np.linalg.norm(goal - other):
                tgt = goal
            else:
                tgt = lms[int(np.argmax(np.linalg.norm(lms - goal, axis=1)))]
            acts.append(0 if np.linalg.norm(tgt) < 0.05 else move_toward(tgt))
        return acts
    if name == "world":  # chase the nearest visible good agent
        acts = []
        for o in obs:
            goods = o[20:24].reshape(2, 2)
            d = np.where(np.abs(goods).sum(1) > 0, np.linalg.norm(goods, axis=1), np.inf)
            acts.append(0 if np.isinf(d.min()) else move_toward(goods[int(np.argmin(d))]))
        return acts
    bob, alice = obs  # Alice sends goal XOR key, Bob decodes with the key
    comm = bob[4:8]
    b = 0 if comm.max() == 0 else int(np.argmax(comm)) ^ int(np.argmax(bob[0:4]))
    return [b, int(np.argmax(alice[0:4])) ^ int(np.argmax(alice[4:8]))]


@pytest.mark.parametrize("name,episodes", [
    ("predator_prey", 10), ("physical_deception", 20), ("world", 4), ("covert_communication", 10),
])
def test_default_opponent_leaves_something_to_learn(name: str, episodes: int) -> None:
    env = make_env(name)
    rng = np.random.default_rng(0)
    means = []
    for policy in ("random", "heuristic"):
        rets = []
        for ep in range(episodes):
            env.reset(500 + ep)
            ret, done = 0.0, False
            while not done:
                if policy == "random":
                    a = _random_actions(env, rng)
                else:
                    a = np.array(_heuristic(name, env.get_obs()), dtype=np.int64)
                r, _, info = env.step(a)
                ret += r
                done = info["episode_limit"]
            rets.append(ret)
        means.append(float(np.mean(rets)))
    assert means[1] > means[0] + 3.0, means


# ------------------------------------------------------------- errors
def test_errors_list_valid_names() -> None:
    with pytest.raises(ValueError) as e:
        make_env("predator-prey")
    assert all(n in str(e.value) for n in ENV_NAMES)
    with pytest.raises(ValueError) as e:
        make_env("world", opponent="maddpg")
    assert all(n in str(e.value) for n in OPPONENT_NAMES)
    for p in (-0.01, 1.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="sticky_prob"):
            make_env("world", sticky_prob=p)
    with pytest.raises(ValueError, match="sticky_prob"):
        make_env("world", sticky_prob="0.5")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="seed"):
        make_env("world", seed=-1)
    env = make_env("covert_communication", sticky_prob=1)
    assert env.sticky_prob == 1.0
    with pytest.raises(ValueError, match="seed"):
        env.reset(-3)


def test_move_directions_match_mpe2_convention() -> None:
    """Action a moves the agent along MOVE_DIRECTIONS[a] in mpe2's physics."""
    ref = _reference("physical_deception")
    for a in range(5):
        ref.reset(seed=0)
        agent = [x for x in ref.unwrapped.world.agents if x.name == "agent_0"][0]
        start = agent.state.p_pos.copy()
        for _ in range(2):
            ref.step({"adversary_0": 0, "agent_0": a, "agent_1": 0})
        delta = agent.state.p_pos - start
        if a == 0:
            assert np.allclose(delta, 0.0)
        else:
            assert float(delta @ MOVE_DIRECTIONS[a]) > 0.0
            assert abs(float(delta @ MOVE_DIRECTIONS[a][::-1])) < 1e-12
