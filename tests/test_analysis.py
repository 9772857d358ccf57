"""The analyses of res-analyze against independent computations, and the command on real runs."""
from __future__ import annotations

import copy
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from res_core.app import TrainConfig, resolve, train
from res_core.app.analysis import res_analyze_main
from res_core.app.analysis.continuation import reward_blocks
from res_core.app.analysis.horizon import k_step_value, target_horizon
from res_core.app.analysis.softmax import subspace_softmax_stats
from res_core.app.buffer import EpisodeBatch
from res_core.app.learner import Learner
from res_core.app.report.aggregate import Run


def test_softmax_stats_against_a_loop_over_the_subspace():
    """Per real state: the mixer's own forward on each (agent a, available k, others greedy) joint
    action, the softmax of beta * Q_tot over them, then the means of the four statistics."""
    n, K, d, S, B, T, beta = 3, 4, 5, 6, 2, 3, 2.0
    cfg = resolve(TrainConfig(algo="res_qmix", rnn_hidden_dim=8, mixing_embed_dim=4, hypernet_embed=8, out="x"))
    torch.manual_seed(0)
    learner = Learner(cfg, n, K, d, S)
    g = torch.Generator().manual_seed(1)
    avail = torch.rand(B, T + 1, n, K, generator=g) < 0.6
    avail[..., 1] = True
    filled = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    batch = EpisodeBatch(obs=torch.randn(B, T + 1, n, d, generator=g), state=torch.randn(B, T + 1, S, generator=g),
                         avail=avail, actions=torch.randint(0, K, (B, T, n), generator=g), reward=torch.zeros(B, T),
                         terminated=torch.zeros(B, T), filled=filled)
    got = subspace_softmax_stats(learner, batch, beta)
    with torch.no_grad():
        qs = learner.agent_qs(learner.agent, batch).double()  # (B, T+1, n, K)
    mixer64 = copy.deepcopy(learner.mixer).double()  # the mixer's own forward, in float64
    per_state = []
    for b, t in itertools.product(range(B), range(T)):
        if not filled[b, t]:
            continue
        q, av = qs[b, t], avail[b, t]
        greedy = [max((k for k in range(K) if av[a, k]), key=lambda k: (float(q[a, k]), -k)) for a in range(n)]
        joints = [greedy[:a] + [k] + greedy[a + 1:] for a in range(n) for k in range(K) if av[a, k]]
        with torch.no_grad():
            vals = np.array([float(mixer64(q[torch.arange(n), torch.tensor(u)][None], batch.state[b, t].double()[None]))
                             for u in joints])
        w = np.exp(beta * (vals - vals.max()))
        w /= w.sum()
        per_state.append((vals.max() - vals.min(), w.max(), math.exp(-(w * np.log(w)).sum()), vals.max() - (w * vals).sum()))
    want = np.mean(per_state, axis=0)
    assert got["joint"] == n * K
    for key, v in zip(("spread", "w_max", "effective", "taken_off"), want):
        assert got[key] == pytest.approx(v, rel=1e-5, abs=1e-6), key


