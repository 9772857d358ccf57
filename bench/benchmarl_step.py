#!/usr/bin/env python
"""One BenchMARL optimizer step, QMIX against RES-QMIX (and VDN against RES-VDN), side by side.

    python bench/benchmarl_step.py            # VMAS balance, n = 4 agents, batch 128, 1 thread

Each algorithm gets its own BenchMARL Experiment on VMAS balance (BenchMARL's default experiment
and MLP model, one short collection to fill the replay buffer); then one optimizer step, as
BenchMARL's own loop does it through the experiment's public objects (sample a batch of 128, the
loss, backward, gradient-norm clip, Adam, soft target update), is timed for every algorithm,
interleaved in rounds (bench/_timing.py), medians. Arms: BenchMARL's Qmix / Vdn (TorchRL's
QMixerLoss: target-network argmax), ResQmix / ResVdn with target="max" and res_lambda=0 (the
double-Q max target: the fair QMIX arm), and ResQmix / ResVdn (RES, beta 0.05, lambda 0.05).
Prints a table and writes bench/benchmarl_step.json.
"""

from __future__ import annotations

import os
import sys
import tempfile
import warnings

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _timing import fmt_ratio, fmt_time, machine_info, print_table, set_threads, time_row, write_json  # noqa: E402

warnings.filterwarnings("ignore")


def make_experiment(algorithm_config, folder):
    from benchmarl.environments import VmasTask
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    config = ExperimentConfig.get_from_yaml()
    for key, value in dict(max_n_iters=1, max_n_frames=None, off_policy_collected_frames_per_batch=2000,
                           off_policy_n_envs_per_worker=10, off_policy_n_optimizer_steps=1, evaluation=False,
                           render=False, loggers=[], create_json=False, checkpoint_interval=0,
                           save_folder=folder).items():
        setattr(config, key, value)
    experiment = Experiment(task=VmasTask.BALANCE.get_from_yaml(), algorithm_config=algorithm_config,
                            model_config=MlpConfig.get_from_yaml(), seed=0, config=config)
    experiment.run()  # one collection: the replay buffer holds its frames
    return experiment


def optimizer_step(experiment):
    """One step as BenchMARL's Experiment._optimizer_loop takes it, through public attributes."""
    (group,) = experiment.group_map
    data = experiment.replay_buffers[group].sample()
    loss = experiment.losses[group](data)["loss"]
    optimizer = experiment.optimizers[group]["loss"]
    loss.backward()
    params = [p for g in optimizer.param_groups for p in g["params"]]
    torch.nn.utils.clip_grad_norm_(params, experiment.config.clip_grad_val)
    optimizer.step()
    optimizer.zero_grad()
    experiment.target_updaters[group].step()
    return float(loss)


def main() -> None:
    from benchmarl.algorithms import QmixConfig, VdnConfig

    from res_core.benchmarl import ResQmixConfig, ResVdnConfig

    set_threads(1)
    qmix = QmixConfig.get_from_yaml()
    vdn = VdnConfig.get_from_yaml()
    fields = lambda c: {k: getattr(c, k) for k in c.__dataclass_fields__}  # noqa: E731
    arms = {
        "QMIX (BenchMARL)": qmix,
        "QMIX double-Q max": ResQmixConfig(**fields(qmix), res_beta=None, res_lambda=0.0, target="max"),
        "RES-QMIX": ResQmixConfig(**fields(qmix), res_beta=0.05, res_lambda=0.05),
        "VDN (BenchMARL)": vdn,
        "VDN double-Q max": ResVdnConfig(**fields(vdn), res_beta=None, res_lambda=0.0, target="max"),
        "RES-VDN": ResVdnConfig(**fields(vdn), res_beta=0.05, res_lambda=0.05),
    }
    with tempfile.TemporaryDirectory() as folder:
        experiments = {name: make_experiment(config, folder) for name, config in arms.items()}
        timings = time_row({name: (lambda e=e: optimizer_step(e)) for name, e in experiments.items()},
                           rounds=30, budget_s=60.0)
    base = {"QMIX": timings["QMIX (BenchMARL)"].median, "VDN": timings["VDN (BenchMARL)"].median}
    fair = {"QMIX": timings["QMIX double-Q max"].median, "VDN": timings["VDN double-Q max"].median}
    rows = []
    for name, t in timings.items():
        family = "VDN" if "VDN" in name else "QMIX"
        rows.append([name, fmt_time(min(t.samples) if t.samples else None), fmt_time(t.median),
                     fmt_ratio(t.median / base[family]), fmt_ratio(t.median / fair[family])])
    print_table(["arm (VMAS balance, n=4, batch 128)", "min", "median", "x BenchMARL's", "x double-Q max"], rows)
    write_json(os.path.join(HERE, "benchmarl_step.json"),
               {"machine": machine_info(), "threads": 1, "timings": {k: t.as_dict() for k, t in timings.items()}})


if __name__ == "__main__":
    main()
