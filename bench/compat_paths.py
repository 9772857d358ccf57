#!/usr/bin/env python
"""The two paths of res_core.compat.res_qmix_target measured side by side: the fused kernel
(recognized mixer, checked at the greedy joint action) against the generic path (the mixer's
own forward on all n·K joint actions), with the authors' loop and the unchecked kernel call
(hypernetworks + kernel, what the drop-in cost before the check) for scale.

    python bench/compat_paths.py            # MPE size and n=10, K=16, 1 thread
    python bench/compat_paths.py --quick

Mixer: the PyMARL QMixer transcription of tests/_pymarl_family.py (2-layer hypernetworks,
embedding 32, hypernet_embed 64), float32, random utilities and states, 80% of the actions
available, B=32, T=25 (mac_out (32, 25, n, K), 24 next states), S=62; torch and res_core on
1 thread, all variants interleaved in one process, medians over rounds. Writes
bench/compat_paths.json.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

from _pymarl_family import PyMARLQMixer, authors_res_target  # noqa: E402
from _timing import fmt_ratio, fmt_time, machine_info, print_table, set_threads, time_row, write_json  # noqa: E402

import res_core  # noqa: E402
from res_core.compat import pymarl_qmix_weights, res_qmix_target  # noqa: E402

SIZES = [(32, 25, 3, 5, 62), (32, 25, 10, 16, 62)]  # B, T, n, K, S


def _inputs(b, t, n, k, s):
    g = torch.Generator().manual_seed(0)
    mac_out = torch.randn(b, t, n, k, generator=g)
    target_mac_out = torch.randn(b, t - 1, n, k, generator=g)
    states = torch.randn(b, t, s, generator=g)
    avail = (torch.rand(b, t, n, k, generator=g) < 0.8).to(torch.int32)
    avail[..., 0] = 1
    torch.manual_seed(1)
    mixer, target_mixer = PyMARLQMixer(n, s, 32, 2, 64), PyMARLQMixer(n, s, 32, 2, 64)
    return mac_out, target_mac_out, states, avail, mixer, target_mixer


def _variants(mac_out, target_mac_out, states, avail, mixer, target_mixer, beta=0.05):
    q, av = mac_out[:, 1:], avail[:, 1:] != 0

    def fused():
        return res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, beta, fused=True)

    def generic():
        return res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, beta, fused=False)

    def kernel_unchecked():
        with torch.no_grad():
            mix, tmix = pymarl_qmix_weights(mixer, states[:, 1:]), pymarl_qmix_weights(target_mixer, states[:, 1:])
        return res_core.qmix_subspace_target(q, target_mac_out, mix, tmix, beta, avail_actions=av, keepdim=True)[0]

    def loop():
        greedy = q.masked_fill(~av, float("-inf")).argmax(-1, keepdim=True)
        with torch.no_grad():
            return authors_res_target(q, target_mac_out, greedy, mixer, target_mixer, states[:, 1:], beta, exclude=av)

    return {"fused": fused, "generic": generic, "kernel, unchecked": kernel_unchecked, "authors' loop": loop}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=os.path.join(HERE, "compat_paths.json"))
    opts = parser.parse_args()
    set_threads(1)
    rows, table = [], []
    headers = ["size", "clock", "fused", "generic", "generic / fused", "kernel, unchecked", "authors' loop",
               "max |fused - generic|"]
    for b, t, n, k, s in SIZES:
        fns = _variants(*_inputs(b, t, n, k, s))
        outputs = {}
        timings = time_row(fns, min_sample_s=0.02, rounds=5 if opts.quick else 11, budget_s=60.0, slow_s=1e9, outputs=outputs)
        diff = float((outputs["fused"] - outputs["generic"]).abs().max())
        size = f"B={b}, T={t}, n={n}, K={k}, S={s}"
        rows.append({"size": size, "max_abs_diff": diff, **{name: timings[name].as_dict() for name in fns}})
        # process CPU time as well as wall time: on a shared machine the wall clock also counts the neighbours
        for clock, field in (("wall", "median"), ("cpu", "cpu_median")):
            med = {name: getattr(timings[name], field) for name in fns}
            table.append([size, clock, fmt_time(med["fused"]), fmt_time(med["generic"]), fmt_ratio(med["generic"] / med["fused"]),
                          fmt_time(med["kernel, unchecked"]), fmt_time(med["authors' loop"]), f"{diff:.1e}"])
        print_table(headers, table[-2:])
    print("\n#### res_qmix_target: fused vs generic path, float32, 1 thread, medians\n")
    print_table(headers, table)
    write_json(opts.out, {"machine": machine_info(), "rows": rows})


if __name__ == "__main__":
    main()
