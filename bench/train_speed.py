#!/usr/bin/env python
"""End-to-end training speed of res-train: environment steps per second, side by side in one run.

    python bench/train_speed.py                      # 3 interleaved rounds, 96 measured episodes each
    python bench/train_speed.py --quick              # 1 round, 48 episodes
    python bench/train_speed.py --baseline-ref REF   # and the same paper run on commit REF, side by side
    python bench/train_speed.py --baseline-ref f78be1e --baseline-settings '{}'   # the mpe2-only code of long ago
    python bench/train_speed.py --profile smax:3m    # only the learner-update profile, on SMAX 3m episodes

Setting: predator_prey, res_qmix, 1 thread (torch and res_core), batch_size 32, no test rounds
during the measured interval. Variants (each a full res-train run, in its own process):

  * baseline (REF)      ``--baseline-ref``: commit REF's code with ``--baseline-settings`` (default:
                        the paper, episode N=8 variant's); a checkout of REF with its own Rust
                        extension, built once into target/baseline/REF (cargo, ~3 min)
  * mpe2                env_suite=mpe2: one copy of the mpe2 task, scripted prey
  * paper, episode N=8  env_suite=paper, 8 episodes in lockstep, MADDPG prey, one update per episode
                        (the paper's update-to-data ratio)
  * paper, episode N=1  the same, one episode at a time (the lockstep's own gain)
  * paper, parallel N=8 PyMARL's parallel runner: one update per 8 episodes

Each run (bench/_train_run.py) first fills the buffer with 32 episodes (no updates), then is
resumed for the measured interval of ``--episodes`` episodes with updates. The headline figure is
res-train's own steps/s over that interval's training loop (what a long run sustains); the wall
time of the whole resumed call (with its startup: checkpoint, buffer and opponent loading) and the
process CPU time are reported beside it, with the share of the wall time spent in rollouts (env +
opponents + acting: rollout_ms) and in learner updates (update_ms). Rounds rotate the variant
order; medians over rounds.

Part 2 profiles one learner update at B = 32 (paper predator_prey shapes): cProfile by learner
stage and torch.profiler's top operators. Part 3 times one greedy test round (16 episodes) with and
without the true_value continuation (458 steps past the limit).

Writes bench/train_speed.json.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from res_core.app.config import TrainConfig, resolve  # noqa: E402
from res_core.app.learner import Learner  # noqa: E402

from _baseline import build_checkout  # noqa: E402
from _timing import machine_info, print_table, set_threads, write_json  # noqa: E402

ENV, ALGO, WARMUP_EPISODES = "predator_prey", "res_qmix", 32
HEADLINE = "paper, episode N=8"
VARIANTS = {
    "mpe2": dict(env_suite="mpe2"),
    HEADLINE: dict(env_suite="paper", runner="episode", batch_size_run=8),
    "paper, episode N=1": dict(env_suite="paper", runner="episode", batch_size_run=1),
    "paper, parallel N=8": dict(env_suite="paper", runner="parallel", batch_size_run=8),
}


def run_variant(name: str, settings: dict, episodes: int, tmp: str, round_index: int, python_dir: str | None) -> dict:
    """One measured interval of variant ``name`` in a fresh process (bench/_train_run.py)."""
    env = dict(os.environ)
    if python_dir is not None:
        env["PYTHONPATH"] = python_dir  # that commit's res_core, not the installed one
    out = os.path.join(tmp, f"{name.replace(' ', '_').replace(',', '').replace('(', '').replace(')', '')}-r{round_index}")
    proc = subprocess.run([sys.executable, os.path.join(HERE, "_train_run.py"), out, str(episodes),
                           str(WARMUP_EPISODES), json.dumps(settings)],
                          env=env, capture_output=True, text=True, cwd=tmp)
    if proc.returncode != 0:
        raise RuntimeError(f"{name}: bench/_train_run.py failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def profile_update(n_updates: int, suite: str = "paper", env_name: str = ENV) -> dict:
    """cProfile of Learner.train at B = 32 on episodes of ``env_name`` (default: paper predator_prey),
    by stage; torch.profiler top ops. The batch: 32 episodes collected with epsilon 0.5 (smax: its
    time axis cut to the longest episode, as the buffer's sample does)."""
    from res_core.app.collect import collect
    from res_core.app.config import env_options
    from res_core.app.controller import Controller
    from res_core.app.envs import make_team_env
    from res_core.app.loop import keep_freed_memory

    set_threads(1)
    keep_freed_memory()  # as res-train runs its updates
    cfg = resolve(TrainConfig(env_suite=suite, env=env_name, algo=ALGO, out="unused", threads=1))
    env = make_team_env(env_options(cfg), 32)
    info = env.info
    torch.manual_seed(0)
    learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
    batch = collect(env, Controller(learner.agent, 32), np.arange(32), explore_seeds=np.arange(32), epsilon=0.5).batch
    batch = batch.truncate(batch.max_filled())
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
              ("flat_rmsprop.py", "clip_grad_norm_"): "clip_grad_norm_ (flat buffer)",
              ("flat_rmsprop.py", "step"): "optimiser.step (RMSprop, flat buffer)"}
    for (file, line, func), (cc, nc, tt, ct, callers) in stats.stats.items():
        for (wf, wfunc), label in wanted.items():
            if file.endswith(wf) and func == wfunc:
                per_call[label] = max(per_call.get(label, 0.0), ct / n_updates)
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as tp:
        for _ in range(5):
            learner.train(batch, episode=0)
    table = tp.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
    return {"env": f"{suite}:{env_name}", "batch_shape": list(batch.obs.shape),
            "update_ms_median": 1000 * statistics.median(times), "stages_ms": {k: 1000 * v for k, v in per_call.items()},
            "torch_profiler_top": table}


