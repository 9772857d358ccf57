#!/usr/bin/env python
"""One measured res-train interval, in its own process; prints one JSON line (bench/train_speed.py).

    python bench/_train_run.py OUT_DIR EPISODES WARMUP_EPISODES '{"env_suite": "paper", ...}'

Imports whichever res_core is first on sys.path: the working tree's, or (PYTHONPATH) a build of an
older commit, whose TrainConfig knows no env_suite/runner (the settings passed must exist there).
The run first fills the buffer (WARMUP_EPISODES episodes, no updates), then is resumed for
EPISODES more with updates: that resumed call is the measured interval. Reported:

  loop_steps_per_s   res-train's own steps_per_s metric of the interval: env steps over the time
                     from the loop's start to its last log line (the throughput of a long run)
  steps_per_s        env steps over the whole resumed call, including its startup (checkpoint
                     and buffer load, env and opponent construction)
  steps_per_cpu_s    the same over the process CPU time (1 thread: less sensitive to other
                     processes on a shared machine)
  update_ms, rollout_ms_per_episode, rollout_share, update_share, updates_per_episode
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time


def main() -> None:
    out, episodes, warmup, settings = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4])
    import torch

    torch.set_num_threads(1)
    try:
        from res_core.app import TrainConfig, resolve, train
    except ImportError:  # a baseline commit from before the app subpackage
        from res_core.learn.config import TrainConfig, resolve
        from res_core.train import train

    t_warm, t_max = 25 * warmup, 25 * (warmup + episodes)
    cfg = resolve(TrainConfig(env="predator_prey", algo="res_qmix", t_max=t_warm, threads=1, test_nepisode=0,
                              log_interval=t_max, save_interval=10**9, progress=False, epsilon_anneal_time=t_max,
                              out=out, **settings))
    warm = train(cfg, plots=False)
    warm_updates = warm.last_metrics["n_updates"]
    more = dataclasses.replace(cfg, t_max=t_max)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    res = train(more, resume=True, plots=False)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    with open(os.path.join(out, "metrics.jsonl")) as f:
        measured = [json.loads(line) for line in f][-1]  # the resumed call's one line (log_interval = t_max)
    steps = res.t_env - t_warm
    n_episodes = res.episode - warmup
    batch_size_run = getattr(cfg, "batch_size_run", 1)
    n_updates = measured["n_updates"] - warm_updates
    rollout_ms = measured.get("rollout_ms")  # per rollout of batch_size_run episodes (absent in old code)
    update_s = n_updates * measured["update_ms"] / 1000
    print(json.dumps({
        "loop_steps_per_s": measured["steps_per_s"], "steps_per_s": steps / wall, "steps_per_cpu_s": steps / cpu,
        "update_ms": measured["update_ms"],
        "rollout_ms_per_episode": None if rollout_ms is None else rollout_ms / batch_size_run,
        "rollout_share": None if rollout_ms is None else n_episodes / batch_size_run * rollout_ms / 1000 / wall,
        "update_share": update_s / wall, "updates_per_episode": n_updates / n_episodes, "wall_s": wall, "cpu_s": cpu}))


if __name__ == "__main__":
    main()
