"""The generic PettingZoo suite: mpe2's simple_spread through it steps exactly like the dedicated
mpe2 adapter; pursuit and the toy envs of _toy_parallel_env exercise masks, agents that leave,
terminal and cut episodes, the state fallback and the team reward; envs it cannot serve get exit 2
and one line."""
from __future__ import annotations

import json

import numpy as np
import pytest

from res_core.app.cli import res_train_main
from res_core.app.envs.base import EpisodeSeeds
from res_core.app.envs.mpe2 import Mpe2TeamEnv
from res_core.app.envs.pettingzoo import PettingZooTeamEnv, UnservableEnvError

TOY = "_toy_parallel_env"


def seeds(n: int, base: int = 0) -> EpisodeSeeds:
    return EpisodeSeeds(base + np.arange(n), base + 100 + np.arange(n), base + 200 + np.arange(n))


def step_right(env) -> np.ndarray:
    """Action 1 (one cell on) for every agent still in its episode, 0 for those that left."""
    return np.where(env.observe().avail[..., 1], 1, 0)


@pytest.mark.parametrize("sticky", [0.0, 0.4])
def test_simple_spread_through_the_generic_path_matches_the_dedicated_adapter(sticky):
    generic = PettingZooTeamEnv("mpe2.simple_spread_v3", 3, team_reward="sum", sticky_prob=sticky)
    dedicated = Mpe2TeamEnv("cooperative_navigation", 3, opponent="none", sticky_prob=sticky)
    assert generic.info == dedicated.info  # n 3, K 5, obs 18, state 54, limit 25 (max_cycles)
    rng = np.random.default_rng(0)
    for episode in range(2):
        s = seeds(3, 10 * episode)
        generic.reset(s)
        dedicated.reset(s)
        for t in range(25):
            a, b = generic.observe(), dedicated.observe()
            for field in ("obs", "state", "avail"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{field} at step {t}")
            actions = rng.integers(5, size=(3, 3))
            ra, rb = generic.step(actions), dedicated.step(actions)
            for field in ("reward", "terminated", "truncated"):
                np.testing.assert_array_equal(getattr(ra, field), getattr(rb, field), err_msg=f"{field} at step {t}")
        assert ra.truncated.all() and not ra.terminated.any()
    generic.close()


def test_pursuit_shapes_limit_and_state():
    env = PettingZooTeamEnv("pettingzoo.sisl.pursuit_v6", 2, env_kwargs={"max_cycles": 6})
    assert (env.info.n_agents, env.info.n_actions, env.info.obs_dim, env.info.state_dim, env.info.episode_limit) == \
        (8, 5, 7 * 7 * 3, 16 * 16 * 3, 6)
    env.reset(seeds(2))
    ob = env.observe()
    assert ob.obs.shape == (2, 8, 147) and ob.state.shape == (2, 768) and ob.avail.all()
    for t in range(6):
        res = env.step(np.ones((2, 8), np.int64))
        assert res.truncated.all() == (t == 5) and not res.terminated.any()
    assert PettingZooTeamEnv("pettingzoo.sisl.pursuit_v6", 1).info.episode_limit == 500  # its max_cycles default
    assert PettingZooTeamEnv("pettingzoo.sisl.pursuit_v6", 1, episode_limit=30).info.episode_limit == 30


def test_agents_that_leave_masks_and_the_end_of_an_episode():
    env = PettingZooTeamEnv(f"{TOY}:parallel_env", 2, env_kwargs={"max_cycles": 8})
    env.reset(seeds(2))
    assert env.info.state_dim == 4  # the env's own state()
    for t in range(8):
        ob = env.observe()
        cells = ob.obs[:, :, 0]  # (N, n)
        for e in range(2):
            for i in range(3):
                if i == 2 and t >= 3:  # agent_2 left after its 3rd step: zeros, only action 0
                    assert ob.obs[e, i].tolist() == [0.0, 0.0] and ob.avail[e, i].tolist() == [True, False, False]
                else:  # the mask of its Dict observation: jumps only from even cells
                    assert ob.avail[e, i].tolist() == [True, True, cells[e, i] % 2 == 0]
        actions = np.where(ob.avail[..., 2], 2, np.where(ob.avail[..., 1], 1, 0))  # jump where allowed
        res = env.step(actions)
        for e, copy in enumerate(env._envs):
            assert ("agent_2" in copy.sent[-1]) == (t < 3)  # a departed agent's actions are never sent
        np.testing.assert_allclose(res.reward, [sum(c.cells[a] for a in c.sent[-1]) / 10.0 for c in env._envs])
        assert res.truncated.all() == (t == 7) and not res.terminated.any()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 3), np.int64))


