#!/usr/bin/env python
"""Learner-update benchmarks: what RES costs inside training.

    python bench/update.py           # one update at MPE size + short end-to-end runs (a few minutes)
    python bench/update.py --quick   # fewer rounds, shorter runs (~1 min)

Part 1, one full learner update (res_core.app.learner.Learner.train: DRQN forward of the current and
the target network over the batch, mixing, target, loss, backward, RMSprop step) on a batch of
B=32 predator_prey episodes (T=25, n=3 predators, K=5), for
  * qmix                  the double-Q max target,
  * res_qmix (rust)       the fused Rust kernel (backend="rust"),
  * res_qmix (eager)      the pure-PyTorch reference (backend="torch"),
  * res_qmix (authors)    the RES authors' loop structure: for each agent and action a full mixer
                          call, hypernetworks included (2·n·K mixer calls per update),
interleaved in one process, medians; plus the target computation alone for each.

Part 2, end-to-end env steps per second of res-train (res_core.app.loop.train) on predator_prey for a
short fixed budget with each of those targets (the authors' variant passes its Learner subclass
as `learner_cls`).

Prints tables and writes bench/update.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import res_core  # noqa: E402
from res_core.app import train  # noqa: E402
from res_core.app.envs import EnvOptions, make_team_env  # noqa: E402
from res_core.app.buffer import EpisodeBatch  # noqa: E402
from res_core.app.config import TrainConfig, resolve  # noqa: E402
from res_core.app.learner import Learner  # noqa: E402

from _timing import fmt_ratio, fmt_time, machine_info, print_table, set_threads, time_row, write_json  # noqa: E402

ENV = "predator_prey"


class AuthorsLoopLearner(Learner):
    """The RES target as the authors' learner builds it (same numbers as the fused kernel with
    dedup=False): for every agent i and action j, the joint action "greedy for everyone, j for
    agent i", its utilities gathered and a full mixer call on it (hypernetworks included), for the
    selecting and the target mixer; then a masked softmax over the n·K entries."""

    @torch.no_grad()
    def target_values(self, batch, agent_qs, target_agent_qs, mix_weights=None):
        cfg = self.cfg  # mix_weights (the base class's shared hypernet pass) unused: the authors recompute
        if cfg.target != "subspace" or cfg.mixer != "qmix":
            return super().target_values(batch, agent_qs, target_agent_qs, mix_weights=mix_weights)
        next_qs, next_tqs = agent_qs[:, 1:].detach(), target_agent_qs[:, 1:]  # (B, T, n, K)
        avail, states = batch.avail[:, 1:], batch.state[:, 1:]  # (B, T, n, K), (B, T, sd)
        select_qs = next_qs if cfg.double_q else next_tqs
        select_mixer = self.mixer if cfg.double_q else self.target_mixer
        greedy = select_qs.masked_fill(~avail, -9999999.0).argmax(dim=3, keepdim=True)  # (B, T, n, 1)
        logits, values = [], []
        for i in range(self.n_agents):
            for j in range(self.n_actions):
                actions = greedy.clone()
                actions[:, :, i] = j
                logits.append(select_mixer(torch.gather(select_qs, 3, actions).squeeze(3), states))  # (B, T)
                values.append(self.target_mixer(torch.gather(next_tqs, 3, actions).squeeze(3), states))
        z = cfg.res_beta * torch.stack(logits, dim=-1)  # (B, T, n·K)
        z = z.masked_fill(~avail.reshape(*z.shape), float("-inf"))
        return (torch.softmax(z, dim=-1) * torch.stack(values, dim=-1)).sum(-1)  # (B, T)


VARIANTS = {
    # name: (algo preset, backend, learner class)
    "qmix": ("qmix", "rust", Learner),
    "res_qmix (rust kernel)": ("res_qmix", "rust", Learner),
    "res_qmix (eager reference)": ("res_qmix", "torch", Learner),
    "res_qmix (authors loop)": ("res_qmix", "rust", AuthorsLoopLearner),
}


def config(algo: str, backend: str, threads: int, **kw) -> TrainConfig:
    return resolve(TrainConfig(env=ENV, algo=algo, backend=backend, threads=threads, progress=False, **kw))


def random_batch(info, batch_size: int, seed: int = 0) -> EpisodeBatch:
    """A batch of full-length predator_prey-shaped episodes (MPE episodes always run 25 steps)."""
    g = torch.Generator().manual_seed(seed)
    B, T, n, K = batch_size, info.episode_limit, info.n_agents, info.n_actions
    return EpisodeBatch(
        obs=torch.randn(B, T + 1, n, info.obs_dim, generator=g),
        state=torch.randn(B, T + 1, info.state_dim, generator=g),
        avail=torch.ones(B, T + 1, n, K, dtype=torch.bool),
        actions=torch.randint(0, K, (B, T, n), generator=g),
        reward=torch.randn(B, T, generator=g),
        terminated=torch.zeros(B, T),
        filled=torch.ones(B, T),
    )


def update_rows(threads: int, rounds: int, budget: float) -> tuple[list, dict]:
    set_threads(threads)
    info = make_team_env(EnvOptions("mpe2", ENV, "scripted"), 1).info
    learners, batch = {}, None
    for name, (algo, backend, cls) in VARIANTS.items():
        cfg = config(algo, backend, threads)
        torch.manual_seed(0)  # the same initial networks for every variant
        learners[name] = cls(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
        batch = batch or random_batch(info, cfg.batch_size)
    # the three RES targets agree (a benchmark of different numbers would be worthless)
    with torch.no_grad():
        ref_l = learners["res_qmix (rust kernel)"]
        qs, tqs = ref_l.agent_qs(ref_l.agent, batch), ref_l.agent_qs(ref_l.target_agent, batch)
        want = ref_l.target_values(batch, qs, tqs)
        agree = {}
        for name in ("res_qmix (eager reference)", "res_qmix (authors loop)"):
            got = learners[name].target_values(batch, qs, tqs)
            agree[name] = float(((got - want).abs() / (1 + want.abs())).max())

    def update(l):
        return lambda: l.train(batch, episode=0)

    def target_only(l):
        return lambda: l.target_values(batch, qs, tqs)

    full = time_row({k: update(v) for k, v in learners.items()}, min_sample_s=0.02, rounds=rounds, budget_s=budget)
    tgt = time_row({k: target_only(v) for k, v in learners.items()}, min_sample_s=0.01, rounds=rounds, budget_s=budget / 2)
    base, tbase = full["qmix"].median, tgt["res_qmix (rust kernel)"].median
    rows = []
    for name in learners:
        rows.append(dict(threads=threads, variant=name, update=full[name].as_dict(), target=tgt[name].as_dict(),
                         update_ratio_to_qmix=full[name].median / base,
                         update_cpu_ratio_to_qmix=full[name].cpu_median / full["qmix"].cpu_median,
                         target_ratio_to_rust=tgt[name].median / tbase,
                         max_rel_diff_vs_rust=agree.get(name)))
    return rows, agree


def e2e_rows(threads: int, t_max: int, rounds: int) -> list:
    """env steps/s of res_core.app.train for each variant, a fresh run each, variants alternated."""
    out = []
    times = {name: [] for name in VARIANTS}
    for r in range(rounds):
        order = list(VARIANTS)[r % len(VARIANTS):] + list(VARIANTS)[:r % len(VARIANTS)]
        for name in order:
            algo, backend, cls = VARIANTS[name]
            with tempfile.TemporaryDirectory() as tmp:
                cfg = config(algo, backend, threads, t_max=t_max, out=os.path.join(tmp, "run"), seed=0,
                             test_nepisode=0, test_interval=10 * t_max, log_interval=t_max, save_interval=10 ** 9)
                t0 = time.perf_counter()
                train(cfg, plots=False, learner_cls=cls)
                times[name].append(time.perf_counter() - t0)
    qmix_t = sorted(times["qmix"])[len(times["qmix"]) // 2]
    for name, ts in times.items():
        med = sorted(ts)[len(ts) // 2]
        out.append(dict(threads=threads, variant=name, t_max=t_max, seconds=ts, median_s=med,
                        env_steps_per_s=t_max / med, slowdown_vs_qmix=med / qmix_t))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer rounds, a shorter end-to-end budget")
    p.add_argument("--threads", default=None, help="comma list of thread counts (default: 1 and all cores)")
    p.add_argument("--t-max", type=int, default=None, help="env steps of each end-to-end run (default 3000; quick 1500)")
    p.add_argument("--e2e-rounds", type=int, default=None, help="end-to-end runs per variant (default 1)")
    p.add_argument("--no-e2e", action="store_true", help="skip the end-to-end runs")
    p.add_argument("--json", default=os.path.join(HERE, "update.json"))
    a = p.parse_args(argv)
    warnings.filterwarnings("ignore")
    cores = os.cpu_count() or 1
    threads = [int(x) for x in a.threads.split(",")] if a.threads else sorted({1, cores})
    rounds, budget = (5, 2.0) if a.quick else (15, 8.0)
    t_max = a.t_max or (1500 if a.quick else 3000)
    e2e_rounds = a.e2e_rounds or 1

    info = machine_info()
    print(f"res_core {info['res_core']} | torch {info['torch']} | CPU: {info['cpu_model']}, {info['cores']} cores | threads {threads}")
    t_start = time.perf_counter()
    upd, e2e = [], []
    for t in threads:
        rows, _ = update_rows(t, rounds, budget)
        upd += rows
        print(f"\n## One learner update, {ENV} batch B=32, T=25, n=3, K=5 — threads = {t}\n")
        print_table(["variant", "update median", "p25..p75", "x qmix", "cpu x qmix", "target alone", "target x rust", "max rel diff"],
                    [[r["variant"], fmt_time(r["update"]["median"]),
                      f"{fmt_time(r['update']['p25'])}..{fmt_time(r['update']['p75'])}",
                      fmt_ratio(r["update_ratio_to_qmix"]), fmt_ratio(r["update_cpu_ratio_to_qmix"]),
                      fmt_time(r["target"]["median"]), fmt_ratio(r["target_ratio_to_rust"]),
                      "" if r["max_rel_diff_vs_rust"] is None else f"{r['max_rel_diff_vs_rust']:.1e}"] for r in rows])
        if not a.no_e2e:
            rows = e2e_rows(t, t_max, e2e_rounds)
            e2e += rows
            print(f"\n## End to end: res-train on {ENV}, t_max={t_max} env steps, threads = {t}\n")
            print_table(["variant", "wall", "env steps/s", "x qmix time"],
                        [[r["variant"], fmt_time(r["median_s"]), f"{r['env_steps_per_s']:.0f}", fmt_ratio(r["slowdown_vs_qmix"])] for r in rows])
    elapsed = time.perf_counter() - t_start
    info["loadavg_at_end"] = os.getloadavg()
    write_json(a.json, dict(machine=info, env=ENV, threads=threads, update=upd, end_to_end=e2e, quick=a.quick, elapsed_s=elapsed))
    print(f"\nload average at start {info['loadavg_at_start']}, at end {info['loadavg_at_end']}")
    print(f"wrote {a.json} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
