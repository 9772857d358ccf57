"""The mpe2 suite (N copies behind the team-env protocol) against raw mpe2, and the scripted
opponents in mpe2's encoding."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mpe2 import simple_adversary_v3, simple_crypto_v3, simple_spread_v3, simple_tag_v3, simple_world_comm_v3

from res_core.app.envs import SUITES, EnvInfo, EpisodeSeeds
from res_core.app.envs.mpe2 import MPE2_ENCODING, Mpe2TeamEnv
from res_core.app.envs.scripted import MPE2_MOVES, ScriptedOpponents, move_toward

TASKS = SUITES["mpe2"].tasks
MODULES = {"predator_prey": simple_tag_v3, "physical_deception": simple_adversary_v3, "world": simple_world_comm_v3,
           "covert_communication": simple_crypto_v3, "cooperative_navigation": simple_spread_v3}
TEAM = {
    "predator_prey": ("adversary_0", "adversary_1", "adversary_2"),
    "physical_deception": ("agent_0", "agent_1"),
    "world": ("leadadversary_0", "adversary_0", "adversary_1", "adversary_2"),
    "covert_communication": ("bob_0", "alice_0"),
    "cooperative_navigation": ("agent_0", "agent_1", "agent_2"),
}
# (n_agents, n_actions, obs_dim, state_dim) as measured from mpe2
DIMS = {"predator_prey": (3, 5, 16, 62), "physical_deception": (2, 5, 10, 28), "world": (4, 5, 34, 192),
        "covert_communication": (2, 4, 8, 20), "cooperative_navigation": (3, 5, 18, 54)}


def opponent_of(task: str, name: str = "scripted") -> str:
    return "none" if task == "cooperative_navigation" else name


def reference(task: str):
    return MODULES[task].parallel_env(max_cycles=25, continuous_actions=False)


def dist(a, b) -> float:
    return float(np.sqrt(np.sum(np.square(a - b))))


def collides(a, b) -> bool:
    return dist(a.state.p_pos, b.state.p_pos) < a.size + b.size


def documented_team_reward(task: str, world) -> float:
    """The team reward recomputed from the mpe2 world with the documented formulas."""
    agents = {a.name: a for a in world.agents}
    if task == "predator_prey":
        return 10.0 * sum(collides(agents["agent_0"], agents[f"adversary_{i}"]) for i in range(3))
    if task == "physical_deception":
        adv = agents["adversary_0"]
        goal = adv.goal_a.state.p_pos
        return -min(dist(agents[a].state.p_pos, goal) for a in ("agent_0", "agent_1")) + dist(adv.state.p_pos, goal)
    if task == "world":
        goods, advs = [agents["agent_0"], agents["agent_1"]], [a for a in world.agents if a.adversary]
        leader = agents["leadadversary_0"]
        hits = sum(collides(g, a) for g in goods for a in advs)
        return 5.0 * hits - 0.1 * min(dist(g.state.p_pos, leader.state.p_pos) for g in goods)
    if task == "covert_communication":
        goal = agents["bob_0"].goal_a.color
        return -float(np.sum(np.square(agents["bob_0"].state.c - goal))) + float(np.sum(np.square(agents["eve_0"].state.c - goal)))
    # cooperative_navigation: 3 x (the global coverage reward shared 0.5 / 0.5 with each agent's collisions)
    cover = -sum(min(dist(a.state.p_pos, lm.state.p_pos) for a in world.agents) for lm in world.landmarks)
    local = [-sum(1.0 for b in world.agents if b is not a and collides(a, b)) for a in world.agents]
    return sum(0.5 * cover + 0.5 * x for x in local)


def random_actions(env: Mpe2TeamEnv, rng: np.random.Generator) -> np.ndarray:
    avail = env.observe().avail  # (N, n, K)
    return np.array([[rng.choice(np.flatnonzero(m)) for m in team] for team in avail], dtype=np.int64)


# ----------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("task", TASKS)
def test_shapes_dtypes_and_info(task):
    env = Mpe2TeamEnv(task, 3, opponent=opponent_of(task))
    n, K, d, S = DIMS[task]
    assert env.info == EnvInfo(n, K, d, S, 25) and env.team == TEAM[task] and not env.can_continue
    env.reset(np.arange(3))
    ob = env.observe()
    assert ob.obs.shape == (3, n, d) and ob.obs.dtype == np.float32
    assert ob.state.shape == (3, S) and ob.state.dtype == np.float32
    assert ob.avail.shape == (3, n, K) and ob.avail.all()
    res = env.step(np.zeros((3, n), np.int64))
    assert res.reward.shape == (3,) and not res.terminated.any() and not res.truncated.any()
    env.close()


# ----------------------------------------------------------------------------- against raw mpe2
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("opponent,sticky", [("scripted", 0.0), ("random", 0.5)])
def test_every_copy_replays_in_raw_mpe2(task, opponent, sticky):
    """Each copy's executed raw actions, replayed in a fresh mpe2 env reset with its seed, give its
    observations, its state (every raw observation concatenated, = mpe2's state()) and the
    documented team reward."""
    N = 2
    env = Mpe2TeamEnv(task, N, opponent=opponent_of(task, opponent), sticky_prob=sticky)
    seeds = EpisodeSeeds(np.array([11, 12]), np.array([5, 6]), np.array([7, 8]))
    env.reset(seeds)
    refs = [reference(task) for _ in range(N)]
    ref_obs = [r.reset(seed=int(s))[0] for r, s in zip(refs, seeds.env)]
    rng = np.random.default_rng(0)
    for t in range(25):
        ob = env.observe()
        for e, ref in enumerate(refs):
            np.testing.assert_array_equal(ob.state[e], ref.state())
            for i, a in enumerate(TEAM[task]):
                np.testing.assert_array_equal(ob.obs[e, i], ref_obs[e][a])
        res = env.step(random_actions(env, rng))
        assert res.truncated.all() == (t == 24)
        for e, ref in enumerate(refs):
            ref_obs[e], ref_rew, _, _, _ = ref.step(env.last_step[e].raw_actions)
            assert math.isclose(res.reward[e], documented_team_reward(task, ref.unwrapped.world), abs_tol=1e-9)
            if task in ("predator_prey", "physical_deception", "covert_communication"):
                assert len({ref_rew[a] for a in TEAM[task]}) == 1  # every learner gets the team reward
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((N, DIMS[task][0]), np.int64))


def test_world_leader_only_moves():
    env = Mpe2TeamEnv("world", 1)
    env.reset([5])
    rng = np.random.default_rng(1)
    for _ in range(25):
        env.step(random_actions(env, rng))
        raw = env.last_step[0].raw_actions["leadadversary_0"]
        assert 0 <= raw < 5 and raw == env.last_step[0].executed_actions[0]  # say_0 x movement
    # the leader's broadcast (the last 4 entries of every adversary's observation) is symbol 0
    np.testing.assert_array_equal(env.observe().obs[0, :, -4:], np.tile([1.0, 0.0, 0.0, 0.0], (4, 1)))


# ----------------------------------------------------------------------------- the protocol
@pytest.mark.parametrize("task", TASKS)
def test_copies_are_independent_of_their_neighbours(task):
    """N copies in lockstep give what N envs of one give; the same seeds the same episodes; the
    opponents draw from the opponent seeds."""
    opp = opponent_of(task, "random")
    n = DIMS[task][0]
    seeds = EpisodeSeeds(np.array([3, 4, 5]), np.array([9, 10, 11]), np.array([1, 2, 3]))
    actions = np.random.default_rng(0).integers(DIMS[task][1], size=(25, 3, n))
    if task == "covert_communication":
        actions %= 4

    def run(env, s, acts):
        env.reset(s)
        states, rewards = [], []
        for t in range(25):
            rewards.append(env.step(acts[t]).reward)
            states.append(env.observe().state)
        return np.stack(states, 1), np.stack(rewards, 1)  # (N, 25, S), (N, 25)

    states, rewards = run(Mpe2TeamEnv(task, 3, opponent=opp, sticky_prob=0.3), seeds, actions)
    for e in range(3):
        one = EpisodeSeeds(seeds.env[e:e + 1], seeds.opponent[e:e + 1], seeds.sticky[e:e + 1])
        s1, r1 = run(Mpe2TeamEnv(task, 1, opponent=opp, sticky_prob=0.3), one, actions[:, e:e + 1])
        np.testing.assert_array_equal(states[e], s1[0])
        np.testing.assert_array_equal(rewards[e], r1[0])
    again, _ = run(Mpe2TeamEnv(task, 3, opponent=opp, sticky_prob=0.3), seeds, actions)
    np.testing.assert_array_equal(states, again)
    other_states, other_rewards = run(Mpe2TeamEnv(task, 3, opponent=opp, sticky_prob=0.3),
                                      EpisodeSeeds(seeds.env, seeds.opponent + 1, seeds.sticky), actions)
    if task != "cooperative_navigation":  # no opponents there; Eve's guesses show in the rewards only
        assert not (np.array_equal(states, other_states) and np.array_equal(rewards, other_rewards))


def test_actions_are_validated():
    env = Mpe2TeamEnv("covert_communication", 2)
    env.reset([0, 1])
    for bad, err in ((np.full((2, 2), 4), ValueError), (np.full((2, 2), -1), ValueError),
                     (np.zeros((2, 3), np.int64), ValueError), (np.zeros((2, 2), np.float32), TypeError)):
        with pytest.raises(err, match="actions"):
            env.step(bad)
    assert env.t == 0  # rejected steps did not advance the episode
    env.step(np.full((2, 2), 3))
    assert env.t == 1


def test_sticky_actions_repeat_the_previous_executed_action():
    n, K = 3, 5
    chosen = [np.array([[(t + i) % K for i in range(n)]] * 4, np.int64) for t in range(25)]
    env = Mpe2TeamEnv("predator_prey", 4, sticky_prob=0.5)
    stuck = total = 0
    env.reset(np.arange(4))
    prev = None
    for t, a in enumerate(chosen):
        env.step(a)
        ex = np.stack([r.executed_actions for r in env.last_step])
        np.testing.assert_array_equal(np.stack([r.chosen_actions for r in env.last_step]), a)
        if prev is None:
            np.testing.assert_array_equal(ex, a)  # the first step executes the choice
        else:
            assert np.all((ex == a) | (ex == prev))
            stuck += int(np.sum((ex == prev) & (a != prev)))
            total += int(np.sum(a != prev))
        prev = ex
    assert 0.35 < stuck / total < 0.65
    never = Mpe2TeamEnv("predator_prey", 1)
    never.reset([0])
    for a in chosen:
        never.step(a[:1])
        np.testing.assert_array_equal(never.last_step[0].executed_actions, a[0])


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match="valid tasks: predator_prey"):
        Mpe2TeamEnv("predator-prey", 1)
    with pytest.raises(ValueError, match="valid opponents: scripted, random"):
        Mpe2TeamEnv("world", 1, opponent="maddpg")
    with pytest.raises(ValueError, match="valid opponents: none"):
        Mpe2TeamEnv("cooperative_navigation", 1, opponent="scripted")
    for p in (-0.01, 1.0, float("nan")):
        with pytest.raises(ValueError, match="sticky_prob"):
            Mpe2TeamEnv("world", 1, sticky_prob=p)
    env = Mpe2TeamEnv("world", 2)
    with pytest.raises(ValueError, match="seeds"):
        env.reset([0])
    with pytest.raises(ValueError, match="seeds"):
        env.reset([0, -1])


# ----------------------------------------------------------------------------- the opponents, mpe2 encoding
def test_move_toward_in_mpe2_encoding():
    dirs = np.array([[0.0, 0.0], [-1.0, 0.2], [1.0, -0.2], [0.1, -1.0], [0.1, 1.0]])
    np.testing.assert_array_equal(move_toward(dirs, MPE2_MOVES), [0, 1, 2, 3, 4])


def test_move_directions_match_mpe2_physics():
    """Action a moves an agent along MPE2_MOVES[a] in mpe2's physics."""
    ref = reference("physical_deception")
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
            assert float(delta @ MPE2_MOVES[a]) > 0.0 and abs(float(delta @ MPE2_MOVES[a][::-1])) < 1e-12


def test_scripted_prey_flees_the_nearest_predator_in_mpe2_physics():
    ref = reference("predator_prey")
    ref.reset(seed=0)
    world = ref.unwrapped.world
    agents = {a.name: a for a in world.agents}
    for i, lm in enumerate(world.landmarks):  # obstacles out of the way
        lm.state.p_pos = np.array([5.0, 5.0 + i])
    preds = np.array([[0.25, 0.1], [-0.7, 0.6], [0.3, -0.8]])
    for i in range(3):
        agents[f"adversary_{i}"].state.p_pos = preds[i].copy()
    agents["agent_0"].state.p_pos = np.zeros(2)
    prey = ScriptedOpponents("predator_prey", 1, 5, MPE2_ENCODING)
    prey.reset(np.array([0]), 4)
    prey._coin[:] = 0.0  # always flee

    def nearest() -> float:
        return min(dist(agents["agent_0"].state.p_pos, p) for p in preds)

    d0, first = nearest(), None
    for t in range(4):
        act = int(prey.act(ref.unwrapped.observe("agent_0")[None, None].astype(np.float32), t)[0, 0])
        first = act if first is None else first
        ref.step({"adversary_0": 0, "adversary_1": 0, "adversary_2": 0, "agent_0": act})
    assert first == 1 and nearest() > d0 + 0.05  # the nearest predator is at +x: move -x (mpe2's 1)


def test_scripted_opponents_on_hand_built_mpe2_observations():
    adv = ScriptedOpponents("physical_deception", 1, 5, MPE2_ENCODING)
    lms = [0.5, 0.0, -0.5, 0.0]
    obs = np.array([[lms + [0.45, 0.1, -0.1, 0.9]], [lms + [0.1, 0.9, -0.55, -0.05]],
                    [[0.01, 0.0, -1.0, 0.0, 0.0, 0.1, 0.5, 0.9]]], np.float32)  # (3, 1, 8)
    adv.reset(np.arange(3), 1)
    np.testing.assert_array_equal(adv.act(obs, 0)[:, 0], [2, 1, 0])  # +x, -x, on the goal: no-op
    # world good agent: the nearest food is up; a predator at (0.2, 0): flee -x; hidden at (0, 0): ignored
    ev = ScriptedOpponents("world", 1, 5, MPE2_ENCODING)
    base = np.zeros(28, np.float32)
    base[6:10] = [0.0, 0.6, 0.0, -0.8]
    far = np.array([0.9, 0.9, -0.9, 0.9, 0.9, -0.9, -0.9, -0.9], np.float32)
    close, hidden = far.copy(), far.copy()
    close[4:6], hidden[4:6] = [0.2, 0.0], [0.0, 0.0]
    obs = np.stack([np.concatenate([base[:14], x, base[22:]]) for x in (far, close, hidden)])[:, None]  # (3, 1, 28)
    ev.reset(np.arange(3), 1)
    ev._coin[:] = 0.0  # always follow the script
    np.testing.assert_array_equal(ev.act(obs, 0)[:, 0], [4, 1, 4])
    with pytest.raises(ValueError, match="NaN"):
        ev.act(np.full((3, 1, 28), np.nan, np.float32), 0)


@pytest.mark.parametrize("task", ("predator_prey", "physical_deception", "world", "covert_communication"))
def test_random_opponents_use_every_action(task):
    env = Mpe2TeamEnv(task, 8, opponent="random")
    env.reset(np.arange(8))
    seen = {o: set() for o in env.opponents}
    for _ in range(25):
        env.step(np.zeros((8, env.info.n_agents), np.int64))
        for rec in env.last_step:
            for o in env.opponents:
                seen[o].add(rec.raw_actions[o])
    ref = reference(task)
    for o in env.opponents:
        assert seen[o] == set(range(int(ref.action_space(o).n)))


def heuristic(task: str, obs: np.ndarray) -> np.ndarray:
    """(N, n, d) -> (N, n): chasers, deceivers, encryptors (mpe2 layouts)."""
    out = []
    for team in obs:
        if task == "predator_prey":  # chase the prey, leading it
            out.append([move_toward(o[12:14] + 0.2 * o[14:16], MPE2_MOVES) for o in team])
        elif task == "physical_deception":  # the agent nearer the goal takes it, the other the decoy
            acts = []
            for o in team:
                goal, lms, other = o[0:2], o[2:6].reshape(2, 2), o[8:10]
                tgt = goal if np.linalg.norm(goal) <= np.linalg.norm(goal - other) else \
                    lms[int(np.argmax(np.linalg.norm(lms - goal, axis=1)))]
                acts.append(0 if np.linalg.norm(tgt) < 0.05 else move_toward(tgt, MPE2_MOVES))
            out.append(acts)
        else:  # covert communication: Alice sends goal XOR key, Bob decodes with the key
            bob, alice = team
            comm = bob[4:8]
            b = 0 if comm.max() == 0 else int(np.argmax(comm)) ^ int(np.argmax(bob[0:4]))
            out.append([b, int(np.argmax(alice[0:4])) ^ int(np.argmax(alice[4:8]))])
    return np.array(out, np.int64)


@pytest.mark.parametrize("task", ("predator_prey", "physical_deception", "covert_communication"))
def test_the_default_opponent_leaves_something_to_learn(task):
    env = Mpe2TeamEnv(task, 20)
    rng = np.random.default_rng(0)
    means = []
    for policy in ("random", "heuristic"):
        env.reset(500 + np.arange(20))
        total = np.zeros(20)
        for _ in range(25):
            a = random_actions(env, rng) if policy == "random" else heuristic(task, env.observe().obs)
            total += env.step(a).reward
        means.append(float(total.mean()))
    assert means[1] > means[0] + 3.0, means