def test_terminal_episodes_our_limit_mean_reward_and_info_masks():
    term = PettingZooTeamEnv(f"{TOY}:parallel_env", 1, env_kwargs={"terminate_all": True, "max_cycles": 8})
    term.reset(seeds(1))
    for t in range(5):
        res = term.step(step_right(term))
    assert res.terminated.all() and not res.truncated.any()  # every agent terminated at its 5th step
    cut = PettingZooTeamEnv(f"{TOY}:parallel_env", 1, env_kwargs={"max_cycles": 8}, episode_limit=4, team_reward="mean")
    cut.reset(seeds(1))
    for t in range(4):
        res = cut.step(step_right(cut))
        copy = cut._envs[0]
        assert res.reward[0] == pytest.approx(np.mean([copy.cells[a] / 10.0 for a in copy.sent[-1]]))
    assert res.truncated.all() and not res.terminated.any()  # our limit: a cut, bootstrapped
    info = PettingZooTeamEnv(f"{TOY}:info_mask_env", 1)
    info.reset(seeds(1))
    ob = info.observe()
    assert info.info.state_dim == 3 * 2  # no state(): the observations concatenated
    np.testing.assert_array_equal(ob.state[0], ob.obs[0].reshape(-1))
    np.testing.assert_array_equal(ob.avail[0, :, 2], ob.obs[0, :, 0] % 2 == 0)  # masks from the info dict
    if ob.avail[0, :, 2].all():  # every cell even: one step of +1 makes them odd
        info.step(np.ones((1, 3), np.int64))
        ob = info.observe()
    a = np.ones((1, 3), np.int64)
    a[0, int(np.flatnonzero(~ob.avail[0, :, 2])[0])] = 2  # a jump from an odd cell
    with pytest.raises(ValueError, match="chose unavailable action 2"):
        info.step(a)


@pytest.mark.parametrize("env, message", [
    ("mpe2.simple_spread_v3", "agent agent_0's action space Box"),  # with continuous_actions below
    (f"{TOY}:continuous_env", "agent agent_0's action space Box(-1.0, 1.0, (2,), float32) is not Discrete"),
    (f"{TOY}:multidiscrete_env", "agent agent_0's action space MultiDiscrete([3 3]) is not Discrete"),
    ("mpe2.simple_world_comm_v3", "agent adversary_0's action space Discrete(5) differs from leadadversary_0's Discrete(20)"),
    (f"{TOY}:mixed_k_env", "agent agent_1's action space Discrete(5) differs from agent_0's Discrete(3)"),
    (f"{TOY}:no_box_env", "agent agent_0's observation space Dict("),
    ("pettingzoo.sisl.pursuit_v6:nope", "module pettingzoo.sisl.pursuit_v6 has no factory 'nope'"),
    ("no_such_module_anywhere", "cannot import no_such_module_anywhere"),
])
def test_an_env_that_cannot_be_served_gets_exit_2_and_one_line(env, message, tmp_path, capsys):
    kwargs = json.dumps({"continuous_actions": True}) if env == "mpe2.simple_spread_v3" else "{}"
    out = tmp_path / "run"
    rc = res_train_main(["--env-suite", "pettingzoo", "--env", env, "--env-kwargs", kwargs, "--t-max", "10",
                         "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith(f"res-train: env {env}: ") and message in err[-1], err
    assert not out.exists()  # refused before anything was written
    with pytest.raises(UnservableEnvError):
        PettingZooTeamEnv(env, 1, env_kwargs=json.loads(kwargs))


def test_bad_env_kwargs_and_suite_options_are_config_errors(tmp_path, capsys):
    base = ["--env-suite", "pettingzoo", "--env", "pettingzoo.sisl.pursuit_v6", "--no-progress", "--out", str(tmp_path / "r")]
    assert res_train_main(base + ["--env-kwargs", "[1, 2]"]) == 2
    assert "env_kwargs must be a JSON object" in capsys.readouterr().err
    assert res_train_main(base + ["--env-kwargs", "{max_cycles: 3}"]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert res_train_main(base + ["--team-reward", "max"]) == 2
    assert "unknown team_reward 'max'; valid: sum, mean" in capsys.readouterr().err
    assert res_train_main(base + ["--env-kwargs", '{"no_such_option": 1}']) == 2
    assert "res-train: env pettingzoo.sisl.pursuit_v6: TypeError from its factory" in capsys.readouterr().err
    assert res_train_main(["--env", "predator_prey", "--episode-limit", "10", "--out", str(tmp_path / "p")]) == 2
    assert "episode_limit applies to the pettingzoo suite only" in capsys.readouterr().err


@pytest.mark.parametrize("env, kwargs", [("mpe2.simple_spread_v3", {}), ("pettingzoo.sisl.pursuit_v6", {"max_cycles": 10}),
                                         (f"{TOY}:parallel_env", {"terminate_all": True})])
def test_res_train_trains_through_the_generic_suite(env, kwargs, tmp_path):
    out = tmp_path / "run"
    assert res_train_main(["--env-suite", "pettingzoo", "--env", env, "--env-kwargs", json.dumps(kwargs),
                           "--algo", "res_qmix", "--t-max", "60", "--batch-size", "2", "--buffer-size", "8",
                           "--test-interval", "30", "--log-interval", "30", "--test-nepisode", "2", "--save-interval", "2",
                           "--rnn-hidden-dim", "8", "--mixing-embed-dim", "4", "--hypernet-embed", "8", "--no-progress",
                           "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    last = rows[-1]
    assert last["t_env"] >= 60 and last["n_updates"] > 0 and np.isfinite(last["loss"])
    assert last["true_value"] is None  # these episodes do not run past their limit
    conf = json.loads((out / "config.json").read_text())
    assert conf["env_suite"] == "pettingzoo" and conf["opponent"] == "none" and conf["true_value_horizon"] == 0