def profile_only(spec: str, n_updates: int) -> None:
    """--profile SUITE:ENV: only the learner-update profile on that env; bench/train_speed_<env>.json."""
    suite, _, env_name = spec.partition(":")
    prof = profile_update(n_updates, suite, env_name)
    print(f"learner update at B = 32 ({spec}, batch obs {tuple(prof['batch_shape'])}): median "
          f"{prof['update_ms_median']:.1f} ms; cumulative time per update by stage (cProfile):\n")
    print_table(["stage", "ms per update"], [[k, f"{v:.2f}"] for k, v in prof["stages_ms"].items()])
    print("\ntorch.profiler, 5 updates, top operators by self CPU time:\n")
    print(prof["torch_profiler_top"])
    write_json(os.path.join(HERE, f"train_speed_{env_name}.json"), {"machine": machine_info(), "update_profile": prof})


def time_test_round(rounds: int) -> dict:
    from res_core.app.envs import EnvOptions, make_team_env
    from res_core.app.evaluate import evaluate
    from res_core.app.seeding import eval_episode_seeds

    set_threads(1)
    out = {}
    for horizon in (0, 458):
        cfg = resolve(TrainConfig(env=ENV, algo=ALGO, out="unused", threads=1, true_value_horizon=horizon))
        env = make_team_env(EnvOptions("paper", ENV, "maddpg"), cfg.test_nepisode, horizon=25 + horizon)
        info = env.info
        torch.manual_seed(0)
        learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
        ts = []
        for r in range(rounds):
            t0 = time.perf_counter()
            evaluate(env, learner, eval_episode_seeds(cfg.seed, r, cfg.test_nepisode), continue_steps=horizon,
                     restart_every=25)
            ts.append(time.perf_counter() - t0)
        out[f"H={horizon}"] = 1000 * statistics.median(ts)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None, help="measured episodes per run (after the 32 warm-up ones)")
    p.add_argument("--baseline-ref", default=None, help="a commit to run beside this code (built once)")
    p.add_argument("--baseline-settings", default=None,
                   help=f"res-train settings (JSON) of the baseline run (default: the {HEADLINE!r} variant's)")
    p.add_argument("--profile", metavar="SUITE:ENV", default=None,
                   help="only profile one learner update on that env (e.g. smax:3m), writing bench/train_speed_ENV.json")
    args = p.parse_args()
    if args.profile:
        return profile_only(args.profile, 20 if args.quick else 50)
    rounds = args.rounds or (1 if args.quick else 3)
    episodes = args.episodes or (48 if args.quick else 96)
    set_threads(1)
    variants = {n: (s, None) for n, s in VARIANTS.items()}  # name -> (settings, python dir: None = installed)
    baseline = None
    if args.baseline_ref:
        baseline = f"baseline ({args.baseline_ref[:12]})"
        settings = json.loads(args.baseline_settings) if args.baseline_settings else VARIANTS[HEADLINE]
        variants = {baseline: (settings, build_checkout(args.baseline_ref)), **variants}
    names = list(variants)
    results: dict[str, list[dict]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            order = names[r % len(names):] + names[:r % len(names)]
            for name in order:
                settings, python_dir = variants[name]
                results[name].append(run_variant(name, settings, episodes, tmp, r, python_dir))
                print(f"round {r} {name}: {results[name][-1]['loop_steps_per_s']:.0f} steps/s", file=sys.stderr)

    def median(rs: list[dict], key: str):
        values = [x[key] for x in rs if x[key] is not None]
        return statistics.median(values) if values else None

    med = {n: {k: median(rs, k) for k in rs[0]} for n, rs in results.items()}
    # per round, each variant over the baseline timed beside it: the ratio the noise hits least
    ratios = {b: {n: statistics.median(x["loop_steps_per_s"] / y["loop_steps_per_s"] for x, y in zip(rs, results[b]))
                  for n, rs in results.items()} for b in (baseline, "mpe2") if b in results}
    pct = lambda v: "-" if v is None else f"{100 * v:.0f} %"  # noqa: E731
    ms = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    rows = [[n, f"{m['loop_steps_per_s']:.0f}", *(f"{ratios[b][n]:.1f}x" for b in ratios), f"{m['steps_per_s']:.0f}",
             f"{m['steps_per_cpu_s']:.0f}", f"{m['updates_per_episode']:.3f}", ms(m["rollout_ms_per_episode"]),
             ms(m["update_ms"]), pct(m["rollout_share"]), pct(m["update_share"])] for n, m in med.items()]
    print(f"\nres-train, {ENV}, {ALGO}, 1 thread, batch_size 32; {episodes} measured episodes after {WARMUP_EPISODES} "
          f"warm-up ones; median of {rounds} round(s); loadavg {os.getloadavg()[0]:.1f}\n")
    print_table(["variant", "steps/s (loop)", *(f"vs {b}" for b in ratios), "steps/s (call)", "steps per CPU s",
                 "updates/episode", "rollout ms/episode", "update ms", "rollouts", "updates"], rows)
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
                                                "warmup_episodes": WARMUP_EPISODES, "baseline_ref": args.baseline_ref,
                                                "baseline_settings": variants[baseline][0] if baseline else None},
        "runs": results, "median": med, "loop_speedup_per_round": ratios, "update_profile": prof, "test_round_ms": test})


if __name__ == "__main__":
    main()
