#!/usr/bin/env python
"""Operator benchmarks: res_core's Rust kernels against the pure-PyTorch reference (eager and
torch.compile), the RES authors' loop structure and PyMARL's Python time loops.

    python bench/ops.py            # all sizes, 1 thread and all cores (a few minutes)
    python bench/ops.py --quick    # MPE and SMAC-like sizes only, fewer rounds (~1-2 min here)

Prints one table per thread count and writes bench/ops.json. Method (see bench/_timing.py):
warm-up call first (for torch.compile its time is the compile time, reported apart), then
interleaved rounds over the variants of one row, medians. Thread counts are set for torch
(torch.set_num_threads; and torch.compile's generated code via inductor's cpp.threads) and for
res_core (res_core.set_num_threads) alike.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import res_core  # noqa: E402
from res_core import reference as ref  # noqa: E402

from _pymarl import (QMixer, authors_loop_target, pymarl_discounted_returns, pymarl_lambda_returns,  # noqa: E402
                     pymarl_td_lambda)
from _timing import Timing, fmt_ratio, fmt_time, machine_info, print_table, set_threads, time_row, write_json  # noqa: E402

# B episodes, T steps, n agents, K actions, E mixing embedding, state_dim of the hypernetworks
# (roughly the tasks': MPE predator-prey with 3 agents; simple_world_comm-like with 4; SMAC
# 10m_vs_11m with last actions in the state; 27m_vs_30m), avail: random unavailable actions.
SIZES = {
    "mpe": dict(B=32, T=25, n=3, K=5, E=32, state_dim=48, avail=False),
    "world": dict(B=32, T=25, n=4, K=5, E=32, state_dim=64, avail=False),
    "smac": dict(B=32, T=120, n=10, K=16, E=32, state_dim=240, avail=True),
    "large": dict(B=128, T=120, n=27, K=10, E=32, state_dim=1170, avail=True),
}
OPS = ["qmix_subspace_target", "vdn_subspace_target", "softmax_value", "subspace_utilities",
       "discounted_returns", "td_lambda_targets", "lambda_returns"]
RETURN_OPS = ("discounted_returns", "td_lambda_targets", "lambda_returns")
BETA = 0.05
GAMMA, LAMBDA = 0.99, 0.8


def make_data(size: dict, dtype: torch.dtype, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    B, T, n, K, E, sd = (size[x] for x in ("B", "T", "n", "K", "E", "state_dim"))
    torch.manual_seed(seed)
    mixer = QMixer(n, sd, E).to(dtype)
    target_mixer = QMixer(n, sd, E).to(dtype)
    states = torch.randn(B, T, sd, generator=g, dtype=dtype)
    q = torch.randn(B, T, n, K, generator=g, dtype=dtype)
    tq = q + 0.1 * torch.randn(B, T, n, K, generator=g, dtype=dtype)
    avail = None
    if size["avail"]:
        avail = torch.rand(B, T, n, K, generator=g) < 0.8
        avail[..., 0] = True  # SMAC's no-op / stop: every agent has an action
    with torch.no_grad():
        mix, tmix = mixer.weights(states), target_mixer.weights(states)
    greedy = res_core.greedy_actions(q, avail)
    mask = res_core.subspace_mask(greedy, avail, n_actions=K)
    flat = (B, T, n * K)
    logits = torch.randn(flat, generator=g, dtype=dtype)
    values = torch.randn(flat, generator=g, dtype=dtype)
    rewards = torch.randn(B, T, 1, generator=g, dtype=dtype)
    lengths = torch.randint(T // 2, T + 1, (B,), generator=g)
    filled = (torch.arange(T)[None, :] < lengths[:, None]).to(dtype).unsqueeze(-1)  # (B, T, 1)
    terminated = torch.zeros(B, T, 1, dtype=dtype)
    ends = lengths - 1
    done = torch.rand(B, generator=g) < 0.5  # half the episodes terminate, the rest are cut
    terminated[torch.arange(B)[done], ends[done], 0] = 1
    target_qs = torch.randn(B, T + 1, 1, generator=g, dtype=dtype)
    next_values = torch.randn(B, T, 1, generator=g, dtype=dtype)
    return dict(q=q, tq=tq, avail=avail, mixer=mixer, target_mixer=target_mixer, states=states, mix=mix, tmix=tmix,
                greedy=greedy, mask=mask, logits=logits, values=values, rewards=rewards, filled=filled,
                terminated=terminated, target_qs=target_qs, next_values=next_values)


def elu_evals(d: dict, E: int) -> int:
    """Elu evaluations the fused target must do: per state and network, one per hidden unit of
    each distinct counted joint action of the subspace (the greedy one once)."""
    n, K = d["q"].shape[-2:]
    states = d["q"].numel() // (n * K)
    if d["avail"] is None:
        distinct = states * (n * (K - 1) + 1)
    else:
        distinct = int(d["avail"].sum()) - states * n + states
    return 2 * E * distinct


def compiled(fn):
    """torch.compile'd `fn`, compiled on its first call (a fresh dynamo cache per row)."""
    torch._dynamo.reset()
    return torch.compile(fn, dynamic=False)


