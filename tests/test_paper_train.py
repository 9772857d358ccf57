"""The paper suite's batched runner: N episodes in lockstep equal N runs of one (greedy, epsilon-greedy,
sticky), the update ratios of runner episode / parallel, true_value on a hand-computed constant-reward
task, smoke runs of res-train on every paper task, and resume == uninterrupted."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from res_core.app import Learner, TrainConfig, resolve
from res_core.app.collect import collect
from res_core.app.config import ConfigError, from_dict, true_value_horizon_for, upgrade_saved_config
from res_core.app.controller import Controller
from res_core.app.envs.base import EnvInfo, EpisodeSeeds, Observation, StepResult, as_episode_seeds
from res_core.app.envs.paper import PaperVecEnv, make_paper_opponent, world_actions
from res_core.app.envs.paper.team_env import PaperTeamEnv
from res_core.app.evaluate import evaluate
from res_core.app.loop import TIMING_KEYS, train

TASKS = ("predator_prey", "physical_deception", "world", "covert_communication")


def read_metrics(out) -> list[dict]:
    return [json.loads(line) for line in (Path(out) / "metrics.jsonl").read_text().splitlines()]


def strip_timing(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def tiny_paper_cfg(tmp_path, name="run", **kw) -> TrainConfig:
    base = dict(env="predator_prey", t_max=300, batch_size=4, buffer_size=32, batch_size_run=2, test_interval=100,
                log_interval=100, test_nepisode=2, true_value_horizon=10, save_interval=4, progress=False,
                rnn_hidden_dim=16, mixing_embed_dim=8, hypernet_embed=16, target_update_interval=5,
                epsilon_anneal_time=200, out=str(tmp_path / name))
    base.update(kw)
    return resolve(TrainConfig(**base))


# ----------------------------------------------------------------------------- lockstep == one at a time
@pytest.mark.parametrize("task,opponent,epsilon,sticky", [
    ("predator_prey", "maddpg", 0.0, 0.0),
    ("world", "random", 0.5, 0.0),
    ("covert_communication", "scripted", 0.3, 0.4),
    ("physical_deception", "maddpg", 1.0, 0.2),
])
def test_n_lockstep_episodes_equal_n_runs_of_one(task, opponent, epsilon, sticky, tmp_path):
    cfg = tiny_paper_cfg(tmp_path, env=task)
    torch.manual_seed(0)
    probe = PaperVecEnv(task, 1)
    info = probe.info
    learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
    to_world = lambda a, o: world_actions(task, a, o, action_order="by_role")  # noqa: E731
    seeds = np.array([11, 12, 13, 14])

    def run(idx, explore=True):
        env = PaperTeamEnv(task, len(idx), opponent=opponent, sticky_prob=sticky)
        return collect(env, Controller(learner.agent, len(idx)), EpisodeSeeds(seeds[idx], seeds[idx] + 100, seeds[idx] + 300),
                       explore_seeds=seeds[idx] + 200 if explore else None, epsilon=epsilon)

    together = run(np.arange(4))
    alone = [run(np.array([e])) for e in range(4)]
    for f in ("actions", "reward", "filled", "terminated", "avail"):
        np.testing.assert_array_equal(getattr(together.batch, f).numpy(),
                                      np.concatenate([getattr(a.batch, f).numpy() for a in alone]), err_msg=f)
    np.testing.assert_array_equal(together.batch.obs.numpy(), np.concatenate([a.batch.obs.numpy() for a in alone]))
    np.testing.assert_array_equal(together.returns, np.concatenate([a.returns for a in alone]))
    assert together.batch.obs.shape == (4, 26, info.n_agents, info.obs_dim)
    assert together.batch.filled.sum() == 4 * 25 and together.batch.terminated.sum() == 0
    if epsilon > 0:  # exploration is visible: the joint actions differ from the greedy run's
        greedy = run(np.arange(4), explore=False)
        assert not np.array_equal(greedy.batch.actions.numpy(), together.batch.actions.numpy())


@pytest.mark.parametrize("restart_every", [None, 25, 10])
def test_continuation_restarts_the_recurrent_state(restart_every, tmp_path):
    """The continuation past T = 25 against a plain one-episode loop written out step by step: the
    DRQN's hidden state and last actions restart at T, T+R, T+2R, ... (None: never), the world runs on."""
    task, T, H = "predator_prey", 25, 30
    cfg = tiny_paper_cfg(tmp_path)
    torch.manual_seed(1)
    info = PaperVecEnv(task, 1).info
    agent = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim).agent
    to_world = lambda a, o: world_actions(task, a, o, action_order="by_role")  # noqa: E731
    seeds = np.array([3, 4])

    def run(restart):
        return collect(PaperTeamEnv(task, 2, horizon=T + H), Controller(agent, 2), EpisodeSeeds(seeds, seeds, seeds),
                       extra_steps=H, restart_every=restart)

    got = run(restart_every)
    for e in range(len(seeds)):
        env, opponent = PaperVecEnv(task, 1, episode_limit=None), make_paper_opponent(task, "maddpg")
        env.reset(seeds[e:e + 1])
        opponent.reset(seeds[e:e + 1], T + H)
        rewards = []
        for t in range(T + H):
            if t == 0 or (restart_every is not None and t >= T and (t - T) % restart_every == 0):
                hidden, last = torch.zeros(1, info.n_agents, cfg.rnn_hidden_dim), torch.full((1, info.n_agents), -1)
            with torch.no_grad():
                qs, hidden = agent.step(agent.build_inputs(torch.from_numpy(env.get_obs()), last), hidden)
            act = qs.argmax(-1)  # (1, n): every action is available in predator-prey
            opp_obs = np.stack([env.world_obs()[j] for j in env.opponent_world_idx], axis=1).astype(np.float32)
            r, _, _ = env.step_world(to_world(act.numpy(), opponent.act(opp_obs, t)))
            rewards.append(float(r[0]))
            last = act
        np.testing.assert_allclose(got.continued_reward[e], rewards, rtol=0, atol=1e-12)
    if restart_every is not None:  # the restart is visible: the rewards past T differ from a carried run's
        carried = run(None)
        np.testing.assert_array_equal(carried.continued_reward[:, :T], got.continued_reward[:, :T])
        assert not np.array_equal(carried.continued_reward[:, T:], got.continued_reward[:, T:])


