#!/usr/bin/env python
"""End-to-end training speed of res-train: environment steps per second, side by side in one process.

    python bench/train_speed.py            # 3 interleaved rounds, 96 measured episodes each (~3 min)
    python bench/train_speed.py --quick    # 1 round, 48 episodes

Setting: predator_prey, res_qmix, 1 thread (torch and res_core), batch_size 32, no test rounds
during the measured interval. Variants (each a full res_core.train.train run):

  * mpe2 (today)        env_suite=mpe2, one environment, scripted prey, one update per episode
  * paper, episode N=8  env_suite=paper, 8 episodes in lockstep, MADDPG prey, one update per episode
                        (the paper's update-to-data ratio)
  * paper, episode N=1  the same, one episode at a time (the lockstep's own gain)
  * paper, parallel N=8 PyMARL's parallel runner: one update per 8 episodes

Each run first fills the buffer with 32 episodes (no updates), then is resumed for the measured
interval of ``--episodes`` episodes with updates: steps/s from the
resumed call's wall-clock and process CPU time, and the share of its wall time spent in rollouts
(env + opponents + acting: rollout_ms) and in learner updates (update_ms). Rounds rotate the variant
order; medians over rounds.

Part 2 profiles one learner update at B = 32 (paper predator_prey shapes): cProfile by learner
stage and torch.profiler's top operators. Part 3 times one greedy test round (16 episodes) with and
without the true_value continuation (458 steps past the limit).

Writes bench/train_speed.json.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import os
import pstats
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import res_core  # noqa: E402
from res_core.learn.config import TrainConfig, resolve  # noqa: E402
from res_core.learn.learner import Learner  # noqa: E402
from res_core.train import train  # noqa: E402

from _timing import machine_info, print_table, set_threads, write_json  # noqa: E402

ENV, ALGO, WARMUP_EPISODES = "predator_prey", "res_qmix", 32
VARIANTS = {
    "mpe2 (today)": dict(env_suite="mpe2"),
    "paper, episode N=8": dict(env_suite="paper", runner="episode", batch_size_run=8),
    "paper, episode N=1": dict(env_suite="paper", runner="episode", batch_size_run=1),
    "paper, parallel N=8": dict(env_suite="paper", runner="parallel", batch_size_run=8),
}


def run_variant(name: str, episodes: int, tmp: str, round_index: int) -> dict:
    """Fill the buffer (a run to 32 episodes, no updates), then resume it for ``episodes`` more:
    that resumed call is the measured interval, timed in wall-clock and in process CPU seconds (one
    thread: robust to other processes on a shared machine)."""
    settings = VARIANTS[name]
    t_warm, t_max = 25 * WARMUP_EPISODES, 25 * (WARMUP_EPISODES + episodes)
    cfg = resolve(TrainConfig(env=ENV, algo=ALGO, t_max=t_warm, threads=1, test_nepisode=0, log_interval=t_max,
                              save_interval=10**9, progress=False, epsilon_anneal_time=t_max,
                              out=os.path.join(tmp, f"{name.replace(' ', '_').replace(',', '')}-r{round_index}"), **settings))
    warm = train(cfg, plots=False)
    warm_updates = warm.last_metrics["n_updates"]  # the update at episode 32 (the buffer just filled)
    more = dataclasses.replace(cfg, t_max=t_max)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    res = train(more, resume=True, plots=False)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    rows = [json.loads(line) for line in open(os.path.join(cfg.out, "metrics.jsonl"))]
    measured = rows[-1]  # the resumed call's one line (log_interval = t_max)
    steps = res.t_env - t_warm
    n_episodes = res.episode - WARMUP_EPISODES
    n_rollouts = n_episodes / cfg.batch_size_run
    n_updates = measured["n_updates"] - warm_updates
    rollout_s = n_rollouts * measured["rollout_ms"] / 1000
    update_s = n_updates * measured["update_ms"] / 1000  # update_ms: the mean over the resumed call's updates
    return {"steps_per_s": steps / wall, "steps_per_cpu_s": steps / cpu, "rollout_share": rollout_s / wall,
            "update_share": update_s / wall, "update_ms": measured["update_ms"],
            "rollout_ms_per_episode": measured["rollout_ms"] / cfg.batch_size_run,
            "updates_per_episode": n_updates / n_episodes, "wall_s": wall, "cpu_s": cpu}


def profile_update(n_updates: int) -> dict:
    """cProfile of Learner.train at B = 32 on paper predator_prey episodes, by stage; torch.profiler top ops."""
    from res_core.envs.paper import PaperVecEnv, make_paper_opponent, world_actions
    from res_core.train import run_paper_episodes

    set_threads(1)
    cfg = resolve(TrainConfig(env=ENV, algo=ALGO, out="unused", threads=1))
    env = PaperVecEnv(ENV, 32)
    info = env.info
    torch.manual_seed(0)
    learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
    batch = run_paper_episodes(env, learner.agent, make_paper_opponent(ENV, "maddpg"),
                               lambda a, o: world_actions(ENV, a, o, action_order="by_role"),
                               env_seeds=np.arange(32), opponent_seeds=np.arange(32), explore_seeds=np.arange(32),
                               n_steps=25, epsilon=0.5).batch  # (32, 26, ...)
    for _ in range(5):
        learner.train(batch, episode=0)
    times = []
    for _ in range(n_updates):
        t0 = time.perf_counter()
        learner.train(batch, episode=0)
        times.append(time.perf_counter() - t0)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(n_updates):
        learner.train(batch, episode=0)
    prof.disable()
    stats = pstats.Stats(prof)
    per_call = {}
    wanted = {("learner.py", "agent_qs"): "agent_qs (DRQN over the batch; x2: current + target)",
              ("learner.py", "chosen_q_tot"): "chosen_q_tot (gather + mixer forward)",
              ("learner.py", "target_values"): "target_values (res_core subspace target)",
              ("learner.py", "loss"): "loss (all forward work)",
              ("_tensor.py", "backward"): "backward",
              ("clip_grad.py", "clip_grad_norm_"): "clip_grad_norm_",
              ("optimizer.py", "wrapper"): "optimiser.step (RMSprop)"}
    for (file, line, func), (cc, nc, tt, ct, callers) in stats.stats.items():
        for (wf, wfunc), label in wanted.items():
            if file.endswith(wf) and func == wfunc:
                per_call[label] = max(per_call.get(label, 0.0), ct / n_updates)
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as tp:
        for _ in range(5):
            learner.train(batch, episode=0)
    table = tp.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
    return {"update_ms_median": 1000 * statistics.median(times), "stages_ms": {k: 1000 * v for k, v in per_call.items()},
            "torch_profiler_top": table}


def time_test_round(rounds: int) -> dict:
    from res_core.envs.paper import PaperVecEnv, make_paper_opponent, world_actions
    from res_core.train import run_paper_test_round

    set_threads(1)
    out = {}
    for horizon in (0, 458):
        cfg = resolve(TrainConfig(env=ENV, algo=ALGO, out="unused", threads=1, true_value_horizon=horizon))
        env = PaperVecEnv(ENV, cfg.test_nepisode, episode_limit=None if horizon else 25)
        info = env.info
        torch.manual_seed(0)
        learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
        opp = make_paper_opponent(ENV, "maddpg")
        tw = lambda a, o: world_actions(ENV, a, o, action_order="by_role")  # noqa: E731
        ts = []
        for r in range(rounds):
            t0 = time.perf_counter()
            run_paper_test_round(cfg, env, learner, opp, tw, r, 25, horizon)
            ts.append(time.perf_counter() - t0)
        out[f"H={horizon}"] = 1000 * statistics.median(ts)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None, help="measured episodes per run (after the 32 warm-up ones)")
    args = p.parse_args()
    rounds = args.rounds or (1 if args.quick else 3)
    episodes = args.episodes or (48 if args.quick else 96)
    set_threads(1)
    names = list(VARIANTS)
    results: dict[str, list[dict]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            order = names[r % len(names):] + names[:r % len(names)]
            for name in order:
                results[name].append(run_variant(name, episodes, tmp, r))
                print(f"round {r} {name}: {results[name][-1]['steps_per_s']:.0f} steps/s", file=sys.stderr)
    med = {n: {k: statistics.median(x[k] for x in rs) for k in rs[0]} for n, rs in results.items()}
    base = med["mpe2 (today)"]["steps_per_s"]
    base_cpu = med["mpe2 (today)"]["steps_per_cpu_s"]
    rows = [[n, f"{m['steps_per_s']:.0f}", f"{m['steps_per_s'] / base:.1f}x", f"{m['steps_per_cpu_s']:.0f}",
             f"{m['steps_per_cpu_s'] / base_cpu:.1f}x", f"{m['updates_per_episode']:.3f}",
             f"{m['rollout_ms_per_episode']:.1f}", f"{m['update_ms']:.1f}" if m["update_ms"] else "-",
             f"{100 * m['rollout_share']:.0f} %", f"{100 * m['update_share']:.0f} %"] for n, m in med.items()]
    print(f"\nres-train, {ENV}, {ALGO}, 1 thread, batch_size 32; {episodes} measured episodes after {WARMUP_EPISODES} "
          f"warm-up ones; median of {rounds} round(s)\n")
    print_table(["variant", "env steps/s (wall)", "vs today", "steps per CPU s", "vs today", "updates/episode", "rollout ms/episode", "update ms",
                 "rollouts", "updates"], rows)
    prof = profile_update(20 if args.quick else 50)
    print(f"\nlearner update at B = 32 (paper predator_prey): median {prof['update_ms_median']:.1f} ms; "
          "cumulative time per update by stage (cProfile):\n")
    print_table(["stage", "ms per update"], [[k, f"{v:.2f}"] for k, v in prof["stages_ms"].items()])
    print("\ntorch.profiler, 5 updates, top operators by self CPU time:\n")
    print(prof["torch_profiler_top"])
    test = time_test_round(3 if args.quick else 5)
    print("\none greedy test round of 16 episodes (ms): " + ", ".join(f"{k}: {v:.0f}" for k, v in test.items()))
    write_json(os.path.join(HERE, "train_speed.json"), {
        "machine": machine_info(), "settings": {"env": ENV, "algo": ALGO, "rounds": rounds, "episodes": episodes,
                                                "warmup_episodes": WARMUP_EPISODES},
        "runs": results, "median": med, "update_profile": prof, "test_round_ms": test})


if __name__ == "__main__":
    main()