def variants_for(op: str, d: dict, compile_on: bool) -> dict:
    """The callables of one row (name -> zero-argument callable); 'rust' first."""
    q, tq, avail, mix, tmix = d["q"], d["tq"], d["avail"], d["mix"], d["tmix"]
    v = {}
    if op == "qmix_subspace_target":
        v["rust"] = lambda: res_core.qmix_subspace_target(q, tq, mix, tmix, BETA, avail_actions=avail, backend="rust")[0]
        v["reference eager"] = lambda: ref.qmix_subspace_target(q, tq, mix, tmix, BETA, avail_actions=avail)[0]
        if compile_on:
            c = compiled(ref._qmix_subspace_target)
            v["reference compiled"] = lambda: c(q, tq, mix, tmix, BETA, avail, False)[0]
        mixer, target_mixer, states = d["mixer"], d["target_mixer"], d["states"]

        def pipeline():
            with torch.no_grad():
                m, tm = mixer.weights(states), target_mixer.weights(states)
                return res_core.qmix_subspace_target(q, tq, m, tm, BETA, avail_actions=avail, backend="rust")[0]

        v["pipeline (hypernets once + rust)"] = pipeline
        if d.get("authors", True):
            v["authors loop (2nK mixer calls)"] = lambda: authors_loop_target(q, tq, states, mixer, target_mixer, BETA, avail)
    elif op == "vdn_subspace_target":
        v["rust"] = lambda: res_core.vdn_subspace_target(q, tq, BETA, avail_actions=avail, backend="rust")[0]
        v["reference eager"] = lambda: ref.vdn_subspace_target(q, tq, BETA, avail_actions=avail)[0]
        if compile_on:
            c = compiled(ref._vdn_subspace_target)
            v["reference compiled"] = lambda: c(q, tq, BETA, avail, False)[0]
    elif op == "softmax_value":
        lg, vs, mk = d["logits"], d["values"], d["mask"].reshape(d["logits"].shape)
        v["rust"] = lambda: res_core.softmax_value(lg, vs, BETA, mk, backend="rust")
        v["reference eager"] = lambda: ref.softmax_value(lg, vs, BETA, mk)
        if compile_on:
            c = compiled(ref._softmax_value)
            v["reference compiled"] = lambda: c(lg, vs, BETA, mk)
    elif op == "subspace_utilities":
        g = d["greedy"]
        v["rust"] = lambda: res_core.subspace_utilities(q, g, backend="rust")
        v["reference eager"] = lambda: ref.subspace_utilities(q, g)
        if compile_on:
            c = compiled(ref._subspace_utilities)
            v["reference compiled"] = lambda: c(q, g)
    elif op == "discounted_returns":
        r, m = d["rewards"], d["filled"]
        v["rust"] = lambda: res_core.discounted_returns(r, m, GAMMA, backend="rust")
        v["reference eager"] = lambda: ref.discounted_returns(r, m, GAMMA)
        if compile_on:
            r2, m2 = r.squeeze(-1), m.squeeze(-1)
            c = compiled(ref._discounted_returns)
            v["reference compiled"] = lambda: c(r2, m2, GAMMA)
        v["python time loop (PyMARL style)"] = lambda: pymarl_discounted_returns(r, m, GAMMA)
    elif op == "td_lambda_targets":
        r, dn, m, tqs = d["rewards"][:, :-1], d["terminated"][:, :-1], d["filled"][:, :-1], d["target_qs"][:, :-1]
        r, dn, m, tqs = r.contiguous(), dn.contiguous(), m.contiguous(), tqs.contiguous()
        v["rust"] = lambda: res_core.td_lambda_targets(r, dn, m, tqs, GAMMA, LAMBDA, backend="rust")
        v["reference eager"] = lambda: ref.td_lambda_targets(r, dn, m, tqs, GAMMA, LAMBDA)
        if compile_on:
            c = compiled(ref._td_lambda_targets)
            v["reference compiled"] = lambda: c(r, dn, m, tqs, GAMMA, LAMBDA)
        v["python time loop (PyMARL build_td_lambda_targets)"] = lambda: pymarl_td_lambda(r, dn, m, tqs, GAMMA, LAMBDA)
    elif op == "lambda_returns":
        r, nv, dn, m = d["rewards"], d["next_values"], d["terminated"], d["filled"]
        v["rust"] = lambda: res_core.lambda_returns(r, nv, dn, m, GAMMA, LAMBDA, backend="rust")
        v["reference eager"] = lambda: ref.lambda_returns(r, nv, dn, m, GAMMA, LAMBDA)
        if compile_on:
            r2, nv2, dn2, m2 = (x.squeeze(-1) for x in (r, nv, dn, m))
            c = compiled(ref._lambda_returns)
            v["reference compiled"] = lambda: c(r2, nv2, dn2, m2, GAMMA, LAMBDA)
        v["python time loop (PyMARL style)"] = lambda: pymarl_lambda_returns(r, nv, dn, m, GAMMA, LAMBDA)
    else:
        raise ValueError(op)
    return v