def test_saved_configs_before_true_value_recurrent_carried_the_state():
    assert upgrade_saved_config({"env_suite": "paper", "true_value_horizon": 458})["true_value_recurrent"] == "carry"
    assert upgrade_saved_config({"env_suite": "paper", "true_value_recurrent": "restart"})["true_value_recurrent"] == "restart"
    assert resolve(TrainConfig(out="x")).true_value_recurrent == "restart"
    with pytest.raises(ConfigError, match="true_value_recurrent 'sometimes'"):
        resolve(TrainConfig(out="x", true_value_recurrent="sometimes"))


# ----------------------------------------------------------------------------- true_value by hand
class ConstantRewardTeamEnv:
    """N copies of a task with reward 1 at every step, one agent (K = 2), running past its limit T."""

    can_continue = True

    def __init__(self, n_envs: int, limit: int):
        self.info, self.n_envs = EnvInfo(1, 2, 3, 4, limit), n_envs
        self.steps = 0

    def reset(self, seeds):
        self.rng = np.random.default_rng(int(np.sum(as_episode_seeds(seeds, self.n_envs).env)))
        self.steps = 0

    def observe(self):
        return Observation(self.rng.standard_normal((self.n_envs, 1, 3)).astype(np.float32),
                           np.zeros((self.n_envs, 4), np.float32), np.ones((self.n_envs, 1, 2), bool))

    def step(self, actions):
        assert actions.shape == (self.n_envs, 1)
        self.steps += 1
        return StepResult(np.ones(self.n_envs), np.zeros(self.n_envs, bool), np.full(self.n_envs, self.steps == self.info.episode_limit))

    def close(self):
        pass


def test_true_value_on_a_constant_reward_task(tmp_path):
    """Reward 1 per step, T = 25, H = 10, gamma = 0.9: from step t the cut return is
    (1 - g^(T-t)) / (1 - g) and the continued one (1 - g^(T+H-t)) / (1 - g)."""
    g, T, H = 0.9, 25, 10
    cfg = tiny_paper_cfg(tmp_path, gamma=g, test_nepisode=3, true_value_horizon=H)
    torch.manual_seed(0)
    learner = Learner(cfg, 1, 2, 3, 4)
    env = ConstantRewardTeamEnv(3, T)
    got = evaluate(env, learner, np.arange(3), continue_steps=H)
    assert env.steps == T + H
    cut = np.mean([(1 - g ** (T - t)) / (1 - g) for t in range(T)])
    continued = np.mean([(1 - g ** (T + H - t)) / (1 - g) for t in range(T)])
    assert got["test_return_mean"] == pytest.approx(T)
    assert got["true_return"] == pytest.approx(cut, rel=1e-6)
    assert got["true_value"] == pytest.approx(continued, rel=1e-12)
    assert got["bias_value"] == pytest.approx(got["q_estimate"] - continued, rel=1e-6)
    assert got["normalized_bias_value"] == pytest.approx((got["q_estimate"] - continued) / continued, rel=1e-6)
    assert got["bias"] == pytest.approx(got["q_estimate"] - cut, rel=1e-5)


def test_true_value_horizon_rule():
    """The smallest H with gamma^(H+1) < 1 %: 0.99^459 = 0.0099 but 0.99^458 = 0.0100."""
    assert true_value_horizon_for(0.99) == 458 and 0.99 ** 459 < 0.01 <= 0.99 ** 458
    assert true_value_horizon_for(0.5) == 6 and 0.5 ** 7 < 0.01 <= 0.5 ** 6
    assert resolve(TrainConfig(out="x")).true_value_horizon == 458
    assert resolve(TrainConfig(out="x", env_suite="mpe2")).true_value_horizon == 0


