"""res_core.benchmarl: a short BenchMARL experiment on VMAS balance through both routes, the
Python one (Experiment(algorithm_config=ResQmixConfig(...))) and hydra's (`algorithm=resqmix`
with the shipped yaml). Checked: the RES loss ran on the fused path, and every transition in the
replay buffer carries the exact discounted return of its episode (recomputed here from the
buffer's own rewards and episode ends)."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

pytest.importorskip("benchmarl")
pytest.importorskip("vmas")

from benchmarl.environments import VmasTask  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from res_core.benchmarl import CONFIG_DIR, ResQmixConfig, ResVdnConfig  # noqa: E402
from res_core.torchrl import RESQMixerLoss  # noqa: E402

GAMMA = 0.9
# 2 envs x 10 steps a batch, episodes of 5 steps: every episode ends inside the batch it starts in.
SHORT = dict(max_n_iters=2, max_n_frames=None, off_policy_collected_frames_per_batch=20, off_policy_n_envs_per_worker=2,
             off_policy_n_optimizer_steps=2, off_policy_train_batch_size=8, off_policy_memory_size=1000, evaluation=False,
             render=False, loggers=[], create_json=False, checkpoint_interval=0, gamma=GAMMA)
HYDRA = [f"experiment.{k}={'null' if v is None else '[]' if v == [] else v}" for k, v in SHORT.items()] + ["task.max_steps=5"]


def _experiment(algorithm_config, tmp_path):
    config = ExperimentConfig.get_from_yaml()
    for key, value in SHORT.items():
        setattr(config, key, value)
    config.save_folder = str(tmp_path)
    task = VmasTask.BALANCE.get_from_yaml()
    task.config["max_steps"] = 5
    return Experiment(task=task, algorithm_config=algorithm_config, model_config=MlpConfig.get_from_yaml(), seed=0,
                      config=config)


def _check_buffer_returns(buffer):
    """The stored returns against R_t = r_t + gamma (1 - done_t) R_(t+1) over each env's episodes:
    the buffer holds whole episodes, env-major and in time order per process_batch call."""
    data = buffer[:]
    r, done, ret = (data[k].reshape(-1).double() for k in (("next", "reward"), ("next", "done"), "discounted_return"))
    want, running = torch.zeros_like(r), 0.0
    for t in reversed(range(r.numel())):
        running = float(r[t]) + (0.0 if bool(done[t]) else GAMMA * running)
        want[t] = running
    assert bool(done[-1]) and r.numel() == 2 * 20  # every collected frame, each episode ended
    torch.testing.assert_close(ret, want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("config", [
    ResQmixConfig(mixing_embed_dim=8, delay_value=True, loss_function="l2", res_beta=0.05, res_lambda=0.05),
    ResVdnConfig(delay_value=True, loss_function="l2", res_beta=0.05, res_lambda=0.05)], ids=["resqmix", "resvdn"])
def test_the_python_route_trains_with_the_res_loss(config, tmp_path):
    experiment = _experiment(config, tmp_path)
    experiment.run()
    (group,) = experiment.group_map
    loss = experiment.losses[group]
    assert isinstance(loss, RESQMixerLoss) and loss.last_target_info.path == "fused", loss.last_target_info
    assert experiment.n_iters_performed == 2
    _check_buffer_returns(experiment.replay_buffers[group])


@pytest.mark.slow
def test_the_hydra_route_runs_algorithm_resqmix(tmp_path):
    code = ("import sys; from res_core.benchmarl import main; sys.argv = ['res_core.benchmarl'] + sys.argv[1:]; main()")
    out = subprocess.run([sys.executable, "-c", code, "algorithm=resqmix", "task=vmas/balance",
                          "algorithm.mixing_embed_dim=8", f"experiment.save_folder={tmp_path}",
                          f"hydra.run.dir={tmp_path}/hydra", *HYDRA], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Algorithm: resqmix, Task: vmas/balance" in out.stdout and "res_beta: 0.05" in out.stdout, out.stdout[-2000:]


def test_the_shipped_yaml_loads_into_the_config():
    config = ResQmixConfig.get_from_yaml()
    assert (config.res_beta, config.res_lambda, config.mixing_embed_dim, config.target) == (0.05, 0.05, 32, "res")
    assert (CONFIG_DIR / "algorithm" / "resvdn.yaml").is_file() and ResVdnConfig.get_from_yaml().res_lambda == 0.05
    from benchmarl.algorithms import algorithm_config_registry

    assert algorithm_config_registry["resqmix"] is ResQmixConfig and algorithm_config_registry["resvdn"] is ResVdnConfig
