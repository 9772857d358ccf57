#!/usr/bin/env python
"""The drop-in measured: a whole PyMARL-family learner update with the RES authors' target loop
against the same learner with the one-line `res_core.compat.res_qmix_target`.

    python bench/drop_in.py            # MPE and SMAC-like sizes, 1 thread (a few minutes)
    python bench/drop_in.py --quick    # fewer rounds

The learners are the PyMARL/pymarl2-shaped ones of tests/_pymarl_family.py (the code the drop-in
is tested in): `QLearner` (the RES authors' learner: RNN agents unrolled over the batch for the
current and the target network, QMixer with 2-layer hypernetworks, -9999999 masking, 1-step
targets, RES regularizer, backward, RMSprop) and `NQLearner` (pymarl2's nq_learner with
nmix.Mixer and TD(lambda)). Each is timed with
  * loop      the authors' per-joint-action loop (2·n·K mixer calls, hypernetworks included),
  * res_core  the one-line replacement (Rust kernel, `unavailable="authors"`: the same numbers),
  * qmix      no RES (the double-Q greedy target), what a plain QMIX update costs,
on batches shaped as PyMARL's (zero-padded episodes of different lengths, masks, SMAC-style dead
agents at the SMAC-like size), all variants interleaved in one process, medians over rounds,
torch and res_core on 1 thread. Also the target computation alone (loop vs res_core).
Prints a table and writes bench/drop_in.json.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))  # the learner transcriptions

from _pymarl_family import LearnerArgs, NQLearner, QLearner, authors_res_target, make_batch  # noqa: E402
from _timing import fmt_ratio, fmt_time, machine_info, print_table, set_threads, time_row, write_json  # noqa: E402

from res_core.compat import res_qmix_target  # noqa: E402

SIZES = {
    # name: (learner args, batch size, max_seq_length T = episode_limit + 1)
    "MPE (n=3, K=5, T=26, B=32)": (LearnerArgs(n_agents=3, n_actions=5, state_dim=48, obs_dim=18, rnn_hidden_dim=64,
                                                mixing_embed_dim=32, hypernet_layers=2, hypernet_embed=64), 32, 26),
    "SMAC-like (n=10, K=16, T=121, B=32)": (LearnerArgs(n_agents=10, n_actions=16, state_dim=200, obs_dim=120, rnn_hidden_dim=64,
                                                         mixing_embed_dim=32, hypernet_layers=2, hypernet_embed=64), 32, 121),
}
LEARNERS = {"authors QLearner (QMixer)": (QLearner, "pymarl"), "pymarl2 NQLearner (nmix.Mixer)": (NQLearner, "nmix")}
VARIANTS = ("loop", "res_core", "qmix")


def _batch(args: LearnerArgs, b: int, t: int, smac: bool):
    return make_batch(args, b, t, seed=0, dtype=torch.float32, dead_agents=smac, full_episodes=b // 4,
                      p_avail=0.5 if smac else 1.0)


def _transition_mask(batch):
    """PyMARL's mask (B, T-1, 1): filled, and not after a terminal step."""
    mask = batch["filled"][:, :-1].float()
    mask[:, 1:] = mask[:, 1:] * (1 - batch["terminated"][:, :-2].float())
    return mask


