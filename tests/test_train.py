"""The training loop: smoke runs of every preset on every task, outputs, determinism, resume,
signals, non-finite loss, and q_estimate / true_return on hand-built episodes."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import res_core
from res_core.app import PRESETS, Learner, TrainConfig, resolve
from res_core.app.rundir import RunDirError
from res_core.app.collect import collect
from res_core.app.controller import Controller
from res_core.app.evaluate import evaluate
from res_core.app.loop import TIMING_KEYS, StopTraining, epsilon_at, train
from res_core.app.seeding import derive_seed, eval_episode_seeds, train_episode_seeds

from _fake_env import FakeTeamEnv, fake_make_env

ENVS = ("predator_prey", "physical_deception", "world", "covert_communication")


def tiny_cfg(tmp_path, name="run", **kw) -> TrainConfig:
    base = dict(env_suite="mpe2", t_max=200, batch_size=4, buffer_size=16, test_interval=50, log_interval=50, test_nepisode=2,
                save_interval=10, progress=False, rnn_hidden_dim=16, mixing_embed_dim=8, hypernet_embed=16,
                target_update_interval=5, epsilon_anneal_time=100, out=str(tmp_path / name))
    base.update(kw)
    return resolve(TrainConfig(**base))


def read_metrics(out) -> list[dict]:
    return [json.loads(line) for line in (Path(out) / "metrics.jsonl").read_text().splitlines()]


def strip_timing(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


# ----------------------------------------------------------------------------- smoke matrix
@pytest.mark.parametrize("env", ENVS)
def test_every_preset_trains_on_every_task(env, tmp_path):
    """Every preset on the real mpe2 task: one episode, one update on it, one greedy test episode."""
    for algo in PRESETS:
        cfg = resolve(TrainConfig(env=env, algo=algo, env_suite="mpe2", t_max=25, batch_size=1, buffer_size=2, test_nepisode=1,
                                  test_interval=25, log_interval=25, save_interval=100, progress=False,
                                  out=str(tmp_path / algo)))
        res = train(cfg, plots=False)
        rows = read_metrics(cfg.out)
        assert res.t_env == 25 and res.episode == 1 and res.reason == "t_max", algo
        assert rows[-1]["n_updates"] == 1, algo
        last = rows[-1]
        for k in ("t_env", "episode", "return_mean", "test_return_mean", "q_estimate", "true_return", "bias",
                  "normalized_bias", "loss", "td_error_abs", "epsilon", "steps_per_s", "update_ms"):
            assert k in last, (algo, k)
        assert last["loss"] is not None and np.isfinite(last["loss"]) and last["q_estimate"] is not None, algo


# ----------------------------------------------------------------------------- outputs
def test_outputs_config_checkpoint_plots(tmp_path):
    cfg = tiny_cfg(tmp_path)
    cpu0 = time.process_time()
    res = train(cfg, make_env=fake_make_env)
    cpu_used = time.process_time() - cpu0  # this process's CPU time over the whole train() call
    out = Path(cfg.out)
    conf = json.loads((out / "config.json").read_text())
    assert conf["algo"] == "res_qmix" and conf["seed"] == 0 and conf["res_lambda"] == 0.05
    assert conf["_meta"]["versions"]["torch"] == torch.__version__
    rows = read_metrics(out)
    assert [r["t_env"] for r in rows] == [50, 100, 150, 200]
    assert not any(r["final"] for r in rows)  # t_max on a log boundary: no extra line
    assert rows[-1]["n_updates"] == 40 - 3  # one per episode once 4 episodes are stored
    assert rows[0]["epsilon"] == pytest.approx(1.0 - 0.95 * 0.5)
    # cpu_s: the CPU seconds the run had used at each row, growing, within what train() used
    cpu = [r["cpu_s"] for r in rows]
    assert 0 < cpu[0] < cpu[1] < cpu[2] < cpu[3] <= cpu_used
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["counters"]["t_env"] == 200 and ck["buffer"]["size"] == 16 and ck["metrics_lines"] == 4
    assert set(ck["learner"]) >= {"agent", "mixer", "target_agent", "target_mixer", "optimiser"}
    assert not list(out.glob("*.tmp"))
    assert [p.name for p in res.plots] == ["returns.png", "value_estimates.png"]
    assert all(p.stat().st_size > 1000 for p in res.plots)
    with pytest.raises(RunDirError, match="already exists"):
        train(cfg, make_env=fake_make_env)


def test_res_plot_overlays_runs(tmp_path):
    from res_core.app.cli import res_plot_main
    a = tiny_cfg(tmp_path, "a", t_max=100)
    b = tiny_cfg(tmp_path, "b", t_max=100, algo="qmix")
    train(a, make_env=fake_make_env, plots=False)
    train(b, make_env=fake_make_env, plots=False)
    assert res_plot_main([a.out, b.out, "--out", str(tmp_path / "cmp"), "--log-scale"]) == 0
    assert (tmp_path / "cmp" / "returns.png").exists() and (tmp_path / "cmp" / "value_estimates.png").exists()
    assert res_plot_main([str(tmp_path / "nothing")]) == 2  # bad input


# ----------------------------------------------------------------------------- reproducibility
def test_same_seed_same_metrics_and_seeds_differ(tmp_path):
    a = train(tiny_cfg(tmp_path, "a"), make_env=fake_make_env, plots=False)
    b = train(tiny_cfg(tmp_path, "b"), make_env=fake_make_env, plots=False)
    c = train(tiny_cfg(tmp_path, "c", seed=1), make_env=fake_make_env, plots=False)
    assert strip_timing(read_metrics(a.out)) == strip_timing(read_metrics(b.out))
    assert strip_timing(read_metrics(a.out)) != strip_timing(read_metrics(c.out))
    assert derive_seed(0, 0, 5) != derive_seed(0, 0, 6) != derive_seed(1, 0, 5)


def test_resume_equals_uninterrupted(tmp_path):
    """Stopped (Ctrl-C) after 17 episodes, then resumed to t_max: same metrics as one run."""
    full = train(tiny_cfg(tmp_path, "full", t_max=250), make_env=fake_make_env, plots=False)
    cfg = tiny_cfg(tmp_path, "parts", t_max=250)
    first = train(cfg, make_env=fake_make_env, plots=False, stop_after_episodes=17)
    assert first.reason == "signal" and first.t_env == 85
    assert read_metrics(cfg.out)[-1]["final"]  # the end-of-run line, dropped on resume
    assert not (Path(cfg.out) / "done.json").exists()  # interrupted, not finished
    second = train(cfg, resume=True, make_env=fake_make_env, plots=False)
    assert second.t_env == 250 and second.reason == "t_max"
    assert json.loads((Path(cfg.out) / "done.json").read_text())["t_env"] == 250
    assert strip_timing(read_metrics(cfg.out)) == strip_timing(read_metrics(full.out))
    sd_a = torch.load(Path(full.out) / "checkpoint.pt", weights_only=True)["learner"]["agent"]
    sd_b = torch.load(Path(cfg.out) / "checkpoint.pt", weights_only=True)["learner"]["agent"]
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)


def test_resume_after_kill_drops_lines_after_checkpoint_and_extends_t_max(tmp_path):
    """A run that finished at t_max=100 and then got lines appended by a killed process is
    resumed to 250: lines after the checkpoint are dropped; metrics equal an uninterrupted run."""
    full = train(tiny_cfg(tmp_path, "full", t_max=250), make_env=fake_make_env, plots=False)
    cfg = tiny_cfg(tmp_path, "parts", t_max=100)
    train(cfg, make_env=fake_make_env, plots=False)
    with open(Path(cfg.out) / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"t_env": 999, "written": "after the checkpoint"}) + "\n")
        f.write('{"t_env": 1000, "cut')  # a line cut by the kill
    assert json.loads((Path(cfg.out) / "done.json").read_text())["t_env"] == 100
    more = dataclasses.replace(cfg, t_max=250)
    train(more, resume=True, make_env=fake_make_env, plots=False)
    assert json.loads((Path(cfg.out) / "done.json").read_text())["t_env"] == 250
    assert strip_timing(read_metrics(cfg.out)) == strip_timing(read_metrics(full.out))


# ----------------------------------------------------------------------------- failures
def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = tiny_cfg(tmp_path, save_interval=5)
    calls = {"n": 0}
    real_loss = Learner.loss

    def loss(self, batch):
        calls["n"] += 1
        value, stats = real_loss(self, batch)
        if calls["n"] >= 12:  # the update of episode 15 (updates start at episode 4); saved at 5 and 10
            value = value * float("nan")
            stats = {**stats, "loss": float("nan")}
        return value, stats

    monkeypatch.setattr(Learner, "loss", loss)
    with pytest.raises(StopTraining, match=r"non-finite loss .* last good checkpoint .*t_env=50\)"):
        train(cfg, make_env=fake_make_env, plots=False)
    ck = torch.load(Path(cfg.out) / "checkpoint.pt", weights_only=True)
    assert ck["counters"]["episode"] == 10
    for v in ck["learner"]["agent"].values():
        assert torch.isfinite(v).all()


def test_non_finite_loss_before_any_checkpoint_says_so(tmp_path, monkeypatch):
    cfg = tiny_cfg(tmp_path, save_interval=1000)
    real_loss = Learner.loss

    def loss(self, batch):
        value, stats = real_loss(self, batch)
        return value * float("nan"), {**stats, "loss": float("nan")}

    monkeypatch.setattr(Learner, "loss", loss)
    with pytest.raises(StopTraining) as e:
        train(cfg, make_env=fake_make_env, plots=False)
    assert "Nothing was saved after it; no checkpoint was written yet. Try a smaller --lr" in str(e.value)
    assert not (Path(cfg.out) / "checkpoint.pt").exists()


@pytest.mark.slow
def test_sigterm_checkpoints_and_exits_cleanly(tmp_path):
    out = tmp_path / "sig"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # the interpreter's own environment finds res_core
    proc = subprocess.Popen(
        [sys.executable, "-m", "res_core.app.cli", "--env", "predator_prey", "--algo", "res_qmix", "--t-max", "1000000",
         "--batch-size", "2", "--log-interval", "25", "--test-interval", "100000", "--test-nepisode", "1", "--save-interval", "100000",
         "--no-progress", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=str(tmp_path))
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not ((out / "metrics.jsonl").exists() and (out / "metrics.jsonl").read_text().count("\n") >= 1):
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "interrupted; checkpoint saved" in stdout and "--resume" in stdout
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["counters"]["t_env"] >= 25
    assert read_metrics(out)[-1]["t_env"] == ck["counters"]["t_env"]  # logged up to the stop


def test_cli_errors_before_anything_starts(tmp_path, capsys):
    from res_core.app.cli import res_train_main
    assert res_train_main(["--env", "nope", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown env 'nope'" in err and "predator_prey" in err
    assert res_train_main(["--lr", "-1", "--gamma", "2", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "lr must be > 0" in err and "gamma must be in [0, 1]" in err
    assert not (tmp_path / "x").exists()
    assert res_train_main(["--list"]) == 0
    out = capsys.readouterr().out
    assert "res_qmix" in out and "covert_communication" in out and "scripted" in out


# ----------------------------------------------------------------------------- value estimates
def test_q_estimate_and_true_return_on_hand_built_episodes(tmp_path):
    """evaluate: the mixer's Q_tot of the joint action actually taken at each step vs the
    discounted return collected from that step, averaged over all steps of the test episodes."""
    rewards = [1.0, 0.0, 2.0, 0.5]
    cfg = tiny_cfg(tmp_path, gamma=0.9, test_nepisode=3)
    torch.manual_seed(0)
    L = Learner(cfg, 2, 3, 4, 6)
    seeds = eval_episode_seeds(cfg.seed, 0, 3)
    got = evaluate(FakeTeamEnv(3, limit=4, rewards=rewards), L, seeds)
    # by hand: replay each greedy episode step by step with the agent and the mixer
    q_all, ret_all = [], []
    disc = [sum(0.9 ** (k - t) * rewards[k] for k in range(t, 4)) for t in range(4)]
    env = FakeTeamEnv(1, limit=4, rewards=rewards)
    for i in range(3):
        env.reset(seeds.env[i:i + 1])
        h = L.agent.init_hidden(1)
        last = torch.full((1, 2), -1)
        with torch.no_grad():
            for t in range(4):
                ob = env.observe()
                qs, h = L.agent.step(L.agent.build_inputs(torch.from_numpy(ob.obs), last), h)
                a = res_core.greedy_actions(qs[0], torch.from_numpy(ob.avail[0]))
                q_all.append(float(L.mixer(qs[0, torch.arange(2), a][None], torch.from_numpy(ob.state))))
                ret_all.append(disc[t])
                env.step(a.numpy()[None])
                last = a[None]
    assert got["q_estimate"] == pytest.approx(np.mean(q_all), rel=1e-5, abs=1e-6)
    assert got["true_return"] == pytest.approx(np.mean(ret_all))
    assert got["bias"] == pytest.approx(np.mean(q_all) - np.mean(ret_all), rel=1e-5, abs=1e-6)
    assert got["test_return_mean"] == pytest.approx(sum(rewards))


@pytest.mark.parametrize("algo", ["res_qmix", "qmix"])
@pytest.mark.slow
def test_learns_the_fake_coordination_task(algo, tmp_path):
    """End to end: the greedy team learns to pick action 0 together (return 5 of 5)."""
    cfg = tiny_cfg(tmp_path, algo=algo, t_max=1000, batch_size=8, buffer_size=200, test_interval=1000,
                   log_interval=1000, test_nepisode=8, target_update_interval=10, epsilon_anneal_time=500)
    train(cfg, make_env=fake_make_env, plots=False)
    rows = read_metrics(cfg.out)
    assert rows[-1]["test_return_mean"] >= 4.0, rows[-1]
    assert rows[-1]["q_estimate"] > 0.5


def test_epsilon_schedule_and_rollout_respects_avail(tmp_path):
    cfg = tiny_cfg(tmp_path)
    assert epsilon_at(cfg, 0) == 1.0 and epsilon_at(cfg, 100) == pytest.approx(0.05) and epsilon_at(cfg, 10**6) == pytest.approx(0.05)
    L = Learner(cfg, 2, 3, 4, 6)
    env = FakeTeamEnv(20)
    seeds, explore = train_episode_seeds(0, 0, 20)
    ro = collect(env, Controller(L.agent, 20), seeds, explore_seeds=explore, epsilon=1.0)
    assert not (ro.batch.actions[:, :, 0] == 2).any()  # agent 0's action 2 is never available
    assert len(np.unique(ro.batch.actions[:, :, 1].numpy())) == 3  # epsilon 1: every action of agent 1 is tried


def test_terminated_episodes_are_recorded_up_to_their_end(tmp_path):
    """Episodes that reach a terminal state before the limit: terminated 1 at that step, padding
    after it (filled 0, zero observations), and their s' recorded; cut ones bootstrap (0)."""
    cfg = tiny_cfg(tmp_path)
    L = Learner(cfg, 2, 3, 4, 6)
    seeds, _ = train_episode_seeds(0, 0, 2)
    ro = collect(FakeTeamEnv(2, limit=5, terminate_at=3), Controller(L.agent, 2), seeds)
    b = ro.batch
    np.testing.assert_array_equal(b.filled.numpy(), [[1, 1, 1, 0, 0]] * 2)
    np.testing.assert_array_equal(b.terminated.numpy(), [[0, 0, 1, 0, 0]] * 2)
    assert b.obs[:, 3].abs().sum() > 0 and b.obs[:, 4:].abs().sum() == 0  # s' of step 2 kept, then zeros
    cut = collect(FakeTeamEnv(2, limit=5), Controller(L.agent, 2), seeds).batch
    assert cut.terminated.sum() == 0 and cut.filled.sum() == 10


FAULTS_AFTER_REUSE = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from res_core.app.loop import keep_freed_memory
    keep_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.ones(40 << 20, np.uint8); del a  # 40 MB: above glibc's largest dynamic mmap threshold (32 MB)
f0 = faults()
for _ in range(5):
    a = np.ones(40 << 20, np.uint8); del a
print(faults() - f0)
"""


@pytest.mark.skipif(sys.platform != "linux" or __import__("platform").libc_ver()[0] != "glibc", reason="glibc's mallopt")
@pytest.mark.slow
def test_keep_freed_memory_reuses_freed_blocks_without_page_faults():
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", FAULTS_AFTER_REUSE, mode], check=True, capture_output=True, text=True)
        return int(out.stdout)
    # by default every 40 MB block is a fresh mapping, faulted in again on every allocation (10 240
    # small pages each, fewer where transparent huge pages back it); kept in the heap, the freed
    # block is reused with its pages already mapped
    default, keep = faults("default"), faults("keep")
    assert keep < 50
    assert default >= 10 * max(keep, 5)