# ----------------------------------------------------------------------------- update ratios
@pytest.mark.parametrize("runner", ["episode", "parallel"])
def test_update_ratio(runner, tmp_path):
    """20 episodes in rollouts of 4 with batch_size 6: runner episode updates once per episode from
    episode 6 (15 updates), parallel once per rollout once 6 are stored (rollouts 2..5: 4 updates)."""
    cfg = tiny_paper_cfg(tmp_path, runner=runner, t_max=500, batch_size=6, batch_size_run=4, test_nepisode=0,
                         log_interval=500)
    res = train(cfg, plots=False)
    assert res.episode == 20
    assert read_metrics(cfg.out)[-1]["n_updates"] == {"episode": 15, "parallel": 4}[runner]


# ----------------------------------------------------------------------------- smoke, resume
@pytest.mark.parametrize("task", TASKS)
def test_res_train_smoke_on_every_paper_task(task, tmp_path):
    from res_core.app.cli import res_train_main
    out = tmp_path / task
    assert res_train_main(["--env", task, "--t-max", "100", "--batch-size", "2", "--batch-size-run", "2",
                           "--test-interval", "100", "--log-interval", "100", "--test-nepisode", "2",
                           "--true-value-horizon", "5", "--true-value-interval", "1", "--rnn-hidden-dim", "16", "--no-progress",
                           "--out", str(out)]) == 0
    conf = json.loads((out / "config.json").read_text())
    assert conf["env_suite"] == "paper" and conf["opponent"] == "maddpg" and conf["action_order"] == "by_role"
    last = read_metrics(out)[-1]
    assert last["t_env"] == 100 and last["n_updates"] == 3
    for k in ("q_estimate", "true_return", "true_value", "bias_value", "test_return_mean", "loss"):
        assert last[k] is not None and np.isfinite(last[k]), k


def test_resume_equals_uninterrupted_on_the_paper_suite(tmp_path):
    full = train(tiny_paper_cfg(tmp_path, "full", true_value_interval=2), plots=False)
    cfg = tiny_paper_cfg(tmp_path, "parts", true_value_interval=2)
    first = train(cfg, plots=False, stop_after_episodes=6)
    assert first.reason == "signal" and first.episode == 6
    second = train(cfg, resume=True, plots=False)
    assert second.t_env == full.t_env == 300 and second.reason == "t_max"
    rows = read_metrics(full.out)
    # test rounds 1, 2, 3 at t_env 100, 200, 300: true_value in round 2 (interval 2)
    assert [r["true_value"] is not None for r in rows] == [False, True, False]
    assert strip_timing(read_metrics(cfg.out)) == strip_timing(rows)
    sd_a = torch.load(Path(full.out) / "checkpoint.pt", weights_only=True)["learner"]["agent"]
    sd_b = torch.load(Path(cfg.out) / "checkpoint.pt", weights_only=True)["learner"]["agent"]
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)


# ----------------------------------------------------------------------------- config
def test_suite_settings_are_checked():
    with pytest.raises(ConfigError) as e:
        resolve(TrainConfig(out="x", env_suite="mpe2", opponent="maddpg"))
    assert "unknown opponent 'maddpg' for predator_prey on env_suite 'mpe2'" in str(e.value)
    with pytest.raises(ConfigError) as e:
        resolve(TrainConfig(out="x", env_suite="mpe2", action_order="authors"))
    assert "action_order 'authors' exists only on the paper suite" in str(e.value)
    with pytest.raises(ConfigError, match="true_value_horizon needs the paper suite"):
        resolve(TrainConfig(out="x", env_suite="mpe2", true_value_horizon=5))
    assert resolve(TrainConfig(out="x", env_suite="mpe2", batch_size_run=4)).batch_size_run == 4  # N copies
    with pytest.raises(ConfigError, match="unknown runner 'sequential'.*episode, parallel"):
        resolve(TrainConfig(out="x", runner="sequential"))
    with pytest.raises(ConfigError, match="unknown env_suite 'gym'.*paper, mpe2, pettingzoo"):
        resolve(TrainConfig(out="x", env_suite="gym"))
    with pytest.raises(ConfigError, match="team_reward applies to the pettingzoo suite only"):
        resolve(TrainConfig(out="x", team_reward="mean"))
    old = {"env": "world", "opponent": "scripted", "out": "x"}  # a config.json from before the paper suite
    cfg = resolve(from_dict(upgrade_saved_config(old)))
    assert (cfg.env_suite, cfg.batch_size_run, cfg.true_value_horizon, cfg.opponent) == ("mpe2", 1, 0, "scripted")