def _target_only(learner: QLearner, batch, variant: str):
    """The target computation alone, on the tensors the learner holds at that point."""
    args = learner.args
    avail = batch["avail_actions"]
    with torch.no_grad():
        learner.mac.init_hidden(batch.batch_size)
        mac_out = torch.stack([learner.mac.forward(batch, t) for t in range(batch.max_seq_length)], dim=1)  # (B, T, n, K)
        learner.target_mac.init_hidden(batch.batch_size)
        target_mac_out = torch.stack([learner.target_mac.forward(batch, t) for t in range(batch.max_seq_length)][1:], dim=1)
        target_mac_out[avail[:, 1:] == 0] = -9999999
        mac_out_detach = mac_out.clone()
        mac_out_detach[avail == 0] = -9999999
        greedy = mac_out_detach[:, 1:].max(dim=3, keepdim=True)[1]  # (B, T-1, n, 1)
    mask = _transition_mask(batch)
    states = batch["state"]
    if variant == "loop":
        def run():
            with torch.no_grad():
                return authors_res_target(mac_out_detach[:, 1:], target_mac_out, greedy, learner.mixer, learner.target_mixer,
                                          states[:, 1:], args.res_beta)
    else:
        def run():
            return res_qmix_target(mac_out, target_mac_out, learner.mixer, learner.target_mixer, states, avail, args.res_beta,
                                   mask=mask, unavailable="authors")
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=os.path.join(HERE, "drop_in.json"))
    opts = parser.parse_args()
    set_threads(1)
    rounds = 3 if opts.quick else 7
    rows, table = [], []
    for size, (args, b, t) in SIZES.items():
        smac = args.n_agents > 3
        batch = _batch(args, b, t, smac)
        for learner_name, (cls, family) in LEARNERS.items():
            largs = LearnerArgs(**{**vars(args), "mixer_family": family})
            learners = {v: cls(largs, v, "authors", "auto", torch.float32, seed=1) for v in VARIANTS}
            # at the SMAC-like size one loop update takes ~15 s: one warm-up call, every round timed
            timings = time_row({v: (lambda lr=lr: lr.train(batch)) for v, lr in learners.items()}, min_sample_s=0.02,
                               rounds=min(rounds, 3) if smac else rounds, budget_s=60.0 if smac else 20.0,
                               warmup_calls=1 if smac else 2, slow_s=1e9)
            med = {v: timings[v].median for v in VARIANTS}
            rows.append({"size": size, "learner": learner_name, "what": "train()", "threads": 1,
                         **{v: timings[v].as_dict() for v in VARIANTS}})
            table.append([size, learner_name, "train()", fmt_time(med["loop"]), fmt_time(med["res_core"]),
                          fmt_ratio(med["loop"] / med["res_core"]), fmt_time(med["qmix"]),
                          fmt_ratio(med["res_core"] / med["qmix"])])
            print_table(["size", "learner", "what", "authors' loop", "res_core", "speedup", "plain QMIX", "res_core / QMIX"],
                        table[-1:])
        learner = QLearner(LearnerArgs(**{**vars(args), "mixer_family": "pymarl"}), "loop", "authors", "auto", torch.float32, seed=1)
        fns = {v: _target_only(learner, batch, v) for v in ("loop", "res_core")}
        outputs = {}
        timings = time_row(fns, min_sample_s=0.01, rounds=min(rounds, 3) if smac else rounds, budget_s=30.0 if smac else 10.0,
                           warmup_calls=1 if smac else 2, slow_s=1e9, outputs=outputs)
        mask = _transition_mask(batch).squeeze(-1) != 0  # (B, T-1): real transitions
        diff = float((outputs["loop"] - outputs["res_core"]).squeeze(-1)[mask].abs().max())
        med = {v: timings[v].median for v in fns}
        rows.append({"size": size, "learner": "authors QLearner (QMixer)", "what": "target only", "threads": 1,
                     "max_abs_diff_real_steps": diff, **{v: timings[v].as_dict() for v in fns}})
        table.append([size, "authors QLearner (QMixer)", "target only", fmt_time(med["loop"]), fmt_time(med["res_core"]),
                      fmt_ratio(med["loop"] / med["res_core"]), "-", "-"])
        print_table(["size", "learner", "what", "authors' loop", "res_core", "speedup", "plain QMIX", "res_core / QMIX"], table[-1:])
        print(f"  target only: max |loop - res_core| over real steps = {diff:.2e} (float32)")
    print("\n#### Drop-in: one learner update, authors' loop vs res_core.compat.res_qmix_target, 1 thread, medians\n")
    print_table(["size", "learner", "what", "authors' loop", "res_core", "speedup", "plain QMIX", "res_core / QMIX"], table)
    write_json(opts.out, {"machine": machine_info(), "rows": rows})


if __name__ == "__main__":
    main()
