#!/usr/bin/env python
"""Record JaxMARL's SMAX episodes and jax.random's draws as the reference the native SMAX is
tested against (tests/test_smax_replay.py, tests/test_jax_random.py replay them without jax).

    make record-smax                      # what the tests read, into tests/data/smax/
    python tools/record_smax.py --out DIR [--maps 3m 8m] [--random-only]

Needs the ``smax-record`` extra (jaxmarl 0.2.0 and the jax it was recorded with), which
``make train`` and ``make test`` do not install. An episode is exactly the loop of
``res_core.app.envs.smax.replay``'s docstring::

    env = jaxmarl.make("HeuristicEnemySMAX", scenario=map_name_to_scenario(map_name))
    key = jax.random.PRNGKey(seed); key, k = jax.random.split(key); obs, state = env.reset(k)
    for a in actions:                     # until done["__all__"]
        key, k = jax.random.split(key)
        obs, state, rew, done, info = env.step_env(k, state, {agent: a[i] ...})

The allies' actions come from a policy seeded by the episode seed: ``random`` (uniform over
the available actions), ``attack`` (focus fire: every ally that can attacks the enemy most of
them can reach, the others walk east), ``hold`` (the same focus fire, waiting for the enemies
instead of walking east), ``west`` (walk into the west wall) or ``evade`` (walk
north to y = 27, out of the enemies' sight, and wait there for the time limit).
Each file ``MAP-POLICY-SEED.npz`` holds what the replay contract compares (obs, avail,
world_state, unit_positions, unit_health, unit_alive, unit_weapon_cooldowns, reward, done,
won) with the actions, seed, map, policy and how the episode ended.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

MAPS = ("3m", "2s3z", "3s5z", "8m", "25m", "5m_vs_6m", "10m_vs_11m", "27m_vs_30m", "3s5z_vs_3s6z",
        "3s_vs_5z", "6h_vs_8z")
POLICIES = ("random", "attack", "west", "evade", "hold")
MOVE_ACTIONS = 5
EAST, WEST, NORTH, STOP = 1, 3, 0, 4


def choose(policy: str, obs: np.ndarray, avail: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The allies' actions (n,) from their observations (n, d) and avail (n, K) under ``policy``."""
    if policy in ("attack", "hold"):
        reach = avail[:, MOVE_ACTIONS:].sum(axis=0)  # (n_enemies,) allies in range of each
        focus = MOVE_ACTIONS + int(np.argmax(reach))
    out = []
    for row, o in zip(avail, obs):
        ok = np.flatnonzero(row)
        if policy == "random":
            out.append(int(rng.choice(ok)))
        elif policy in ("attack", "hold"):
            attacks = ok[ok >= MOVE_ACTIONS]
            idle = EAST if policy == "attack" and row[EAST] else STOP
            out.append(focus if row[focus] else int(attacks[0]) if attacks.size else idle)
        elif policy == "west":
            out.append(WEST if row[WEST] else STOP)
        else:  # evade: own y is the third own feature, scaled by the map height 32
            out.append(NORTH if row[NORTH] and o[-8] * 32 < 27 else STOP)
    return np.array(out, np.int64)


def record_episode(jax, env, map_name: str, policy: str, seed: int) -> dict:
    """One episode of ``env`` from ``seed`` under ``policy``, as numpy arrays."""
    jnp = jax.numpy
    rng = np.random.default_rng([seed, POLICIES.index(policy)])
    key = jax.random.PRNGKey(seed)
    key, k = jax.random.split(key)
    obs, state = env.reset(k)
    rows = {name: [] for name in ("obs", "avail", "world_state", "unit_positions", "unit_health",
                                  "unit_alive", "unit_weapon_cooldowns")}
    rewards, dones, actions = [], [], []

    def snapshot(obs, state):
        avail = env.get_avail_actions(state)
        rows["obs"].append(np.stack([np.asarray(obs[a]) for a in env.agents]))
        rows["avail"].append(np.stack([np.asarray(avail[a]) for a in env.agents]).astype(bool))
        rows["world_state"].append(np.asarray(obs["world_state"]))
        s = state.state
        rows["unit_positions"].append(np.asarray(s.unit_positions))
        rows["unit_health"].append(np.asarray(s.unit_health))
        rows["unit_alive"].append(np.asarray(s.unit_alive))
        rows["unit_weapon_cooldowns"].append(np.asarray(s.unit_weapon_cooldowns))
        return rows["avail"][-1]

    avail = snapshot(obs, state)
    while True:
        a = choose(policy, rows["obs"][-1], avail, rng)
        key, k = jax.random.split(key)
        obs, state, rew, done, _ = env.step_env(k, state, {agent: jnp.int32(a[i]) for i, agent in enumerate(env.agents)})
        actions.append(a)
        rewards.append([float(rew[agent]) for agent in env.agents])
        dones.append(bool(done["__all__"]))
        avail = snapshot(obs, state)
        if dones[-1]:
            break
    out = {name: np.stack(v) for name, v in rows.items()}
    for name in ("obs", "world_state", "unit_positions", "unit_health", "unit_weapon_cooldowns"):
        out[name] = out[name].astype(np.float32)
    alive = out["unit_alive"][-1]
    n = env.num_allies
    won = bool(not alive[n:].any() and alive[:n].any())
    out.update(reward=np.array(rewards, np.float32), done=np.array(dones), won=np.bool_(won),
               actions=np.stack(actions), seed=np.int64(seed), map=np.str_(map_name), policy=np.str_(policy),
               ending=np.str_(ending_of(out, n)))
    return out


