"""SmaxVecEnv, the smax suite's team env: the protocol, lockstep battles equal to the replay of
each (itself jaxmarl's episode, tests/test_smax_replay.py), terminal vs truncated ends, the reward
scale and bad input."""
from pathlib import Path

import numpy as np
import pytest

from res_core import _core
from res_core.app.envs import EnvOptions, TeamVecEnv, make_team_env
from res_core.app.envs.base import EpisodeSeeds
from res_core.app.envs.smax import SmaxVecEnv, replay

DATA = Path(__file__).parent / "data" / "smax"


def random_available(avail: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, n) uniform available actions from avail (N, n, K)."""
    u = rng.random(avail.shape) * avail  # (N, n, K)
    return u.argmax(axis=-1).astype(np.int64)


def test_protocol_and_sizes():
    env = make_team_env(EnvOptions("smax", "3m", "heuristic"), 2)
    assert isinstance(env, TeamVecEnv) and not env.can_continue
    i = env.info
    assert (i.n_agents, i.n_actions, i.obs_dim, i.state_dim, i.episode_limit) == (3, 8, 75, 72, 101)
    env.reset(np.array([4, 5]))
    ob = env.observe()
    assert ob.obs.shape == (2, 3, 75) and ob.state.shape == (2, 72) and ob.avail.shape == (2, 3, 8)
    assert ob.obs.dtype == np.float32 and ob.avail.dtype == np.bool_


# jaxmarl 0.2.0's smax_env.py, transcribed: unit_type_weapon_cooldowns (marine, marauder, stalker,
# zealot, zergling, hydralisk) and the map's side.
JAXMARL_WEAPON_COOLDOWNS = (0.61, 1.07, 1.87, 0.86, 0.5, 0.59)
JAXMARL_MAP_SIDE = 32.0


def smac_state_by_hand(world_state: np.ndarray, unit_types) -> np.ndarray:
    """smac_scaled_state, one value at a time: per unit [health, x, y, cooldown, one-hot 6], then
    the teams, then the type indices."""
    u = len(unit_types)
    out = np.zeros(world_state.shape, np.float64)
    for i in range(u):
        f = world_state[10 * i: 10 * (i + 1)].astype(np.float64)
        out[10 * i] = f[0]
        out[10 * i + 1] = f[1] / JAXMARL_MAP_SIDE
        out[10 * i + 2] = f[2] / JAXMARL_MAP_SIDE
        out[10 * i + 3] = min(max(f[3] / JAXMARL_WEAPON_COOLDOWNS[unit_types[i]], 0.0), 1.0)
        out[10 * i + 4: 10 * i + 10] = f[4:]
        out[10 * u + i] = world_state[10 * u + i]
        out[11 * u + i] = world_state[11 * u + i] / 5.0
    return out


@pytest.mark.parametrize("state", ["world_state", "smac"])
@pytest.mark.parametrize("map_name", ["3m", "2s3z", "5m_vs_6m"])
def test_lockstep_battles_are_their_replays(map_name, state):
    """N = 12 battles (enough to be shared with the thread pool) step for step against the replay
    of each one's seed and actions; the state jaxmarl's world state, or that scaled by hand."""
    n = 12
    env = SmaxVecEnv(map_name, n, state=state)
    types = _core.SmaxBatch(map_name, 1).unit_types
    seeds = EpisodeSeeds.from_env_seeds(np.arange(100, 100 + n))
    env.reset(seeds)
    rng = np.random.default_rng(0)
    obs, states, avails, rewards, ends = [env.observe()], [], [], [], []
    taken = []
    running = np.ones(n, bool)
    for _ in range(env.info.episode_limit):
        a = random_available(obs[-1].avail, rng)
        res = env.step(a)
        taken.append(a)
        rewards.append(res.reward)
        ends.append(res.terminated | res.truncated)
        assert not np.any((res.terminated | res.truncated) & ~running), "an episode ends once"
        running &= ~(res.terminated | res.truncated)
        obs.append(env.observe())
        if not running.any():
            break
    for e in range(n):
        ref = replay(map_name, int(seeds.env[e]), np.stack(taken)[:, e])
        t_end = len(ref["done"])
        assert np.flatnonzero(np.array(ends)[:, e]).tolist() == [t_end - 1]
        for t in range(t_end + 1):
            np.testing.assert_array_equal(obs[t].obs[e], ref["obs"][t])
            if state == "world_state":
                np.testing.assert_array_equal(obs[t].state[e], ref["world_state"][t])
            else:
                np.testing.assert_allclose(obs[t].state[e], smac_state_by_hand(ref["world_state"][t], types),
                                           rtol=1e-6, atol=1e-7)
                assert obs[t].state[e].min() >= 0.0 and obs[t].state[e].max() <= 1.0
            np.testing.assert_array_equal(obs[t].avail[e], ref["avail"][t])
        np.testing.assert_array_equal(np.array(rewards)[:t_end, e], ref["reward"][:, 0].astype(np.float64))
        assert np.all(np.array(rewards)[t_end:, e] == 0.0), "no reward after the end"
        # after its end the env keeps its last observation
        np.testing.assert_array_equal(obs[-1].obs[e], ref["obs"][-1])


def run_recorded(name: str, reward_scale: float = 1.0):
    ref = np.load(DATA / name)
    env = SmaxVecEnv(str(ref["map"]), 1, reward_scale=reward_scale)
    env.reset(EpisodeSeeds(np.array([int(ref["seed"])]), np.array([0]), np.array([0])))
    results = [env.step(a[None]) for a in ref["actions"]]
    return ref, env, results


def test_a_won_battle_is_terminal_and_won():
    ref, env, res = run_recorded("3m-attack-2.npz", reward_scale=10.0)
    assert str(ref["ending"]) == "won"
    assert res[-1].terminated[0] and not res[-1].truncated[0]
    assert not any(r.terminated[0] or r.truncated[0] for r in res[:-1])
    assert env.battle_won[0]
    np.testing.assert_allclose([r.reward[0] for r in res], 10.0 * ref["reward"][:, 0], rtol=1e-6)


def test_the_time_limit_is_truncation():
    ref, env, res = run_recorded("3m-evade-4.npz")
    assert str(ref["ending"]) == "time_limit" and len(res) == 101 == env.info.episode_limit
    assert res[-1].truncated[0] and not res[-1].terminated[0]
    assert not env.battle_won[0]


def test_a_lost_battle_is_terminal():
    ref, env, res = run_recorded("3m-west-2.npz")
    assert str(ref["ending"]).startswith("lost")
    assert res[-1].terminated[0] and not res[-1].truncated[0] and not env.battle_won[0]


def test_bad_input_is_a_value_error_before_any_change():
    with pytest.raises(ValueError, match="map_name: unknown SMAX map 'MMM2'; valid maps: 3m, 2s3z"):
        SmaxVecEnv("MMM2", 1)
    with pytest.raises(ValueError, match="reward_scale"):
        SmaxVecEnv("3m", 1, reward_scale=0.0)
    with pytest.raises(ValueError, match="n_envs"):
        SmaxVecEnv("3m", 0)
    env = SmaxVecEnv("3m", 2)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros((2, 3), np.int64))
    env.reset(np.array([1, 2]))
    before = env.observe()
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 3\), got \(2, 4\)"):
        env.step(np.zeros((2, 4), np.int64))
    with pytest.raises(ValueError, match="actions: action 5 of agent 1 in env 1 is not available"):
        env.step(np.array([[4, 4, 4], [4, 5, 4]]))
    after = env.observe()
    np.testing.assert_array_equal(before.obs, after.obs)
    np.testing.assert_array_equal(before.state, after.state)


def test_a_masked_reset_restarts_only_those_battles():
    """SmaxBatch.reset(seeds, mask) (the auto-reset of bench/env_speed.py --suite smax): N = 12 battles (shared
    with the thread pool) play 6 random steps, those of the mask restart from new seeds, then all
    play on. Each restarted battle from there is the replay of its new seed and the actions after the
    reset; every other battle is the replay of its first seed and all its actions."""
    map_name, n, t_reset = "2s3z", 12, 6
    batch = _core.SmaxBatch(map_name, n)
    first, second = np.arange(200, 200 + n), np.arange(300, 300 + n)
    mask = np.zeros(n, np.bool_)
    mask[[0, 5, 6, 11]] = True
    batch.reset(first)
    rng = np.random.default_rng(1)
    taken, obs = [], [batch.observe()[0]]
    for t in range(40):
        if t == t_reset:
            batch.reset(second, mask)
            obs[-1] = batch.observe()[0]
        a = random_available(batch.observe()[2], rng)
        batch.step(a)
        taken.append(a)
        obs.append(batch.observe()[0])
    taken, obs = np.stack(taken), np.stack(obs)  # (T, N, n), (T + 1, N, n, d)
    for e in range(n):
        start, seed = (t_reset, second[e]) if mask[e] else (0, first[e])
        ref = replay(map_name, int(seed), taken[start:, e])
        steps = len(ref["done"])
        np.testing.assert_allclose(obs[start:start + steps + 1, e], ref["obs"], atol=1e-4, err_msg=f"env {e}")
    with pytest.raises(ValueError, match=r"mask: expected shape \[12\], got \[11\]"):
        batch.reset(second, mask[:11])
    with pytest.raises(TypeError, match="mask: expected dtype bool"):
        batch.reset(second, mask.astype(np.int64))
    before = batch.observe()[0]
    with pytest.raises(ValueError, match="seeds: expected seeds in"):
        batch.reset(np.where(mask, second, -1), mask)  # an unused seed out of range too
    np.testing.assert_array_equal(batch.observe()[0], before)


TINY = ["--env-suite", "smax", "--algo", "res_qmix", "--t-max", "400", "--batch-size", "2", "--buffer-size", "8",
        "--batch-size-run", "4", "--test-nepisode", "4", "--test-interval", "150", "--log-interval", "150",
        "--no-progress", "--rnn-hidden-dim", "8", "--mixing-embed-dim", "4", "--hypernet-embed", "8"]


def test_res_train_on_3m_writes_the_win_rate(tmp_path):
    from res_core.app.cli import res_train_main
    from res_core.app.rundir import read_metrics

    out = tmp_path / "run"
    assert res_train_main([*TINY, "--env", "3m", "--reward-scale", "10", "--tensorboard", "--out", str(out)]) == 0
    rows = read_metrics(out)
    won = [r["test_battle_won_mean"] for r in rows if r.get("test_t_env") is not None]
    assert won and all(0.0 <= w <= 1.0 for w in won)
    # 4 test episodes: the rate is a multiple of 1/4
    assert all(abs(4 * w - round(4 * w)) < 1e-12 for w in won)
    assert (out / "plots" / "win_rate.png").exists()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert "test/test_battle_won_mean" in acc.Tags()["scalars"]


@pytest.mark.parametrize("args, message", [
    (["--env", "MMM2"], "unknown env 'MMM2' for env_suite 'smax'; valid envs: 3m"),
    (["--env", "3m", "--reward-scale", "0"], "reward_scale must be > 0"),
    (["--env", "3m", "--sticky-prob", "0.1"], "sticky_prob: the smax suite has no sticky actions"),
])
def test_res_train_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, message):
    from res_core.app.cli import res_train_main

    out = tmp_path / "run"
    assert res_train_main([*TINY, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("map_name, res_lambda", [("3m", 1e-2), ("2s3z", 5e-2), ("3s5z", 5e-2), ("27m_vs_30m", 5e-2)])
@pytest.mark.parametrize("algo", ["res_qmix", "qmix", "res_vdn"])
def test_the_smac_settings_of_appendix_e1_are_the_defaults(map_name, res_lambda, algo):
    # Appendix E.1: "For RES-QMIX in SMAC, the regularization coefficient lambda is 1e-2 for 3m and the
    # super hard map MMM2 while being 5e-2 for the remaining maps. The hyperparameter beta for the
    # softmax operator is fixed to be 5.0 for all maps." The target update interval stays PyMARL's
    # 200 episodes on SMAC (the 800 of QMIX was tuned for the particle tasks only).
    from res_core.app.config import TrainConfig, resolve

    cfg = resolve(TrainConfig(env_suite="smax", env=map_name, algo=algo))
    assert cfg.res_beta == 5.0
    assert cfg.res_lambda == (0.0 if algo == "qmix" else res_lambda)
    assert cfg.target_update_interval == 200
    assert (cfg.epsilon_anneal_time, cfg.batch_size, cfg.buffer_size, cfg.lr, cfg.gamma) == (50_000, 32, 5000, 5e-4, 0.99)
    # the particle tasks keep theirs
    paper = resolve(TrainConfig(env="predator_prey", algo=algo))
    assert (paper.res_beta, paper.target_update_interval) == (0.05, 200 if algo == "res_vdn" else 800)


def test_the_smax_state_setting_is_checked_and_old_runs_keep_jaxmarls_state():
    from res_core.app.config import ConfigError, TrainConfig, resolve, upgrade_saved_config

    assert resolve(TrainConfig(env_suite="smax", env="3m")).smax_state == "smac"
    with pytest.raises(ConfigError, match="unknown smax_state 'raw'; valid: smac, world_state"):
        resolve(TrainConfig(env_suite="smax", env="3m", smax_state="raw"))
    with pytest.raises(ConfigError, match="smax_state applies to the smax suite only"):
        resolve(TrainConfig(env="predator_prey", smax_state="world_state"))
    with pytest.raises(ValueError, match="state: expected one of smac, world_state, got 'x'"):
        SmaxVecEnv("3m", 1, state="x")
    # a smax run written before the setting trained on jaxmarl's state as it is
    assert upgrade_saved_config({"env_suite": "smax", "env": "3m"})["smax_state"] == "world_state"
    assert upgrade_saved_config({"env_suite": "paper", "env": "world"})["smax_state"] == "smac"