def check_agreement(outputs: dict, dtype: torch.dtype) -> dict:
    """Each variant's first output against rust's (a benchmark of wrong numbers is worthless)."""
    want = outputs["rust"]
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    notes = {}
    for name, got in outputs.items():
        if name == "rust":
            continue
        got = got.reshape(want.shape).to(want.dtype)
        err = float(((got - want).abs() / (1 + want.abs())).max()) if want.numel() else 0.0
        if not err <= tol:
            notes[name] = f"MISMATCH vs rust: max rel err {err:.2e}"
    return notes


EXP_PROBE = "exp limit probe (torch.exp, 16K)"
EXP_PROBE_N = 1 << 14


def exp_probe(dtype: torch.dtype):
    """torch.exp with out= on EXP_PROBE_N cache-resident elements in [-10, 0]: below torch's
    parallel grain size, so one thread whatever torch's thread count."""
    x = -10 * torch.rand(EXP_PROBE_N, dtype=dtype)
    y = torch.empty_like(x)
    return lambda: torch.exp(x, out=y)


def measure_exp_limit(quick: bool) -> dict:
    """Single-core exp throughput in a tight vectorized loop: torch.exp / torch.special.expm1 /
    numpy.exp with out= on a contiguous 16384-element array (64-128 KiB, cache resident), x in
    [-10, 0] (elu's negative branch), one thread. Returns exp evaluations per second."""
    torch.set_num_threads(1)
    out = {}
    n = 1 << 14
    for dtype in (torch.float32, torch.float64):
        x = -10 * torch.rand(n, dtype=dtype)
        y = torch.empty_like(x)
        xn, yn = x.numpy(), y.numpy()
        cases = {
            "torch.exp": lambda: torch.exp(x, out=y),
            "torch.special.expm1": lambda: torch.special.expm1(x, out=y),
            "numpy.exp": lambda: np.exp(xn, out=yn),
        }
        res = time_row(cases, min_sample_s=0.005, rounds=5 if quick else 11, budget_s=1.0 if quick else 3.0)
        name = str(dtype).replace("torch.", "")
        out[name] = {k: n / t.median for k, t in res.items() if t.median}
        out[name]["limit"] = max(out[name].values())
        cpu = {k: n / t.cpu_median for k, t in res.items() if t.cpu_median}
        out[name]["limit_cpu_time"] = max(cpu.values())
    return out


def overhead_rows(dtype: torch.dtype, quick: bool) -> list:
    """Python-to-Rust call cost on one state (n=3, K=5, E=32): through res_core (validation +
    conversion + binding + kernel) and straight into the native module (binding + kernel)."""
    from res_core import _core

    d = make_data(dict(B=1, T=1, n=3, K=5, E=32, state_dim=48, avail=False), dtype)
    q, tq, mix, tmix = d["q"], d["tq"], d["mix"], d["tmix"]
    qn, tqn = q.reshape(1, 3, 5).numpy(), tq.reshape(1, 3, 5).numpy()
    mn = tuple(x.reshape(s).numpy() for x, s in zip(mix, [(1, 3, 32), (1, 32), (1, 32), (1,)]))
    tmn = tuple(x.reshape(s).numpy() for x, s in zip(tmix, [(1, 3, 32), (1, 32), (1, 32), (1,)]))
    r, m = d["rewards"], d["filled"]
    cases = {
        "qmix_subspace_target, res_core API": lambda: res_core.qmix_subspace_target(q, tq, mix, tmix, BETA, backend="rust"),
        "qmix_subspace_target, _core (numpy in)": lambda: _core.qmix_subspace_target(qn, tqn, mn, tmn, BETA, None, False),
        "discounted_returns (1, 1, 1), res_core API": lambda: res_core.discounted_returns(r, m, GAMMA, backend="rust"),
        "reference eager qmix_subspace_target (for scale)": lambda: ref.qmix_subspace_target(q, tq, mix, tmix, BETA),
    }
    res = time_row(cases, min_sample_s=0.005, rounds=7 if quick else 15, budget_s=1.0 if quick else 3.0)
    return [dict(case=k, **t.as_dict()) for k, t in res.items()]


