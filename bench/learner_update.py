#!/usr/bin/env python
"""One learner update (Learner.train), old code path vs new, side by side in one process.

    python bench/learner_update.py                 # 15 interleaved rounds (~1 min)
    python bench/learner_update.py --quick         # 5 rounds
    python bench/learner_update.py --profile       # + torch.profiler tables of both (record_shapes)

Setting: paper predator_prey shapes (B = 32 episodes, T = 25, n = 3 predators, K = 5, obs 16,
state 62), res_qmix, 1 torch thread, one fixed batch collected with epsilon 0.5.

"old" is Learner / RNNAgent / QMixer as of ``--old-ref`` (default: the commit before the
learner speed-up), loaded from ``git show REF:python/res_core/{learn/learner,nn/agent,nn/mixers}.py``
into a temporary package; "new" is the working tree's res_core. Both start from the same
parameters (the new learner's state_dict loaded into the old one) and are first checked to compute
the same loss, statistics and gradients (float32 rounding); then each round times ``--number``
updates of each, in a rotated order; medians and quartiles over rounds of ms per update.
Writes bench/learner_update.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

from res_core.app.config import TrainConfig, resolve  # noqa: E402
from res_core.app.learner import Learner  # noqa: E402

from _timing import _quantile, machine_info, print_table, set_threads, write_json  # noqa: E402

ENV, ALGO, B = "predator_prey", "res_qmix", 32
OLD_REF = "9279990429896018edcb26b096b7a3e17ed7ab76"  # main before branch learner-speed


def load_old_learner_class(ref: str, tmp: str):
    """The Learner class of git ``ref``, with that commit's agent and mixer modules."""
    pkg = os.path.join(tmp, "old_res_learner")
    os.makedirs(pkg, exist_ok=True)
    for name, path in (("agent", "nn/agent.py"), ("mixers", "nn/mixers.py"), ("learner", "learn/learner.py")):
        src = subprocess.run(["git", "-C", ROOT, "show", f"{ref}:python/res_core/{path}"], check=True,
                             capture_output=True, text=True).stdout
        src = src.replace("from .. import ops", "from res_core import ops")  # agent.py, from the Rust GRU on
        if name == "learner":  # the old learner must build the old networks, not the working tree's
            src = src.replace("from res_core.nn import QMixer, RNNAgent, VDNMixer",
                              "from old_res_learner.agent import RNNAgent\nfrom old_res_learner.mixers import QMixer, VDNMixer")
        with open(os.path.join(pkg, f"{name}.py"), "w") as f:
            f.write(src)
    open(os.path.join(pkg, "__init__.py"), "w").close()
    sys.path.insert(0, tmp)
    spec = importlib.util.spec_from_file_location("old_res_learner.learner", os.path.join(pkg, "learner.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules["old_res_learner.learner"] = module
    spec.loader.exec_module(module)
    return module.Learner


def fixed_batch(learner: Learner):
    """B paper predator_prey episodes (epsilon 0.5, MADDPG prey), collected with the learner's agent."""
    from res_core.app.collect import collect
    from res_core.app.controller import Controller
    from res_core.app.envs import EnvOptions, make_team_env

    env = make_team_env(EnvOptions("paper", ENV, "maddpg"), B)
    return collect(env, Controller(learner.agent, B), np.arange(B), explore_seeds=np.arange(B), epsilon=0.5).batch


def zero_grads(learner) -> None:
    """Clear a learner's gradients, whichever optimiser it has (torch's or the flat one)."""
    opt = learner.optimiser
    if isinstance(opt, torch.optim.Optimizer):
        opt.zero_grad(set_to_none=True)
    else:
        opt.zero_grad()  # FlatRMSprop: zeros in place, the gradients stay views of its buffer


def check_same(new: Learner, old, batch) -> dict:
    """Loss, stats and gradients of both learners from the same parameters: max abs differences."""
    out = {}
    loss_new, stats_new = new.loss(batch)
    loss_old, stats_old = old.loss(batch)
    zero_grads(new)
    zero_grads(old)
    loss_new.backward()
    loss_old.backward()
    out["loss"] = abs(loss_new.item() - loss_old.item())
    out["stats"] = max(abs(stats_new[k] - stats_old[k]) for k in stats_old)
    out["grad"] = max((p.grad - q.grad).abs().max().item() for p, q in zip(new.params, old.params))
    out["grad_scale"] = max(q.grad.abs().max().item() for q in old.params)
    zero_grads(new)
    zero_grads(old)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--number", type=int, default=10, help="updates per sample")
    p.add_argument("--old-ref", default=OLD_REF, help="git commit of the old code path")
    p.add_argument("--profile", action="store_true", help="also print torch.profiler tables (record_shapes)")
    args = p.parse_args()
    rounds = args.rounds or (5 if args.quick else 15)
    set_threads(1)
    cfg = resolve(TrainConfig(env=ENV, algo=ALGO, out="unused", threads=1))
    with tempfile.TemporaryDirectory() as tmp:
        OldLearner = load_old_learner_class(args.old_ref, tmp)
        torch.manual_seed(0)
        new = Learner(cfg, 3, 5, 16, 62)
        old = OldLearner(cfg, 3, 5, 16, 62)
        old.load_state_dict(new.state_dict())
        batch = fixed_batch(new)
        diffs = check_same(new, old, batch)
        print("max |new - old| from the same parameters: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
        learners = {"old": old, "new": new}
        for lrn in learners.values():  # warm-up
            for _ in range(5):
                lrn.train(batch, episode=0)
        samples = {k: [] for k in learners}
        names = list(learners)
        for r in range(rounds):
            for name in names[r % 2:] + names[:r % 2]:
                lrn = learners[name]
                t0 = time.perf_counter()
                for _ in range(args.number):
                    lrn.train(batch, episode=0)
                samples[name].append(1000 * (time.perf_counter() - t0) / args.number)
        res = {k: {"median_ms": statistics.median(s), "p25_ms": _quantile(s, 0.25), "p75_ms": _quantile(s, 0.75),
                   "min_ms": min(s), "max_ms": max(s), "samples_ms": s} for k, s in samples.items()}
        ratio = [o / n for o, n in zip(samples["old"], samples["new"])]  # per round: both timed back to back
        print(f"\nLearner.train, {ENV} {ALGO}, B = {B}, 1 thread; {rounds} rounds x {args.number} updates; "
              f"loadavg {os.getloadavg()[0]:.1f}\n")
        print_table(["code path", "median ms/update", "p25-p75", "min-max"],
                    [[k, f"{v['median_ms']:.2f}", f"{v['p25_ms']:.2f}-{v['p75_ms']:.2f}", f"{v['min_ms']:.2f}-{v['max_ms']:.2f}"]
                     for k, v in res.items()])
        print(f"\nspeed-up old/new per round: median {statistics.median(ratio):.2f}x "
              f"(range {min(ratio):.2f}-{max(ratio):.2f}x)")
        if args.profile:
            from torch.profiler import ProfilerActivity, profile
            for name, lrn in learners.items():
                with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as tp:
                    for _ in range(10):
                        lrn.train(batch, episode=0)
                print(f"\n{name}: torch.profiler, 10 updates, top operators by self CPU time\n")
                print(tp.key_averages(group_by_input_shape=True).table(
                    sort_by="self_cpu_time_total", row_limit=25, max_name_column_width=40, max_shapes_column_width=50))
        write_json(os.path.join(HERE, "learner_update.json"), {
            "machine": machine_info(), "settings": {"env": ENV, "algo": ALGO, "batch_size": B, "rounds": rounds,
                                                    "number": args.number, "old_ref": args.old_ref},
            "max_abs_diff": diffs, "results": res, "speedup_per_round": ratio})


if __name__ == "__main__":
    main()
