"""Replay buffer, configuration (presets, task defaults, validation, files), learner losses."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import res_core
from res_core.app import (
    PRESETS, ConfigError, EpisodeRecorder, Learner, ReplayBuffer, TrainConfig, resolve, value_estimates,
)
from res_core.app.buffer import EpisodeBatch
from res_core.app.config import from_dict
from res_core.app.cli import build_config


# ----------------------------------------------------------------------------- buffer
def _episode(n=2, K=3, obs_dim=4, state_dim=5, T=6, length=6, fill=0.0) -> EpisodeBatch:
    rec = EpisodeRecorder(n, K, obs_dim, state_dim, T)
    for t in range(length):
        rec.add_observation(np.full((n, obs_dim), fill + t, np.float32), np.full(state_dim, fill + t, np.float32), np.ones((n, K), bool))
        rec.add_transition(np.full(n, t % K), reward=fill + t, terminated=(t == length - 1 and length < T))
    rec.add_observation(np.full((n, obs_dim), fill + length, np.float32), np.full(state_dim, fill + length, np.float32), np.ones((n, K), bool))
    return rec.to_batch()


def test_recorder_layout():
    ep = _episode(length=4)
    assert ep.obs.shape == (1, 7, 2, 4) and ep.actions.shape == (1, 6, 2) and ep.reward.shape == (1, 6)
    assert ep.filled[0].tolist() == [1, 1, 1, 1, 0, 0]
    assert ep.terminated[0].tolist() == [0, 0, 0, 1, 0, 0]  # terminated before the limit
    assert ep.obs[0, 4, 0, 0] == 4.0  # s' of the last step is stored
    full = _episode(length=6)
    assert full.terminated.sum() == 0  # cut by the episode limit: not terminal


def test_recorder_refuses_overlong_episode():
    rec = EpisodeRecorder(1, 2, 1, 1, 2)
    rec.add_transition(np.zeros(1), 0.0, False)
    rec.add_transition(np.zeros(1), 0.0, False)
    with pytest.raises(RuntimeError, match="episode_limit"):
        rec.add_transition(np.zeros(1), 0.0, False)


def test_buffer_fifo_sample_and_state_dict():
    buf = ReplayBuffer(3, 2, 3, 4, 5, 6)
    assert not buf.can_sample(1)
    for i in range(5):
        buf.insert(_episode(fill=100.0 * i))
    assert len(buf) == 3 and buf.episodes_seen == 5
    stored = sorted(float(buf.data["reward"][j, 0]) for j in range(3))
    assert stored == [200.0, 300.0, 400.0]  # the two oldest were overwritten
    b1 = buf.sample(3, np.random.default_rng(7))
    assert b1.batch_size == 3 and sorted(b1.reward[:, 0].tolist()) == stored  # without replacement
    with pytest.raises(ValueError, match="cannot sample"):
        buf.sample(4, np.random.default_rng(0))
    # round trip through a weights_only checkpoint
    sd = buf.state_dict()
    buf2 = ReplayBuffer(3, 2, 3, 4, 5, 6)
    import io
    f = io.BytesIO()
    torch.save(sd, f)
    f.seek(0)
    buf2.load_state_dict(torch.load(f, weights_only=True))
    for k in buf.data:
        assert torch.equal(buf.data[k], buf2.data[k])
    assert (buf2.index, buf2.size, buf2.episodes_seen) == (buf.index, buf.size, buf.episodes_seen)
    b2 = buf2.sample(3, np.random.default_rng(7))
    assert torch.equal(b1.obs, b2.obs)


def _ragged_buffer(lengths, size=5, T=6) -> ReplayBuffer:
    buf = ReplayBuffer(size, 2, 3, 4, 5, T)
    for i, length in enumerate(lengths):
        buf.insert(_episode(T=T, length=length, fill=100.0 * i))
    return buf


def test_packed_checkpoint_restores_every_slot_and_keeps_only_the_filled_steps():
    import io
    lengths = [3, 6, 1, 4, 6, 2, 5]  # 7 into 5 slots: the ring wrapped, full-length episodes included
    buf = _ragged_buffer(lengths)
    sd = buf.state_dict()
    stored = [lengths[5], lengths[6], lengths[2], lengths[3], lengths[4]]  # slots 0, 1: episodes 5, 6 (wrapped)
    assert sd["lengths"].tolist() == stored
    # per field: the filled steps only (obs, state, avail: one slot more per episode)
    per_step = {"obs": 2 * 4, "state": 5, "avail": 2 * 3, "actions": 2, "reward": 1, "terminated": 1, "filled": 1}
    for f, width in per_step.items():
        rows = sum(stored) + (len(stored) if f in ("obs", "state", "avail") else 0)
        assert sd["packed"][f].numel() == rows * width, f
    f = io.BytesIO()
    torch.save(sd, f)
    f.seek(0)
    buf2 = ReplayBuffer(5, 2, 3, 4, 5, 6)
    buf2.data["obs"].fill_(7.0)  # whatever a fresh buffer held before, the padding is restored
    buf2.load_state_dict(torch.load(f, weights_only=True))
    for k in buf.data:
        assert torch.equal(buf.data[k], buf2.data[k]), k
    assert (buf2.index, buf2.size, buf2.episodes_seen) == (buf.index, buf.size, buf.episodes_seen) == (2, 5, 7)
    b1, b2 = buf.sample(4, np.random.default_rng(3)), buf2.sample(4, np.random.default_rng(3))
    for k in ("obs", "state", "avail", "actions", "reward", "terminated", "filled"):
        assert torch.equal(getattr(b1, k), getattr(b2, k)), k


def test_a_buffer_of_full_episodes_packs_to_its_slots_whole():
    """Every episode at the limit (the copy shortcut): the same packed layout as the general gather."""
    buf = _ragged_buffer([6, 6, 6])
    sd = buf.state_dict()
    assert sd["lengths"].tolist() == [6, 6, 6]
    for k, v in buf.data.items():
        rows = 7 if k in ("obs", "state", "avail") else 6
        assert torch.equal(sd["packed"][k], v[:3].reshape(3 * rows, *v.shape[2:])), k
    buf2 = ReplayBuffer(5, 2, 3, 4, 5, 6)
    buf2.load_state_dict(sd)
    for k in buf.data:
        assert torch.equal(buf.data[k], buf2.data[k]), k


def test_checkpoints_of_padded_buffers_still_load():
    """The format before packing: each stored slot whole, under "data"."""
    buf = _ragged_buffer([3, 6, 2])
    old = {"data": {k: v[: buf.size].clone() for k, v in buf.data.items()}, "index": buf.index, "size": buf.size,
           "episodes_seen": buf.episodes_seen}
    buf2 = ReplayBuffer(5, 2, 3, 4, 5, 6)
    buf2.load_state_dict(old)
    for k in buf.data:
        assert torch.equal(buf.data[k], buf2.data[k]), k


def test_insert_writes_the_padding_and_refuses_a_mask_that_is_not_a_prefix():
    ep = _episode(length=3)
    ep.obs[0, 4:] = 9.0  # a producer's leftovers past s'_L (slot L = 3 is s' and stays)
    ep.reward[0, 3:] = 5.0
    ep.avail[0, 4:] = False
    buf = ReplayBuffer(2, 2, 3, 4, 5, 6)
    buf.insert(ep)
    assert torch.equal(buf.data["obs"][0, :4], ep.obs[0, :4]) and bool((buf.data["obs"][0, 4:] == 0).all())
    assert buf.data["reward"][0].tolist() == [0.0, 1.0, 2.0, 0.0, 0.0, 0.0]
    assert bool(buf.data["avail"][0, 4:].all())
    holed = _episode(length=4)
    holed.filled[0, 1] = 0.0
    with pytest.raises(ValueError, match="episode.filled must be 1 on each episode's first steps"):
        buf.insert(holed)


def test_sample_equals_the_whole_slots_cut_to_the_longest():
    buf = _ragged_buffer([2, 5, 3, 1], size=6)
    got = buf.sample(3, np.random.default_rng(11))
    idx = torch.from_numpy(np.random.default_rng(11).choice(4, size=3, replace=False).astype(np.int64))
    whole = EpisodeBatch(**{k: v[idx] for k, v in buf.data.items()})
    want = whole.truncate(whole.max_filled())
    for k in ("obs", "state", "avail", "actions", "reward", "terminated", "filled"):
        assert torch.equal(getattr(got, k), getattr(want, k)), k


def test_sample_truncates_to_longest_episode():
    buf = ReplayBuffer(4, 2, 3, 4, 5, 6)
    buf.insert(_episode(length=3))
    buf.insert(_episode(length=2))
    b = buf.sample(2, np.random.default_rng(0))
    assert b.max_t == 3 and b.obs.shape[1] == 4


# ----------------------------------------------------------------------------- config
def test_presets_and_task_defaults():
    cfg = resolve(TrainConfig(env="physical_deception", algo="res_qmix", t_max=10**6))
    assert (cfg.mixer, cfg.target, cfg.regularizer, cfg.double_q) == ("qmix", "subspace", "re", True)
    assert (cfg.res_beta, cfg.res_lambda) == (0.05, 0.5)
    assert cfg.target_update_interval == 800 and cfg.epsilon_anneal_time == 50_000
    lambdas = {e: resolve(TrainConfig(env=e, algo="res_qmix")).res_lambda
               for e in ("predator_prey", "physical_deception", "world", "covert_communication")}
    assert lambdas == {"predator_prey": 0.05, "physical_deception": 0.5, "world": 0.05, "covert_communication": 0.01}
    assert resolve(TrainConfig(algo="vdn", t_max=10**6)).target_update_interval == 200
    assert resolve(TrainConfig(algo="qmix")).res_lambda == 0.0
    assert resolve(TrainConfig(algo="res_qmix_single")).double_q is False
    assert resolve(TrainConfig(algo="re_plus_qmix")).regularizer == "re_plus"
    assert resolve(TrainConfig(algo="re_qmix_agentwise")).target == "agentwise"
    assert resolve(TrainConfig(algo="res_qmix_full")).target == "full"
    for name in ("qmix", "vdn", "s_qmix", "re_qmix", "res_qmix", "res_vdn"):
        assert name in PRESETS


def test_no_setting_depends_on_the_budget():
    """Extending a run must equal a fresh run to the new budget: nothing is resolved from t_max.
    Appendix E.1: epsilon anneals over 50000 steps; targets update every 800 (QMIX) / 200 (VDN) episodes."""
    for algo, tui in (("res_qmix", 800), ("vdn", 200)):
        resolved = [dataclasses.asdict(resolve(TrainConfig(algo=algo, t_max=t))) for t in (1_000, 3_000, 20_000, 10**7)]
        for r in resolved:
            assert (r["epsilon_anneal_time"], r["target_update_interval"]) == (50_000, tui)
            r.pop("t_max")
        assert all(r == resolved[0] for r in resolved)
    explicit = resolve(TrainConfig(t_max=20_000, epsilon_anneal_time=20_000, target_update_interval=160))
    assert explicit.epsilon_anneal_time == 20_000 and explicit.target_update_interval == 160


@pytest.mark.parametrize("changes, message", [
    ({"lr": -1.0}, "lr must be > 0"),
    ({"gamma": 1.5}, "gamma must be in [0, 1]"),
    ({"t_max": 0}, "t_max must be > 0"),
    ({"res_beta": -0.1}, "res_beta must be >= 0"),
    ({"res_lambda": -0.1}, "res_lambda must be >= 0"),
    ({"env": "nope"}, "valid envs: predator_prey, physical_deception, world, covert_communication"),
    ({"algo": "nope"}, "valid presets: qmix, vdn"),
    ({"opponent": "nope"}, "valid opponents: maddpg, scripted, random"),
    ({"opponent": "nope", "env_suite": "mpe2"}, "valid opponents: scripted, random"),
    ({"batch_size": 64, "buffer_size": 10}, "must not exceed buffer_size"),
    ({"algo": "qmix", "res_lambda": 0.1}, "no effect with regularizer 'none'"),
    ({"algo": "vdn", "target": "full"}, "needs the qmix mixer"),
    ({"lr": float("nan")}, "lr must be finite"),
    ({"sticky_prob": 1.0}, "sticky_prob must be in [0, 1)"),
])
def test_validation_messages(changes, message):
    with pytest.raises(ConfigError) as e:
        resolve(TrainConfig(**changes))
    assert message in str(e.value)


def test_validation_lists_every_problem():
    with pytest.raises(ConfigError) as e:
        resolve(TrainConfig(lr=-1.0, gamma=2.0, res_beta=-1.0))
    msg = str(e.value)
    assert "lr" in msg and "gamma" in msg and "res_beta" in msg


def test_from_dict_types_and_unknown_keys():
    assert from_dict({"lr": 1}).lr == 1.0
    with pytest.raises(ConfigError, match="unknown setting"):
        from_dict({"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="lr must be float"):
        from_dict({"lr": "fast"})
    with pytest.raises(ConfigError, match="t_max must be int"):
        from_dict({"t_max": 1.5})


def test_cli_config_file_and_precedence(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"env": "world", "algo": "res_vdn", "lr": 1e-3, "seed": 4}))
    cfg, resume = build_config(["--config", str(f), "--seed", "9", "--res-lambda", "0.2", "--no-progress"])
    assert not resume
    assert (cfg.env, cfg.algo, cfg.lr, cfg.seed, cfg.res_lambda, cfg.progress) == ("world", "res_vdn", 1e-3, 9, 0.2, False)
    assert cfg.mixer == "vdn" and cfg.out == "runs/world-res_vdn-s9"
    with pytest.raises(ConfigError, match="not valid JSON"):
        (tmp_path / "bad.json").write_text("{")
        build_config(["--config", str(tmp_path / "bad.json")])
    with pytest.raises(ConfigError, match="lr must be > 0"):
        build_config(["--lr", "-0.1"])


def test_cli_resume_restrictions(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    cfg = resolve(TrainConfig(t_max=1000, out=str(run)))
    (run / "config.json").write_text(json.dumps({**dataclasses.asdict(cfg), "_meta": {"versions": {}}}))
    got, resume = build_config(["--resume", str(run), "--t-max", "5000"])
    assert resume and got.t_max == 5000 and dataclasses.replace(got, t_max=1000) == cfg
    with pytest.raises(ConfigError, match="only --t-max"):
        build_config(["--resume", str(run), "--lr", "0.1"])
    with pytest.raises(ConfigError, match="not found"):
        build_config(["--resume", str(tmp_path / "missing")])


# ----------------------------------------------------------------------------- learner
def _batch(B=3, T=4, n=2, K=3, obs_dim=5, state_dim=6, seed=0) -> EpisodeBatch:
    g = torch.Generator().manual_seed(seed)
    avail = torch.rand(B, T + 1, n, K, generator=g) < 0.7
    avail[..., 0] = True
    filled = torch.ones(B, T)
    filled[0, 3:] = 0  # a shorter episode
    return EpisodeBatch(
        obs=torch.randn(B, T + 1, n, obs_dim, generator=g), state=torch.randn(B, T + 1, state_dim, generator=g),
        avail=avail, actions=torch.randint(0, K, (B, T, n), generator=g),
        reward=torch.randn(B, T, generator=g) * filled, terminated=torch.zeros(B, T), filled=filled)


def _learner(algo, **kw):
    cfg = resolve(TrainConfig(algo=algo, t_max=10_000, out="unused", **kw))
    torch.manual_seed(0)
    return Learner(cfg, n_agents=2, n_actions=3, obs_dim=5, state_dim=6)


@pytest.mark.parametrize("algo", ["qmix", "res_qmix", "re_plus_qmix", "res_vdn", "re_qmix_agentwise", "qmix_single"])
def test_loss_matches_hand_computation(algo):
    L = _learner(algo)
    L.target_agent.fc2.bias.data += 0.3  # target net differs from the current one
    batch = _batch()
    cfg = L.cfg
    loss, stats = L.loss(batch)
    with torch.no_grad():
        qs = L.agent_qs(L.agent, batch)  # (B, T+1, n, K)
        tqs = L.agent_qs(L.target_agent, batch)
        chosen = torch.gather(qs[:, :-1], 3, batch.actions.unsqueeze(3)).squeeze(3)
        q_tot = L.mixer(chosen, batch.state[:, :-1])  # (B, T)
        nq, ntq, av, ns = qs[:, 1:], tqs[:, 1:], batch.avail[:, 1:], batch.state[:, 1:]
        sel = nq if cfg.double_q else ntq
        if cfg.target == "max":
            g = sel.masked_fill(~av, -1e9).argmax(-1)
            target = L.target_mixer(torch.gather(ntq, 3, g.unsqueeze(3)).squeeze(3), ns)
        elif cfg.target == "agentwise":
            w = torch.softmax((cfg.res_beta * sel).masked_fill(~av, float("-inf")), -1)
            target = L.target_mixer((w * ntq).sum(-1), ns)
        elif cfg.mixer == "vdn":
            target, _ = res_core.vdn_subspace_target(sel, ntq, cfg.res_beta, avail_actions=av)
        else:
            target, _ = res_core.qmix_subspace_target(sel, ntq, L.mixer.weights(ns), L.target_mixer.weights(ns), cfg.res_beta, avail_actions=av)
        y = batch.reward + cfg.gamma * target
        m = batch.filled
        R = torch.zeros_like(batch.reward)
        for b in range(R.shape[0]):
            acc = 0.0
            for t in reversed(range(R.shape[1])):
                acc = (batch.reward[b, t] + cfg.gamma * acc) * m[b, t]
                R[b, t] = acc
        diff = q_tot - R
        if cfg.regularizer == "re_plus":
            diff = diff.clamp(min=0)
        expected = (((q_tot - y) * m) ** 2).sum() / m.sum() + cfg.res_lambda * ((diff * m) ** 2).sum() / m.sum()
    assert abs(loss.item() - expected.item()) < 1e-4 * (1 + abs(expected.item()))
    assert stats["reg_loss"] >= 0 and (stats["reg_loss"] == 0) == (cfg.regularizer == "none")


def test_re_plus_only_penalises_overestimation():
    L = _learner("re_plus_qmix")
    batch = _batch()
    batch.reward += 100.0  # returns far above every Q_tot: the clipped regularizer is inactive
    _, stats = L.loss(batch)
    assert stats["reg_loss"] == 0.0
    L2 = _learner("re_qmix")
    _, stats2 = L2.loss(batch)
    assert stats2["reg_loss"] > 0.0


def test_full_space_target_runs_and_is_bounded_by_max():
    L = _learner("res_qmix_full")
    batch = _batch()
    batch.avail[:] = True
    with torch.no_grad():
        qs, tqs = L.agent_qs(L.agent, batch), L.agent_qs(L.target_agent, batch)
        full = L.target_values(batch, qs, tqs)
    assert full.shape == (3, 4) and torch.isfinite(full).all()


def test_train_step_updates_and_target_interval():
    L = _learner("res_qmix", target_update_interval=2)
    before = [p.clone() for p in L.params]
    batch = _batch()
    L.train(batch, episode=1)
    assert any(not torch.equal(a, b) for a, b in zip(before, L.params))
    # target not yet updated after 1 episode, updated at episode 2
    assert not torch.equal(L.target_agent.fc1.weight, L.agent.fc1.weight)
    L.train(batch, episode=2)
    assert torch.equal(L.target_agent.fc1.weight, L.agent.fc1.weight)
    assert L.last_target_update_episode == 2


def test_value_estimates_hand_built():
    # two episodes; the second has 2 real steps
    q_tot = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 99.0]])
    reward = torch.tensor([[1.0, 0.0, 2.0], [3.0, 1.0, 0.0]])
    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    g = 0.5
    # R: ep1: t0 = 1 + .5*0 + .25*2 = 1.5, t1 = 0 + .5*2 = 1, t2 = 2; ep2: t0 = 3 + .5 = 3.5, t1 = 1
    est = value_estimates(q_tot, reward, mask, g)
    assert est["q_estimate"] == pytest.approx((1 + 2 + 3 + 4 + 5) / 5)
    assert est["true_return"] == pytest.approx((1.5 + 1 + 2 + 3.5 + 1) / 5)
    assert est["bias"] == pytest.approx(3.0 - 1.8)
    assert est["normalized_bias"] == pytest.approx(1.2 / 1.8)
