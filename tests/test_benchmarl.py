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
from benchmarl.models import GruConfig, LstmConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from res_core.benchmarl import CONFIG_DIR, ResQmixConfig, ResVdnConfig  # noqa: E402
from res_core.torchrl import RESQMixerLoss  # noqa: E402

GAMMA = 0.9
# 2 envs x 10 steps a batch, episodes of 5 steps: every episode ends inside the batch it starts in.
SHORT = dict(max_n_iters=2, max_n_frames=None, off_policy_collected_frames_per_batch=20, off_policy_n_envs_per_worker=2,
             off_policy_n_optimizer_steps=2, off_policy_train_batch_size=8, off_policy_memory_size=1000, evaluation=False,
             render=False, loggers=[], create_json=False, checkpoint_interval=0, gamma=GAMMA)
HYDRA = [f"experiment.{k}={'null' if v is None else '[]' if v == [] else v}" for k, v in SHORT.items()] + ["task.max_steps=5"]


def _experiment(algorithm_config, tmp_path, max_steps=5, model=None, **changes):
    config = ExperimentConfig.get_from_yaml()
    for key, value in {**SHORT, **changes}.items():
        setattr(config, key, value)
    config.save_folder = str(tmp_path)
    task = VmasTask.BALANCE.get_from_yaml()
    task.config["max_steps"] = max_steps
    return Experiment(task=task, algorithm_config=algorithm_config, model_config=model or MlpConfig.get_from_yaml(),
                      seed=0, config=config)


def _check_returns(data):
    """The stored returns against R_t = r_t + gamma (1 - done_t) R_(t+1) over the buffer's flat
    order: it holds whole episodes, env-major and in time order per process_batch call."""
    r, done, ret = (data[k].reshape(-1).double() for k in (("next", "reward"), ("next", "done"), "discounted_return"))
    want, running = torch.zeros_like(r), 0.0
    for t in reversed(range(r.numel())):
        running = float(r[t]) + (0.0 if bool(done[t]) else GAMMA * running)
        want[t] = running
    assert bool(done[-1])
    torch.testing.assert_close(ret, want, rtol=1e-5, atol=1e-5)


def _check_buffer_returns(buffer):
    """Every collected frame is in the buffer (each episode ended), with its exact return."""
    data = buffer[:]
    assert data.numel() == 2 * 20
    _check_returns(data)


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


@pytest.mark.slow
def test_a_restored_experiment_keeps_the_pending_episodes(tmp_path):
    """Checkpointed after one iteration with episodes running (7-step episodes, 10 steps a batch),
    restored by BenchMARL's own reload_from_file: the pending frames come back from the
    checkpoint (read with torch.load(weights_only=True)), truncated at the checkpoint, and the
    restored run's first iteration puts them in the buffer with R over the rewards they collected."""
    config = ResQmixConfig(mixing_embed_dim=8, delay_value=True, loss_function="l2", res_beta=0.05, res_lambda=0.05)
    first = _experiment(config, tmp_path, max_steps=7, max_n_iters=1, checkpoint_interval=20)
    first.run()
    (group,) = first.group_map
    saved = first.algorithm._returns[group]
    assert saved.n_pending == 2 * 3  # each env: steps 7..9 of its second episode
    (checkpoint,) = (first.folder_name / "checkpoints").glob("*.pt")
    on_disk = torch.load(checkpoint, weights_only=True)[f"loss_{group}"]["episode_returns._extra_state"]
    torch.testing.assert_close(on_disk["start"], saved._start, rtol=0, atol=0)
    kept = first.replay_buffers[group][:]
    with pytest.warns(UserWarning, match="6 transitions of episodes running at the checkpoint"):
        restored = Experiment.reload_from_file(str(checkpoint), experiment_patch={"max_n_iters": 2})
    pending = restored.algorithm._returns[group]._pending
    want_done = saved._pending["next", "done"].clone()
    want_done[:, -1] = True  # truncated at the checkpoint
    assert (pending["next", "done"] == want_done).all()
    for key in (("agents", "observation"), ("next", "reward"), ("agents", "action")):
        torch.testing.assert_close(pending[key], saved._pending[key], rtol=0, atol=0)
    rewards = saved._pending["next", "reward"].reshape(2, 3).double()
    restored.run()
    data = restored.replay_buffers[group][:]
    assert data.numel() == 14 + 2 * (3 + 7)  # the restored buffer, then per env its 3 truncated and one new episode
    torch.testing.assert_close(data[:14]["agents", "observation"], kept["agents", "observation"], rtol=0, atol=0)
    for env, at in ((0, 14), (1, 24)):
        got = data[at:at + 3]
        r = rewards[env]
        want = torch.stack([r[0] + GAMMA * r[1] + GAMMA ** 2 * r[2], r[1] + GAMMA * r[2], r[2]])
        torch.testing.assert_close(got["discounted_return"].reshape(-1).double(), want, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(got["agents", "observation"], saved._pending["agents", "observation"][env], rtol=0,
                                   atol=0)
    _check_returns(data)


@pytest.mark.slow
@pytest.mark.parametrize("model_config", [GruConfig, LstmConfig], ids=["gru", "lstm"])
def test_recurrent_models_train_on_whole_rows(model_config, tmp_path):
    """7-step episodes in rows of 10 steps: the rows enter the buffer whole, each transition's R
    exact where its row holds its episode's end (the recursion within the row) and marked
    unknown for the episode running at the row's end; the RES loss ran (fused) on them."""
    model = model_config.get_from_yaml()
    model.hidden_size = 16
    config = ResQmixConfig(mixing_embed_dim=8, delay_value=True, loss_function="l2", res_beta=0.05, res_lambda=0.05)
    experiment = _experiment(config, tmp_path, max_steps=7, model=model)
    experiment.run()
    (group,) = experiment.group_map
    loss = experiment.losses[group]
    assert loss.last_target_info.path == "fused", loss.last_target_info
    data = experiment.replay_buffers[group][:]
    assert tuple(data.batch_size) == (2 * 2, 10)  # 2 iterations of 2 envs' rows
    for row in data.unbind(0):
        r, done = row["next", "reward"].reshape(-1).double(), row["next", "done"].reshape(-1)
        last = int(done.nonzero().max())
        want, running = torch.zeros_like(r), 0.0
        for t in reversed(range(last + 1)):
            running = float(r[t]) + (0.0 if bool(done[t]) else GAMMA * running)
            want[t] = running
        known = row["discounted_return_known"].reshape(-1)
        assert known.tolist() == [t <= last for t in range(10)] and last < 9
        torch.testing.assert_close(row["discounted_return"].reshape(-1).double(), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_a_first_iteration_without_an_episode_end_is_refused_in_one_line(tmp_path):
    # 2 envs x 10 steps a batch and episodes of 50 steps: no transition can enter the buffer in the
    # first iteration, where BenchMARL's own sample() would then fail with an IndexError.
    config = ResQmixConfig(mixing_embed_dim=8, delay_value=True, loss_function="l2", res_beta=0.05, res_lambda=0.05)
    experiment = _experiment(config, tmp_path, max_steps=50)
    with pytest.raises(ValueError, match=r"no episode ended in the first iteration's frames \(2 envs x 10 steps\)"):
        experiment.run()