def test_k_step_value_and_target_horizon_by_hand():
    assert k_step_value(np.array([2.0]), 0.5, np.array([3]))[0] == pytest.approx(2.0 * (1 - 0.125) / 0.5)
    assert k_step_value(np.array([2.0]), 1.0, np.array([3]))[0] == 6.0
    # 10-step episodes, a target update every 2 episodes, gamma 0.9; test rounds at t_env 20 .. 100
    rows = [{"t_env": t, "episode": t // 10, "test_t_env": t, "test_return_mean": float(t // 10), "q_estimate": 5.0,
             "true_return": 1.0, "true_value": None} for t in range(20, 101, 20)]
    run = Run(dir=Path("x"), env="world", algo="qmix", seed=0, t_max=100,
              config={"gamma": 0.9, "target_update_interval": 2}, rows=rows)
    h = target_horizon(run)
    # second half: t_env 60, 80, 100 -> episodes 6, 8, 10 -> k = 3, 4, 5; r̄ = return / 10
    want = np.mean([(e / 10) * (1 - 0.9 ** (e // 2)) / 0.1 for e in (6, 8, 10)])
    assert h["k_step"] == pytest.approx(want) and h["updates_by_t_max"] == 5
    assert h["q_tot"] == 5.0 and h["cut_return"] == 1.0 and math.isnan(h["continued_value"])
    # a window of steps: t_env 20 and 40 -> episodes 2, 4 -> k = 1, 2
    h = target_horizon(run, 20, 60)
    assert h["k_step"] == pytest.approx(np.mean([(e / 10) * (1 - 0.9 ** (e // 2)) / 0.1 for e in (2, 4)]))
    assert math.isnan(target_horizon(run, 200)["k_step"])  # no test round in the window


def test_reward_blocks():
    r = np.arange(12, dtype=float).reshape(2, 6)  # two episodes of 6 steps, blocks of 2
    np.testing.assert_allclose(reward_blocks(r, 2), [(0 + 1 + 6 + 7) / 4, (2 + 3 + 8 + 9) / 4, (4 + 5 + 10 + 11) / 4])


@pytest.fixture(scope="module")
def trained_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    small = dict(t_max=100, batch_size=2, buffer_size=8, test_interval=50, log_interval=50, test_nepisode=2,
                 true_value_horizon=10, save_interval=100, rnn_hidden_dim=8, mixing_embed_dim=4, hypernet_embed=8,
                 target_update_interval=2, progress=False)
    train(resolve(TrainConfig(env="predator_prey", algo="res_qmix", batch_size_run=2, out=str(root / "pp"), **small)),
          plots=False)
    train(resolve(TrainConfig(env="predator_prey", algo="res_qmix", res_beta=5.0, batch_size_run=2,
                              out=str(root / "pp_sharp"), **small)), plots=False)
    small["true_value_horizon"] = 0
    train(resolve(TrainConfig(env_suite="mpe2", env="covert_communication", algo="qmix", out=str(root / "cc"), **small)),
          plots=False)
    return root


def test_res_analyze_on_a_sweep(trained_runs, capsys):
    assert res_analyze_main([str(trained_runs), "--episodes", "4", "--extra", "50"]) == 0
    out = capsys.readouterr().out
    assert "## Q_tot against the k-step value" in out and "## The softmax over the greedy subspace" in out
    # the two RES-QMIX runs differ in beta: each table names them by arm
    assert "| RES-QMIX [res_beta=0.05] s0 (predator-prey, t_env 100) | restart | team reward per step |" in out
    assert "| RES-QMIX [res_beta=5.0] s0 (predator-prey, t_env 100) | restart | team reward per step |" in out
    assert "| RES-QMIX [res_beta=5.0] s0 (predator-prey, t_env 100) | 5 | 15 |" in out
    assert "| RES-QMIX [res_beta=0.05] s0 (predator-prey, t_env 100) | 2 |" in out  # --horizon: 2 target updates by t_max
    assert "| QMIX s0 (covert communication, t_env 100) | 0.05 | 8 |" in out  # n·K = 2 x 4
    assert "Skipped: " in out and "mpe2 episodes cannot run past their limit" in out


def test_res_analyze_bad_input_is_one_line(tmp_path, capsys):
    assert res_analyze_main([str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.strip() == f"res-analyze: {tmp_path / 'missing'} is not a directory"
    (tmp_path / "empty").mkdir()
    assert res_analyze_main([str(tmp_path / "empty")]) == 2
    assert "empty holds no run directories (config.json)" in capsys.readouterr().err
    (tmp_path / "metrics_only").mkdir()
    (tmp_path / "metrics_only" / "config.json").write_text("{}")
    assert res_analyze_main([str(tmp_path / "metrics_only"), "--softmax"]) == 2
    assert "holds no run directories with a checkpoint" in capsys.readouterr().err
    assert res_analyze_main([str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes must be >= 1" in capsys.readouterr().err


def test_res_analyze_skips_a_run_it_cannot_serve_with_a_line(tmp_path, monkeypatch, capsys):
    """A pettingzoo run whose env module was deleted after training, beside a run directory with
    no metrics: every table names each run it skips, and why; none raises."""
    import sys

    module_dir = tmp_path / "modules"
    module_dir.mkdir()
    (module_dir / "gone_toy_env.py").write_text("from _toy_parallel_env import parallel_env  # noqa: F401\n")
    monkeypatch.syspath_prepend(str(module_dir))
    small = dict(t_max=40, batch_size=2, buffer_size=8, test_interval=20, log_interval=20, test_nepisode=2,
                 save_interval=40, rnn_hidden_dim=8, mixing_embed_dim=4, hypernet_embed=8, target_update_interval=2,
                 progress=False)
    gone = tmp_path / "runs" / "gone"
    train(resolve(TrainConfig(env_suite="pettingzoo", env="gone_toy_env", algo="res_qmix", out=str(gone), **small)),
          plots=False)
    (module_dir / "gone_toy_env.py").unlink()
    monkeypatch.delitem(sys.modules, "gone_toy_env")
    quiet = tmp_path / "runs" / "quiet"
    quiet.mkdir()
    (quiet / "config.json").write_text('{"env": "world", "algo": "qmix", "seed": 1, "t_max": 10}')
    assert res_analyze_main([str(gone), "--softmax", "--continuation", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "No run here could be analysed (1 skipped)." in out
    assert f"Skipped: {gone}: env gone_toy_env: cannot import gone_toy_env (No module named 'gone_toy_env')" in out
    assert out.count("Skipped: ") == 2  # the softmax and the continuation tables
    assert res_analyze_main([str(tmp_path / "runs"), "--horizon"]) == 0
    out = capsys.readouterr().out
    assert "| RES-QMIX s0 (gone_toy_env, t_env 40) |" in out  # metrics only: the horizon table still serves it
    assert f"Skipped: {quiet}: no metrics yet (config.json but no metrics row)" in out
