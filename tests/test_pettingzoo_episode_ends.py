"""The generic PettingZoo suite at every episode end, as Gymnasium defines them, and on the envs it
cannot serve.

* A cut episode (the env's own max_cycles) keeps the env's real last observations, state and masks
  for the bootstrap: the generic path on mpe2's simple_spread equals the dedicated mpe2 adapter
  after the last step too, and trains to the same targets.
* terminated wins over truncated, agent by agent; a late agent acts from its first observation;
  sticky actions repeat only an action that is still available.
* An env the adapter cannot serve exits 2 with one line naming it, before anything is written; a
  non-finite value is refused where it enters, naming the agent and the step.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import re
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from res_core.app.cli import res_train_main
from res_core.app.envs.base import EpisodeSeeds, StickyActions
from res_core.app.envs.mpe2 import Mpe2TeamEnv
from res_core.app.envs.pettingzoo import PettingZooTeamEnv, UnservableEnvError
from res_core.app.errors import EnvWarning
from res_core.app.metrics import TIMING_KEYS

TOY = "_toy_parallel_env"
TINY = ["--t-max", "40", "--batch-size", "2", "--buffer-size", "8", "--test-interval", "20", "--log-interval", "20",
        "--test-nepisode", "2", "--save-interval", "2", "--rnn-hidden-dim", "8", "--mixing-embed-dim", "4",
        "--hypernet-embed", "8", "--no-progress"]


def seeds(n: int, base: int = 0) -> EpisodeSeeds:
    return EpisodeSeeds(base + np.arange(n), base + 100 + np.arange(n), base + 200 + np.arange(n))


def step_right(env, steps: int):
    """``steps`` steps of action 1 for every agent still in its episode (0 for those that left); the last StepResult."""
    for _ in range(steps):
        res = env.step(np.where(env.observe().avail[..., 1], 1, 0))
    return res


def rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def train_cli(env: str, out: Path, *extra: str, kwargs: dict | None = None) -> int:
    return res_train_main(["--env-suite", "pettingzoo", "--env", env, "--env-kwargs", json.dumps(kwargs or {}),
                           *TINY, *extra, "--out", str(out)])


def last_line(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


# ----------------------------------------------------------------------------- the cut: a real last state
def test_after_the_last_step_the_generic_path_still_equals_the_mpe2_adapter():
    generic = PettingZooTeamEnv("mpe2.simple_spread_v3", 2, team_reward="sum")
    dedicated = Mpe2TeamEnv("cooperative_navigation", 2, opponent="none")
    rng = np.random.default_rng(3)
    generic.reset(seeds(2))
    dedicated.reset(seeds(2))
    for t in range(25):
        actions = rng.integers(5, size=(2, 3))
        ra, rb = generic.step(actions), dedicated.step(actions)
    assert ra.truncated.all() and not ra.terminated.any()  # mpe2 cuts at max_cycles: bootstrapped
    a, b = generic.observe(), dedicated.observe()  # s' of the last step: what the TD target bootstraps from
    for field in ("obs", "state", "avail"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert np.abs(a.obs).sum(axis=-1).min() > 0 and a.avail.all()  # every agent: a real observation, every action


def test_the_generic_path_trains_to_the_same_targets_as_the_mpe2_suite(tmp_path):
    common = ["--algo", "res_qmix", "--seed", "4", "--res-beta", "0.05", "--res-lambda", "0.05", "--t-max", "150",
              "--batch-size", "2", "--buffer-size", "8", "--test-interval", "50", "--log-interval", "50",
              "--test-nepisode", "2", "--save-interval", "100", "--target-update-interval", "3",
              "--epsilon-anneal-time", "100", "--rnn-hidden-dim", "8", "--mixing-embed-dim", "4", "--hypernet-embed", "8",
              "--no-progress"]
    assert res_train_main(["--env-suite", "mpe2", "--env", "cooperative_navigation", *common,
                           "--out", str(tmp_path / "mpe2")]) == 0
    assert res_train_main(["--env-suite", "pettingzoo", "--env", "mpe2.simple_spread_v3", *common,
                           "--out", str(tmp_path / "generic")]) == 0
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rs]  # noqa: E731
    dedicated, generic = strip(rows(tmp_path / "mpe2")), strip(rows(tmp_path / "generic"))
    assert [r["t_env"] for r in generic] == [50, 100, 150] and generic[-1]["n_updates"] > 0
    assert generic == dedicated  # target_mean, loss, q_taken_mean, test returns: every value equal


def test_an_env_cut_keeps_each_agents_real_observation_state_and_mask():
    env = PettingZooTeamEnv(f"{TOY}:parallel_env", 1, env_kwargs={"max_cycles": 4})
    env.reset(seeds(1))
    res = step_right(env, 4)
    assert res.truncated.all() and not res.terminated.any()
    copy, ob = env._envs[0], env.observe()
    for i, a in enumerate(("agent_0", "agent_1")):  # truncated by max_cycles: their real last view
        assert ob.obs[0, i].tolist() == [copy.cells[a], 4.0]
        assert ob.avail[0, i].tolist() == [True, True, copy.cells[a] % 2 == 0]
    assert ob.obs[0, 2].tolist() == [0.0, 0.0] and ob.avail[0, 2].tolist() == [True, False, False]  # terminated at 3
    np.testing.assert_array_equal(ob.state[0], copy.state())


# ----------------------------------------------------------------------------- terminated wins
def test_terminated_and_truncated_on_one_step_is_terminal():
    env = PettingZooTeamEnv(f"{TOY}:same_step_end_env", 1, env_kwargs={"max_cycles": 4})
    env.reset(seeds(1))
    res = step_right(env, 4)
    assert res.terminated.all() and not res.truncated.any()


def test_an_agent_terminated_beside_agents_cut_leaves_the_episode_cut():
    env = PettingZooTeamEnv(f"{TOY}:parallel_env", 1, env_kwargs={"max_cycles": 3})  # agent_2 terminates at step 3 too
    env.reset(seeds(1))
    res = step_right(env, 3)
    assert res.truncated.all() and not res.terminated.any()  # agent_0 and agent_1 were cut: bootstrap
    ob = env.observe()
    assert ob.obs[0, 2].tolist() == [0.0, 0.0] and ob.obs[0, 0, 1] == 3.0  # the terminated one left, the cut ones stay


# ----------------------------------------------------------------------------- late agents, sticky actions
def test_an_agent_that_joins_after_reset_acts_from_its_first_observation(tmp_path):
    env = PettingZooTeamEnv(f"{TOY}:late_joiner_env", 1, env_kwargs={"max_cycles": 6})
    env.reset(seeds(1))
    ob = env.observe()
    assert ob.obs[0, 2].tolist() == [0.0, 0.0] and ob.avail[0, 2].tolist() == [True, False, False]
    env.step(np.zeros((1, 3), np.int64))
    ob = env.observe()
    copy = env._envs[0]
    assert ob.obs[0, 2].tolist() == [copy.cells["agent_2"], 1.0]  # it has joined
    env.step(np.ones((1, 3), np.int64))
    assert copy.sent[-1] == {"agent_0": 1, "agent_1": 1, "agent_2": 1}  # and acts (the env asserts every agent acts)
    assert train_cli(f"{TOY}:late_joiner_env", tmp_path / "run", kwargs={"max_cycles": 6}) == 0


def test_sticky_actions_keep_only_an_action_still_available_by_hand():
    sticky = StickyActions(0.5, 2, 3)
    sticky._stick = np.array([[[False, False], [True, True], [True, False]]])  # (N=1, horizon, n): coins by hand
    avail = np.ones((1, 2, 3), bool)
    assert sticky.apply(np.array([[2, 1]]), 0, avail).tolist() == [[2, 1]]  # step 0: the choice
    avail[0, 0, 2] = False  # agent 0's previous action (2) is no longer available
    assert sticky.apply(np.array([[0, 0]]), 1, avail).tolist() == [[0, 1]]  # agent 0: chosen; agent 1: sticks
    assert sticky.apply(np.array([[1, 2]]), 2, np.ones((1, 2, 3), bool)).tolist() == [[0, 2]]  # agent 0 sticks to 0


def test_sticky_actions_on_an_env_whose_mask_changes_every_step():
    p, N, T = 0.7, 4, 8
    env = PettingZooTeamEnv(f"{TOY}:alternating_mask_env", N, env_kwargs={"max_cycles": T}, sticky_prob=p)
    s = seeds(N, 7)
    env.reset(s)
    coins = np.stack([np.random.default_rng([int(x), 0]).random((T, 3)) for x in s.sticky]) < p  # (N, T, n): the documented draw
    rng, previous = np.random.default_rng(0), None
    for t in range(T):
        avail = env.observe().avail  # (N, n, K): 0 always, 1 on even steps, 2 on odd ones
        chosen = np.where(avail[..., 1], 1, np.where(avail[..., 2], 2, 0)) * (rng.random((N, 3)) < 0.8)  # (N, n)
        alive = env._alive.copy()
        env.step(chosen)  # the env asserts every executed action is allowed by its mask
        want = chosen.copy() if previous is None else np.where(
            coins[:, t] & np.take_along_axis(avail, previous[..., None], axis=-1)[..., 0], previous, chosen)
        for e, copy in enumerate(env._envs):
            sent = copy.sent[-1]
            assert sent == {a: int(want[e, i]) for i, a in enumerate(env.agents) if alive[e, i]}, (t, e)
        previous = want
    assert coins[:, 1:].any()  # the coins did stick somewhere


# ----------------------------------------------------------------------------- refused in one line
def _refused(capsys, out: Path, rc: int, env: str, fragment: str) -> None:
    err = last_line(capsys)
    assert rc == 2, err
    assert err[-1].startswith(f"res-train: env {env}: ") and fragment in err[-1], err
    assert "Traceback" not in "\n".join(err)
    assert not out.exists()  # before anything was written


@pytest.mark.parametrize("factory, fragment", [
    ("returns_none", "its factory returned NoneType None, not a PettingZoo ParallelEnv"),
    ("returns_str", "its factory returned str 'toy_line_v0', not a PettingZoo ParallelEnv"),
    ("aec_env", "its factory returned an AEC env"),
    ("empty_obs_env", "agent agent_0's observation space Box([], [], (0,), float32) holds no values"),
])
def test_what_a_factory_returns_is_checked(factory, fragment, tmp_path, capsys):
    out = tmp_path / "run"
    _refused(capsys, out, train_cli(f"{TOY}:{factory}", out), f"{TOY}:{factory}", fragment)


@pytest.mark.parametrize("source, fragment", [
    ("raise RuntimeError('no display')", "importing {m} raised RuntimeError: no display"),
    ("def broken(:\n    pass", "importing {m} raised SyntaxError"),
    ("import sys\nsys.exit(3)", "importing {m} called sys.exit(3)"),
])
def test_any_failure_at_import_is_one_line(source, fragment, tmp_path, capsys, monkeypatch):
    name = f"_bad_import_{abs(hash(source)) % 10**8}"
    (tmp_path / f"{name}.py").write_text(source + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "run"
    _refused(capsys, out, train_cli(name, out), name, fragment.format(m=name))


@pytest.mark.parametrize("kwargs, fragment", [
    ({"max_cycles": 0}, "an episode limit of 0 steps (its max_cycles); it must be >= 1"),
    ({"max_cycles": -5}, "an episode limit of -5 steps (its max_cycles); it must be >= 1"),
    ({"obs_size": 5}, "agent agent_0's observation at step 0 (copy 0) has 5 values; its observation space"),
    ({"obs_size": 1}, "agent agent_0's observation at step 0 (copy 0) has 1 values"),
])
def test_unservable_limits_and_observation_sizes(kwargs, fragment, tmp_path, capsys):
    out = tmp_path / "run"
    factory = "parallel_env" if "max_cycles" in kwargs else "values_env"
    _refused(capsys, out, train_cli(f"{TOY}:{factory}", out, kwargs=kwargs), f"{TOY}:{factory}", fragment)


@pytest.mark.parametrize("error", ["RuntimeError", "ValueError"])
def test_a_failing_state_falls_back_to_the_observations_with_a_warning(error, tmp_path, capsys):
    with pytest.warns(EnvWarning, match=f"state\\(\\) raised {error} \\(no state in this build\\); the state is the agents'"):
        env = PettingZooTeamEnv(f"{TOY}:state_fails_env", 1, env_kwargs={"error": error})
    assert env.state_source == "observations" and env.info.state_dim == 6
    env.reset(seeds(1))
    ob = env.observe()
    np.testing.assert_array_equal(ob.state[0], ob.obs[0].reshape(-1))
    assert train_cli(f"{TOY}:state_fails_env", tmp_path / "run", kwargs={"error": error}) == 0
    assert "res-train: warning: env _toy_parallel_env:state_fails_env: state() raised" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, fragment", [
    ({"bad_obs": float("nan")}, "agent agent_1's observation at step 2 (copy 0) holds nan; observations must be finite"),
    ({"bad_obs": 1e39}, "agent agent_1's observation at step 2 (copy 0) holds inf"),
    ({"bad_reward": float("inf")}, "agent agent_0's reward at step 2 (copy 0) is inf; rewards must be finite"),
    ({"bad_reward": 1e30}, "agent agent_0's reward at step 2 (copy 0) is 1e+30; rewards must be finite and within ±1e+12"),
])
def test_non_finite_env_values_are_caught_where_they_enter(kwargs, fragment, tmp_path, capsys):
    env = PettingZooTeamEnv(f"{TOY}:values_env", 1, env_kwargs=kwargs)
    env.reset(seeds(1))
    env.step(np.zeros((1, 3), np.int64))
    with pytest.raises(UnservableEnvError, match=re.escape(fragment)):
        env.step(np.zeros((1, 3), np.int64))
    rc = train_cli(f"{TOY}:values_env", tmp_path / "run", kwargs=kwargs)
    err = last_line(capsys)
    assert rc == 2 and fragment in err[-1] and "--lr" not in err[-1], err


def test_res_qmix_full_on_a_masked_suite_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    rc = train_cli(f"{TOY}:parallel_env", out, "--algo", "res_qmix_full")
    err = last_line(capsys)
    assert rc == 2 and "target 'full' (preset 'res_qmix_full') does not support unavailable actions" in err[-1], err
    assert not out.exists()


# ----------------------------------------------------------------------------- env provenance on resume
MODULE_SOURCE = '''
from _toy_parallel_env import ToyLine, values_env

REWARD_SCALE = {scale}


class Scaled(ToyLine):
    def step(self, actions):
        obs, rewards, term, trunc, infos = super().step(actions)
        return obs, {{a: REWARD_SCALE * r for a, r in rewards.items()}}, term, trunc, infos


def parallel_env(**kwargs):
    return Scaled(**kwargs) if {obs_size} == 2 else values_env(obs_size={obs_size}, declared={obs_size})
'''


def _write_module(path: Path, name: str, scale: float, obs_size: int = 2) -> str:
    (path / f"{name}.py").write_text(textwrap.dedent(MODULE_SOURCE.format(scale=scale, obs_size=obs_size)))
    sys.modules.pop(name, None)  # the resume imports the module as it is now
    importlib.invalidate_caches()
    return hashlib.sha256((path / f"{name}.py").read_bytes()).hexdigest()


@pytest.mark.parametrize("strict", [False, True])
def test_a_changed_env_module_is_noticed_on_resume(strict, tmp_path, capsys, monkeypatch):
    name = f"_edited_env_{int(strict)}"
    monkeypatch.syspath_prepend(str(tmp_path))
    before = _write_module(tmp_path, name, 1.0)
    out = tmp_path / "run"
    assert train_cli(name, out) == 0
    meta = json.loads((out / "config.json").read_text())["_meta"]["env"]
    assert meta["module"] == {"module": name, "file": str(tmp_path / f"{name}.py"), "sha256": before}
    assert meta["info"]["obs_dim"] == 2
    after = _write_module(tmp_path, name, 100.0)
    recorded = (out / "metrics.jsonl").read_text()
    capsys.readouterr()
    rc = res_train_main(["--resume", str(out), "--t-max", "60", *(["--strict-env"] if strict else [])])
    err = capsys.readouterr().err
    assert f"env module {name} ({tmp_path / f'{name}.py'}) changed since the run started: sha256 {before} then, {after} now" in err
    if strict:
        assert rc == 2 and f"res-train: cannot resume {out} with --strict-env" in err
        assert (out / "metrics.jsonl").read_text() == recorded  # nothing trained, nothing rewritten
    else:
        assert rc == 0 and "res-train: warning: " in err and rows(out)[-1]["t_env"] >= 60


def test_a_changed_observation_size_is_refused_with_the_sizes(tmp_path, capsys, monkeypatch):
    name = "_edited_env_obs"
    monkeypatch.syspath_prepend(str(tmp_path))
    _write_module(tmp_path, name, 1.0)
    out = tmp_path / "run"
    assert train_cli(name, out) == 0
    _write_module(tmp_path, name, 1.0, obs_size=4)
    capsys.readouterr()
    assert res_train_main(["--resume", str(out), "--t-max", "60"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"res-train: cannot resume {out}: env {name} changed since the run started: "
                       "obs_dim went from 2 to 4"), err