def ending_of(ep: dict, n_allies: int) -> str:
    """How an episode ended: won, lost, draw or time_limit, with "+wall" if a unit died on a wall."""
    alive, pos = ep["unit_alive"], ep["unit_positions"]
    died = alive[:-1] & ~alive[1:]  # (T, U)
    at_wall = np.any((pos[1:] <= 0.0) | (pos[1:] >= 32.0), axis=-1)
    wall = bool(np.any(died & at_wall))
    last = alive[-1]
    kind = ("draw" if not last.any() else "won" if not last[n_allies:].any() else
            "lost" if not last[:n_allies].any() else "time_limit")
    return kind + ("+wall" if wall else "")


def record_random_vectors(jax) -> dict:
    """jax.random's keys, splits, bits, uniforms, choices and categoricals on fixed seeds."""
    jnp = jax.numpy
    seeds = np.array([0, 1, 4711, 2**31 - 1, 2**31, 2**32 - 1], np.int64)
    keys = np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in seeds])  # (6, 2)
    out = {"seeds": seeds, "keys": keys.astype(np.uint32),
           "split5": np.stack([np.asarray(jax.random.split(k, 5)) for k in keys]),
           "bits7": np.stack([np.asarray(jax.random.bits(k, (7,))) for k in keys]),
           "uniform_noise": np.stack([np.asarray(jax.random.uniform(k, (3, 2), minval=-2, maxval=2)) for k in keys])}
    many = np.asarray(jax.random.split(jax.random.PRNGKey(5), 256))  # (256, 2)
    out["many_keys"] = many
    # the cooldown jitter of SMAX's world step: a scalar U(-dt, 2 dt) per key
    dt = 1.0 / 16
    out["uniform_cooldown"] = np.asarray(jax.vmap(lambda k: jax.random.uniform(k, minval=-dt, maxval=2 * dt))(many))
    weights = [np.array(w, np.float32) for w in ([1, 1, 1], [0, 1, 0, 1, 1], [1, 0, 0], [0] * 26 + [1],
                                                 [1] * 27, [0, 1] * 15)]
    out["choice_p"] = np.array(json.dumps([w.tolist() for w in weights]))
    for i, w in enumerate(weights):
        p = jnp.asarray(w / w.sum())
        out[f"choice_{i}"] = np.asarray(jax.vmap(lambda k: jax.random.choice(k, len(w), p=p))(many))
    logits = np.array([0.0, 1.0, -0.5, 2.0, 0.3], np.float32)
    out["categorical_logits"] = logits
    out["categorical"] = np.asarray(jax.vmap(lambda k: jax.random.categorical(k, jnp.asarray(logits)))(many))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("tests/data/smax"))
    ap.add_argument("--maps", nargs="+", default=list(MAPS))
    ap.add_argument("--plan", type=Path, help="JSON list of [map, policy, seed] (default: the committed plan)")
    args = ap.parse_args(argv)
    import jax
    import jaxmarl
    from jaxmarl.environments.smax import map_name_to_scenario

    args.out.mkdir(parents=True, exist_ok=True)
    versions = {"jax": jax.__version__, "jaxmarl": jaxmarl.__version__ if hasattr(jaxmarl, "__version__") else "?",
                "jax_threefry_partitionable": bool(jax.config.jax_threefry_partitionable)}
    np.savez_compressed(args.out / "jax_random.npz", versions=np.array(json.dumps(versions)), **record_random_vectors(jax))
    plan = json.loads(args.plan.read_text()) if args.plan else default_plan(args.maps)
    envs = {}
    for map_name, policy, seed in plan:
        if map_name not in envs:
            envs[map_name] = jaxmarl.make("HeuristicEnemySMAX", scenario=map_name_to_scenario(map_name))
        ep = record_episode(jax, envs[map_name], map_name, policy, seed)
        np.savez_compressed(args.out / f"{map_name}-{policy}-{seed}.npz", versions=np.array(json.dumps(versions)), **ep)
        print(f"{map_name:>14} {policy:>7} seed {seed:>5}: {len(ep['done']):>3} steps, {ep['ending']}", flush=True)
    return 0


#: The seed of each map's ``attack`` episode: one the allies win where the first six seeds have
#: one (3m, 2s3z, 3s5z, 8m); the others lose to the heuristic.
ATTACK_SEEDS = {"3m": 2, "2s3z": 2, "3s5z": 0, "8m": 0}
#: The other ends: walking into the west wall (units killed by it), evading to the time limit
#: (101 steps), a second random episode, and focus fire that runs out of time on 2s3z. Then three
#: random battles with many collisions, where a float32 operation order that differs from XLA's
#: in one squared distance drifted furthest past 1e-4 (of 66 checked: 1.96, 0.010, 0.0011).
EXTRA_EPISODES = [["3m", "west", 2], ["3m", "evade", 4], ["3m", "random", 4711], ["2s3z", "attack", 8],
                  ["3s5z", "random", 7], ["6h_vs_8z", "random", 1], ["10m_vs_11m", "random", 7]]


def default_plan(maps) -> list:
    """Every map under the random and attacking policies, and the episodes that end otherwise."""
    plan = [[m, p, s] for m in maps for p, s in (("random", 0), ("attack", ATTACK_SEEDS.get(m, 0)))]
    return plan + [e for e in EXTRA_EPISODES if e[0] in maps]


if __name__ == "__main__":
    sys.exit(main())
