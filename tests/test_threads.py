"""Determinism across thread counts, concurrent calls from Python threads, and
the thread-count controls (set_num_threads / get_num_threads / RES_CORE_NUM_THREADS)."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

import res_core
from conftest import make_problem

# large enough to be shared between threads: 32 tasks of 64 states, above the bindings'
# MIN_TASKS_TO_SHARE (16); smaller jobs run on the calling thread
S = 2048


@functools.lru_cache(maxsize=None)
def _big_inputs(dtype, seed=0):
    pr = make_problem(seed, (S,), 5, 8, 16, dtype, avail=True)
    fs = make_problem(seed + 1, (S // 4,), 3, 4, 8, dtype)
    rng = np.random.default_rng(seed)
    B, T = 256, 50
    r = torch.tensor(rng.standard_normal((B, T, 1)), dtype=dtype)
    m = torch.tensor((np.arange(T)[None, :] < rng.integers(1, T + 1, size=(B, 1))).astype(float)[..., None],
                     dtype=dtype)
    d = torch.zeros_like(m)
    lens = m.sum(1).long()[:, 0]
    for b in range(B):
        if b % 2:
            d[b, lens[b] - 1] = 1
    v = torch.tensor(rng.standard_normal((B, T, 1)), dtype=dtype)
    tq = torch.tensor(rng.standard_normal((B, T + 1, 3)), dtype=dtype)
    lg = torch.tensor(rng.standard_normal((S, 40)), dtype=dtype)
    return pr, fs, (r, m, d, v, tq), lg


def _run_all(pr, fs, rets, lg, backend="rust"):
    r, m, d, v, tq = rets
    out = {}
    for dedup in (False, True):
        out[f"qmix{dedup}"] = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0,
                                                            avail_actions=pr["avail"], dedup=dedup, backend=backend)
        out[f"vdn{dedup}"] = res_core.vdn_subspace_target(pr["q"], pr["tq"], 0.05, avail_actions=pr["avail"],
                                                          dedup=dedup, backend=backend)
    out["full"] = res_core.full_space_target(fs["q"], fs["tq"], fs["mix"], fs["tmix"], 1.0, backend=backend)
    g = res_core.greedy_actions(pr["q"], pr["avail"])
    out["greedy"] = g
    out["util"] = res_core.subspace_utilities(pr["q"], g)
    out["mask"] = res_core.subspace_mask(g, pr["avail"], dedup=True)
    out["softmax"] = res_core.softmax_value(lg, lg.flip(-1), 5.0)
    out["disc"] = res_core.discounted_returns(r, m, 0.99)
    out["lam"] = res_core.lambda_returns(r, v, d, m, 0.99, 0.8)
    out["tdl"] = res_core.td_lambda_targets(r, d, m, tq, 0.99, 0.8)
    return out


def _assert_bitwise(a, b, what):
    assert a.keys() == b.keys()
    for k in a:
        x, y = a[k], b[k]
        xs = x if isinstance(x, tuple) else (x,)
        ys = y if isinstance(y, tuple) else (y,)
        for xi, yi in zip(xs, ys):
            assert xi.dtype == yi.dtype and xi.shape == yi.shape
            # bitwise: compare the raw bytes (NaN-safe, distinguishes -0.0 from 0.0)
            same = xi.equal(yi) if xi.dtype == torch.bool else \
                xi.contiguous().view(torch.uint8).equal(yi.contiguous().view(torch.uint8))
            assert same, f"{what}: {k} differs"


def test_set_get_num_threads(restore_threads):
    for n in (1, 2, 3, 4):
        res_core.set_num_threads(n)
        assert res_core.get_num_threads() == n
    assert isinstance(res_core.get_num_threads(), int)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_bitwise_identical_across_thread_counts(dtype, restore_threads):
    inputs = _big_inputs(dtype)
    res_core.set_num_threads(1)
    base = _run_all(*inputs)
    for n in (2, 4, 7):
        res_core.set_num_threads(n)
        _assert_bitwise(base, _run_all(*inputs), f"threads={n}")


def test_concurrent_python_threads_match_serial(restore_threads):
    res_core.set_num_threads(2)
    jobs = [(_big_inputs(torch.float32 if i % 2 else torch.float64, seed=10 * i)) for i in range(3)]
    serial = [_run_all(*j) for j in jobs]
    with ThreadPoolExecutor(max_workers=3) as ex:
        futures = [ex.submit(_run_all, *j) for j in jobs for _ in range(2)]
        results = [f.result() for f in futures]
    for i, res in enumerate(results):
        _assert_bitwise(serial[i // 2], res, f"concurrent job {i // 2}")


def test_concurrent_calls_with_one_thread(restore_threads):
    res_core.set_num_threads(1)
    jobs = [(_big_inputs(torch.float64, seed=100 + i)) for i in range(3)]
    serial = [_run_all(*j) for j in jobs]
    with ThreadPoolExecutor(max_workers=3) as ex:
        results = list(ex.map(lambda j: _run_all(*j), jobs))
    for s, r in zip(serial, results):
        _assert_bitwise(s, r, "concurrent, 1 thread")


def test_env_var_sets_thread_count_and_results_match(tmp_path, restore_threads):
    pr, _, (r, m, d, v, tq), _ = _big_inputs(torch.float64)
    inputs = dict(q=pr["q"], tq=pr["tq"], mix=tuple(pr["mix"]), tmix=tuple(pr["tmix"]), avail=pr["avail"], r=r, m=m)
    torch.save(inputs, tmp_path / "in.pt")
    script = textwrap.dedent(
        f"""
        import torch, res_core
        assert res_core.get_num_threads() == 3, res_core.get_num_threads()
        x = torch.load({str(tmp_path / "in.pt")!r})
        mix, tmix = res_core.QMixWeights(*x["mix"]), res_core.QMixWeights(*x["tmix"])
        out = dict(
            qmix=res_core.qmix_subspace_target(x["q"], x["tq"], mix, tmix, 5.0, avail_actions=x["avail"]),
            vdn=res_core.vdn_subspace_target(x["q"], x["tq"], 0.05, avail_actions=x["avail"], dedup=True),
            disc=res_core.discounted_returns(x["r"], x["m"], 0.99),
        )
        torch.save(out, {str(tmp_path / "out.pt")!r})
        """
    )
    env = dict(os.environ, RES_CORE_NUM_THREADS="3")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res_core.set_num_threads(1)
    here = dict(
        qmix=res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, avail_actions=pr["avail"]),
        vdn=res_core.vdn_subspace_target(pr["q"], pr["tq"], 0.05, avail_actions=pr["avail"], dedup=True),
        disc=res_core.discounted_returns(r, m, 0.99),
    )
    there = torch.load(tmp_path / "out.pt")
    _assert_bitwise(here, there, "RES_CORE_NUM_THREADS=3 subprocess vs 1 thread")