def time_op(op: str, size_name: str, d: dict, t: int, a: argparse.Namespace, dtype: torch.dtype,
            limits: tuple[float, float], timing: tuple[float, int, float]) -> tuple[list[dict], list[list]]:
    """Time every variant of ``op`` at one size and thread count: (JSON rows, printed table lines).
    ``limits``: the run's (wall, CPU-time) exp limit, used when the row's own probe failed;
    ``timing``: (min_sample_s, rounds, budget_s) of time_row."""
    lim, lim_cpu = limits
    min_sample, rounds, budget = timing
    size = SIZES[size_name]
    rows, table = [], []
    long_loop = op in RETURN_OPS and size["T"] > 25 and not a.compile_all
    quick_skip = a.quick and op != "qmix_subspace_target"
    variants = variants_for(op, d, not a.no_compile and not long_loop and not quick_skip)
    skipped = {}
    if quick_skip and not a.no_compile:
        skipped["reference compiled"] = "not run with --quick"
    elif long_loop and not a.no_compile:
        skipped["reference compiled"] = (f"not run: compiling the {size['T']}-step unrolled loop takes 20-35 s "
                                         "here (--compile-all runs it)")
    if op == "qmix_subspace_target" and not d["authors"]:
        skipped["authors loop (2nK mixer calls)"] = ("not run with --quick" if a.quick else
                                                     "not run at this size by default (see --authors-large)")
    if op == "qmix_subspace_target":
        # the exp limit again, interleaved with this row's variants, so that the kernel's
        # fraction of it holds even when the shared machine changes speed during the run
        variants[EXP_PROBE] = exp_probe(dtype)
    outputs = {}
    res = time_row(variants, min_sample_s=min_sample, rounds=rounds, budget_s=budget, outputs=outputs)
    outputs.pop(EXP_PROBE, None)
    probe = res.pop(EXP_PROBE, None)
    row_lim = EXP_PROBE_N / probe.median if probe is not None and probe.median else lim
    row_lim_cpu = EXP_PROBE_N / probe.cpu_median if probe is not None and probe.cpu_median else lim_cpu
    notes = check_agreement(outputs, dtype)
    for name, why in skipped.items():
        notes.setdefault(name, why)
    base = res["rust"].median
    pipe = res.get("pipeline (hypernets once + rust)")
    for name in skipped:
        res.setdefault(name, Timing())
    for name, tm in res.items():
        row = dict(threads=t, size=size_name, op=op, variant=name, **{k: size[k] for k in ("B", "T", "n", "K", "E")},
                   dtype=a.dtype, ratio_to_rust=(tm.median / base) if tm.median and base else None, **tm.as_dict())
        row["note"] = notes.get(name) or tm.error
        if name.startswith("authors") and pipe is not None and pipe.median and tm.median:
            row["ratio_to_pipeline"] = tm.median / pipe.median
        if op == "qmix_subspace_target" and name == "rust" and tm.median:
            evals = elu_evals(d, size["E"])
            row["elu_evals"] = evals
            row["elu_per_s_per_thread"] = evals / tm.median / t
            row["exp_limit_in_row"] = row_lim
            row["fraction_of_exp_limit"] = row["elu_per_s_per_thread"] / row_lim
            if tm.cpu_median:
                row["elu_per_cpu_s"] = evals / tm.cpu_median
                row["cpu_fraction_of_exp_limit"] = row["elu_per_cpu_s"] / row_lim_cpu
        rows.append(row)
        extra = ""
        if "fraction_of_exp_limit" in row:
            extra = (f"{row['elu_per_s_per_thread'] / 1e9:.2f} G elu/s/thread = {100 * row['fraction_of_exp_limit']:.0f}% of "
                     f"the limit ({row_lim / 1e9:.2f} G exp/s in this row; CPU time: "
                     f"{100 * row.get('cpu_fraction_of_exp_limit', 0):.0f}%)")
        if "ratio_to_pipeline" in row:
            extra = f"{fmt_ratio(row['ratio_to_pipeline'])} vs pipeline"
        compile_t = fmt_time(tm.first_call) if "compiled" in name else ""
        cbase = res["rust"].cpu_median
        row["cpu_ratio_to_rust"] = (tm.cpu_median / cbase) if tm.cpu_median and cbase else None
        table.append([op, size_name, name, fmt_time(tm.median),
                      f"{fmt_time(tm.p25)}..{fmt_time(tm.p75)}" if tm.median else "-",
                      fmt_ratio(row["ratio_to_rust"]), fmt_time(tm.cpu_median), fmt_ratio(row["cpu_ratio_to_rust"]),
                      compile_t, extra or (row["note"] or "")])
    return rows, table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="MPE and SMAC-like sizes, fewer rounds (~30-60 s)")
    p.add_argument("--sizes", default=None, help=f"comma list of {','.join(SIZES)}")
    p.add_argument("--ops", default=None, help=f"comma list of {','.join(OPS)}")
    p.add_argument("--threads", default=None, help="comma list of thread counts (default: 1 and all cores)")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd reference")
    p.add_argument("--compile-all", action="store_true",
                   help="also torch.compile the returns' Python time loops at T=120 (20-35 s of compile each)")
    p.add_argument("--authors-large", action="store_true",
                   help="also time the authors' loop at the large size (about 2 TFLOP per call: minutes)")
    p.add_argument("--json", default=os.path.join(HERE, "ops.json"))
    a = p.parse_args(argv)

    dtype = getattr(torch, a.dtype)
    cores = os.cpu_count() or 1
    threads = [int(x) for x in a.threads.split(",")] if a.threads else sorted({1, cores})
    sizes = a.sizes.split(",") if a.sizes else (["mpe", "smac"] if a.quick else list(SIZES))
    ops = a.ops.split(",") if a.ops else OPS
    rounds, budget, min_sample = (5, 0.4, 0.003) if a.quick else (15, 2.0, 0.005)
    warnings.filterwarnings("ignore")

    info = machine_info()
    print(f"res_core {info['res_core']} | torch {info['torch']} | numpy {info['numpy']} | {info['rustc']}")
    print(f"CPU: {info['cpu_model']}, {info['cores']} cores | dtype {a.dtype} | threads {threads}"
          f" | OPENBLAS_CORETYPE={info['OPENBLAS_CORETYPE']}")
    t_start = time.perf_counter()
    exp_limit = measure_exp_limit(a.quick)
    lim, lim_cpu = exp_limit[a.dtype]["limit"], exp_limit[a.dtype]["limit_cpu_time"]
    print(f"single-core exp limit ({a.dtype}, best of torch.exp / expm1 / numpy.exp on 16K cache-resident "
          f"elements): {lim / 1e9:.2f} G exp/s wall, {lim_cpu / 1e9:.2f} G exp/s CPU time")

    rows = []
    overhead = []
    for t in threads:
        set_threads(t)
        torch._inductor.config.cpp.threads = t  # inductor bakes the OpenMP thread count into its C++
        table = []
        for size_name in sizes:
            size = SIZES[size_name]
            d = make_data(size, dtype)
            d["authors"] = (size_name != "large" or a.authors_large) and not (a.quick and size_name == "smac")
            for op in ops:
                op_rows, op_table = time_op(op, size_name, d, t, a, dtype, (lim, lim_cpu), (min_sample, rounds, budget))
                rows += op_rows
                table += op_table
        print(f"\n## threads = {t} (torch and res_core)\n")
        print_table(["op", "size", "variant", "median", "p25..p75", "x rust", "cpu", "cpu x rust", "compile", "note"], table)
        overhead += [dict(threads=t, **o) for o in overhead_rows(dtype, a.quick)]
    print("\n## Python-to-Rust call overhead, one state (n=3, K=5, E=32)\n")
    print_table(["threads", "case", "median", "cpu"],
                [[o["threads"], o["case"], fmt_time(o["median"]), fmt_time(o["cpu_median"])] for o in overhead])
    elapsed = time.perf_counter() - t_start
    info["loadavg_at_end"] = os.getloadavg()
    print(f"load average at start {info['loadavg_at_start']}, at end {info['loadavg_at_end']}")
    write_json(a.json, dict(machine=info, dtype=a.dtype, threads=threads, sizes={k: SIZES[k] for k in sizes},
                            beta=BETA, gamma=GAMMA, td_lambda=LAMBDA, exp_limit=exp_limit, rows=rows,
                            overhead=overhead, quick=a.quick, elapsed_s=elapsed,
                            torch_compile_cache="inductor's on-disk FX graph cache was left on: compile times "
                                                "may be warm-cache times"))
    print(f"\nwrote {a.json} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
