#!/usr/bin/env python
"""Markdown summary of bench/ops.json and bench/update.json (the tables of bench/RESULTS.md).

    python bench/_summary.py > /tmp/summary.md
"""

from __future__ import annotations

import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _timing import fmt_ratio, fmt_time, print_table  # noqa: E402


def load(name):
    path = os.path.join(HERE, name)
    return json.load(open(path)) if os.path.exists(path) else None


def find(rows, **kw):
    for r in rows:
        if all(r.get(k) == v for k, v in kw.items()):
            return r
    return None


def ops_tables(ops):
    rows = ops["rows"]
    for t in ops["threads"]:
        print(f"\n#### ops, {t} thread(s): median wall time per call, ratio to Rust (CPU-time ratio in brackets)\n")
        table = []
        for r in rows:
            if r["threads"] != t:
                continue
            ratio = "-" if r.get("ratio_to_rust") is None else fmt_ratio(r["ratio_to_rust"])
            if r.get("cpu_ratio_to_rust") is not None:
                ratio += f" ({fmt_ratio(r['cpu_ratio_to_rust'])})"
            note = r.get("note") or ""
            if "fraction_of_exp_limit" in r:
                lim_row = f" ({r['exp_limit_in_row'] / 1e9:.2f} G exp/s in this row)" if "exp_limit_in_row" in r else ""
                note = (f"{r['elu_per_s_per_thread'] / 1e9:.2f} G elu/s/thread, {100 * r['fraction_of_exp_limit']:.0f}% of the exp limit{lim_row}"
                        + (f" ({100 * r['cpu_fraction_of_exp_limit']:.0f}% by CPU time)" if "cpu_fraction_of_exp_limit" in r else ""))
            if "ratio_to_pipeline" in r:
                note = f"{fmt_ratio(r['ratio_to_pipeline'])} the pipeline's time"
            compile_t = fmt_time(r.get("first_call")) if "compiled" in r["variant"] and r.get("median") else ""
            table.append([r["op"], r["size"], r["variant"], fmt_time(r.get("median")), ratio, compile_t, note])
        print_table(["op", "size", "variant", "median", "x rust (cpu)", "compile", "note"], table)
    print("\n#### Python-to-Rust call overhead, one state (n=3, K=5, E=32)\n")
    print_table(["threads", "case", "median wall", "median CPU"],
                [[o["threads"], o["case"], fmt_time(o["median"]), fmt_time(o.get("cpu_median"))] for o in ops["overhead"]])


def update_tables(upd):
    for t in upd["threads"]:
        print(f"\n#### One learner update (predator_prey, B=32, T=25, n=3, K=5), {t} thread(s)\n")
        print_table(["variant", "update median", "x qmix (cpu)", "target alone", "target x rust"],
                    [[r["variant"], fmt_time(r["update"]["median"]),
                      f"{fmt_ratio(r['update_ratio_to_qmix'])} ({fmt_ratio(r['update_cpu_ratio_to_qmix'])})",
                      fmt_time(r["target"]["median"]), fmt_ratio(r["target_ratio_to_rust"])]
                     for r in upd["update"] if r["threads"] == t])
        e2e = [r for r in upd["end_to_end"] if r["threads"] == t]
        if e2e:
            print(f"\n#### End to end, res-train on predator_prey, t_max={e2e[0]['t_max']}, {t} thread(s)\n")
            print_table(["variant", "wall", "env steps/s", "x qmix time"],
                        [[r["variant"], fmt_time(r["median_s"]), f"{r['env_steps_per_s']:.0f}", fmt_ratio(r["slowdown_vs_qmix"])] for r in e2e])


def main():
    ops, upd = load("ops.json"), load("update.json")
    if ops:
        m = ops["machine"]
        print(f"machine: {m['cpu_model']}, {m['cores']} cores; torch {m['torch']}, numpy {m['numpy']}, {m['rustc']}, "
              f"res_core {m['res_core']}; load average at start {tuple(round(x, 1) for x in m['loadavg_at_start'])}, "
              f"at end {tuple(round(x, 1) for x in m.get('loadavg_at_end', ()))}")
        lim = ops["exp_limit"][ops["dtype"]]
        print(f"exp limit ({ops['dtype']}): " + ", ".join(f"{k} {v / 1e9:.2f} G/s" for k, v in lim.items()))
        ops_tables(ops)
    if upd:
        update_tables(upd)


if __name__ == "__main__":
    main()
