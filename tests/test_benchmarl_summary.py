"""docs/results/benchmarl/summary.py reads what BenchMARL really writes: a short experiment with
evaluation on, its marl-eval json read by the script, against the independent mean BenchMARL's
csv logger writes for each evaluation (eval/reward/episode_reward_mean)."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("benchmarl")
pytest.importorskip("vmas")

from benchmarl.environments import VmasTask  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from res_core.benchmarl import ResQmixConfig  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "results" / "benchmarl" / "summary.py"


def _summary_module():
    spec = importlib.util.spec_from_file_location("benchmarl_summary", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _short_run(run_dir: Path) -> None:
    """3 iterations of 20 frames, evaluated after each (BenchMARL also evaluates after the first)."""
    config = ExperimentConfig.get_from_yaml()
    for key, value in dict(max_n_iters=3, max_n_frames=None, off_policy_collected_frames_per_batch=20,
                           off_policy_n_envs_per_worker=2, off_policy_n_optimizer_steps=2,
                           off_policy_train_batch_size=8, off_policy_memory_size=1000, evaluation=True,
                           evaluation_interval=20, evaluation_episodes=2, render=False, loggers=["csv"],
                           create_json=True, checkpoint_interval=0).items():
        setattr(config, key, value)
    run_dir.mkdir()
    config.save_folder = str(run_dir)
    task = VmasTask.BALANCE.get_from_yaml()
    task.config["max_steps"] = 5
    algorithm = ResQmixConfig(mixing_embed_dim=8, delay_value=True, loss_function="l2", res_beta=0.05,
                              res_lambda=0.05)
    Experiment(task=task, algorithm_config=algorithm, model_config=MlpConfig.get_from_yaml(), seed=0,
               config=config).run()


@pytest.mark.slow
def test_the_summary_reads_benchmarl_s_own_evaluation_log(tmp_path):
    summary = _summary_module()
    run_dir = tmp_path / "balance-res_qmix-s0"
    _short_run(run_dir)
    frames, returns = summary.read_run(run_dir)
    (csv,) = run_dir.glob("**/scalars/eval_reward_episode_reward_mean.csv")
    logged = np.loadtxt(csv, delimiter=",", ndmin=2)[:, 1]  # (E,): BenchMARL's own mean per evaluation
    np.testing.assert_array_equal(frames, [20, 40, 60])
    np.testing.assert_allclose(returns, logged, rtol=1e-6)
    # BenchMARL logs every entry of the loss's output: the bias against the batch's return too.
    (bias_csv,) = run_dir.glob("**/scalars/train_agents_q_tot_minus_return_mean.csv")
    assert np.isfinite(np.loadtxt(bias_csv, delimiter=",", ndmin=2)[:, 1]).all()
    # The run is only summarized once run.py marks it finished; then every evaluation counts.
    assert summary.collect(tmp_path) == {}
    (run_dir / "done.json").write_text(json.dumps({"max_n_frames": 60}))
    (collected,) = summary.collect(tmp_path)["res_qmix"].values()
    np.testing.assert_array_equal(collected.eval_return, returns)
    # Q_tot comes per iteration, at the frames each iteration ends on.
    np.testing.assert_array_equal(collected.iter_frames, [20, 40, 60])
    assert collected.q_tot.shape == (3,) and np.isfinite(collected.q_tot).all()
    # By fifth of 60 frames, [0, 12), [12, 24), ...: the evaluation at 20 frames is the second's.
    assert summary.fifth_mean(frames, returns, 12, 24) == returns[0]
    assert np.isnan(summary.fifth_mean(frames, returns, 0, 12))
