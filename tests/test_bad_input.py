"""Bad input: every case raises ValueError or TypeError naming the argument
(never a Rust panic, an abort or a wrong answer).  One test per case."""

from __future__ import annotations

import math
import re

import pytest
import torch

import res_core
from conftest import BACKENDS, call, make_problem

ERR = (ValueError, TypeError)


def raises(names, fn, *args, **kwargs):
    """fn(*args, **kwargs) raises ValueError/TypeError whose message names one of ``names``."""
    if isinstance(names, str):
        names = [names]
    with pytest.raises(ERR) as ei:
        fn(*args, **kwargs)
    msg = str(ei.value)
    assert any(n in msg for n in names), f"message {msg!r} names none of {names}"
    return msg


def _pr(dtype=torch.float32, lead=(3,), n=2, K=4, E=3, **kw):
    return make_problem(1, lead, n, K, E, dtype, **kw)


def qmix(pr, backend, **over):
    a = dict(agent_qs=pr["q"], target_agent_qs=pr["tq"], mix=pr["mix"], target_mix=pr["tmix"], beta=1.0)
    kw = {k: over.pop(k) for k in list(over) if k not in a}
    a.update(over)
    return res_core.qmix_subspace_target(a["agent_qs"], a["target_agent_qs"], a["mix"], a["target_mix"],
                                         a["beta"], backend=backend, **kw)


def full(pr, backend, **over):
    a = dict(agent_qs=pr["q"], target_agent_qs=pr["tq"], mix=pr["mix"], target_mix=pr["tmix"], beta=1.0)
    kw = {k: over.pop(k) for k in list(over) if k not in a}
    a.update(over)
    return res_core.full_space_target(a["agent_qs"], a["target_agent_qs"], a["mix"], a["target_mix"],
                                      a["beta"], backend=backend, **kw)


def vdn(pr, backend, **over):
    a = dict(agent_qs=pr["q"], target_agent_qs=pr["tq"], beta=1.0)
    kw = {k: over.pop(k) for k in list(over) if k not in a}
    a.update(over)
    return res_core.vdn_subspace_target(a["agent_qs"], a["target_agent_qs"], a["beta"], backend=backend, **kw)


# --------------------------------------------------------------------------
# shapes
# --------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_mismatched_leading_shapes(backend):
    pr = _pr()
    other = _pr(lead=(4,))
    raises("target_agent_qs", qmix, pr, backend, target_agent_qs=other["tq"])
    raises("target_agent_qs", vdn, pr, backend, target_agent_qs=other["tq"])
    raises("target_agent_qs", full, pr, backend, target_agent_qs=other["tq"])
    # mixing weights for another batch
    raises(["mix", "w1", "b1", "w2", "b2"], qmix, pr, backend, mix=other["mix"])
    raises(["target_mix", "w1", "b1", "w2", "b2"], qmix, pr, backend, target_mix=other["tmix"])
    raises(["mix", "w1"], full, pr, backend, mix=other["mix"])
    # a single weight with the wrong leading shape
    bad = pr["mix"]._replace(b2=torch.zeros(4))
    raises(["mix", "b2"], qmix, pr, backend, mix=bad)
    bad = pr["mix"]._replace(w1=torch.zeros(3, 2, 5))  # E=5 vs E=3 of b1/w2
    raises(["mix", "w1", "b1", "w2"], qmix, pr, backend, mix=bad)
    bad = pr["mix"]._replace(w1=torch.zeros(3, 3, 3))  # n=3 vs agent_qs' n=2
    raises(["mix", "w1"], qmix, pr, backend, mix=bad)
    # target_agent_qs with another n or K
    raises("target_agent_qs", qmix, pr, backend, target_agent_qs=torch.zeros(3, 2, 5))
    raises("target_agent_qs", vdn, pr, backend, target_agent_qs=torch.zeros(3, 3, 4))
    # avail_actions of the wrong shape
    raises("avail_actions", qmix, pr, backend, avail_actions=torch.ones(3, 2, 5, dtype=torch.bool))
    raises("avail_actions", vdn, pr, backend, avail_actions=torch.ones(4, 2, 4, dtype=torch.bool))
    raises("avail_actions", call, "greedy_actions", backend, pr["q"], torch.ones(3, 2, 3, dtype=torch.bool))


@pytest.mark.parametrize("backend", BACKENDS)
def test_mismatched_shapes_other_functions(backend):
    q = torch.zeros(3, 2, 4)
    raises("greedy", call, "subspace_utilities", backend, q, torch.zeros(3, 3, dtype=torch.int64))
    raises("greedy", call, "subspace_utilities", backend, q, torch.zeros(4, 2, dtype=torch.int64))
    raises("avail_actions", call, "subspace_mask", backend, torch.zeros(3, 2, dtype=torch.int64),
           torch.ones(3, 3, 4, dtype=torch.bool))
    raises("values", call, "softmax_value", backend, torch.zeros(3, 5), torch.zeros(3, 4), 1.0)
    raises("mask", call, "softmax_value", backend, torch.zeros(3, 5), torch.zeros(3, 5), 1.0,
           mask=torch.ones(3, 4, dtype=torch.bool))
    r = torch.zeros(2, 5, 1)
    raises("mask", call, "discounted_returns", backend, r, torch.zeros(2, 4, 1), 0.9)
    raises(["mask", "terminated"], call, "lambda_returns", backend, r, r, r, torch.zeros(2, 4, 1), 0.9, 0.5)
    raises("next_values", call, "lambda_returns", backend, r, torch.zeros(3, 5, 1), r, r, 0.9, 0.5)
    # td_lambda_targets: target_qs must have one more step than rewards
    raises("target_qs", call, "td_lambda_targets", backend, r, r, r, torch.zeros(2, 5, 1), 0.9, 0.5)
    raises(["terminated", "target_qs"], call, "td_lambda_targets", backend, r, torch.zeros(2, 4, 1), r,
           torch.zeros(2, 6, 1), 0.9, 0.5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_ndim(backend):
    pr = _pr()
    raises("agent_qs", qmix, pr, backend, agent_qs=torch.zeros(4))
    raises("agent_qs", vdn, pr, backend, agent_qs=torch.zeros(4), target_agent_qs=torch.zeros(4))
    raises("agent_qs", call, "greedy_actions", backend, torch.zeros(4))
    raises("agent_qs", full, pr, backend, agent_qs=torch.zeros(4))
    # mix.b2 with an extra axis, w1 missing its E axis
    raises(["mix", "b2"], qmix, pr, backend, mix=pr["mix"]._replace(b2=torch.zeros(3, 1)))
    raises(["mix", "w1"], qmix, pr, backend, mix=pr["mix"]._replace(w1=torch.zeros(3, 2)))
    raises("logits", call, "softmax_value", backend, torch.tensor(1.0), torch.tensor(1.0), 1.0)
    raises("rewards", call, "discounted_returns", backend, torch.zeros(5), torch.zeros(5), 0.9)
    raises("avail_actions", qmix, pr, backend, avail_actions=torch.ones(2, 4, dtype=torch.bool))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", [(3, 0, 4), (3, 2, 0)], ids=["n=0", "K=0"])
def test_zero_agents_or_actions(backend, shape):
    n, K = shape[1], shape[2]
    q = torch.zeros(shape)
    mix = res_core.QMixWeights(torch.zeros(3, n, 2), torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3))
    raises("agent_qs", res_core.qmix_subspace_target, q, q, mix, mix, 1.0, backend=backend)
    raises("agent_qs", res_core.vdn_subspace_target, q, q, 1.0, backend=backend)
    raises("agent_qs", res_core.full_space_target, q, q, mix, mix, 1.0, backend=backend)
    raises("agent_qs", call, "greedy_actions", backend, q)


@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_embedding(backend):
    pr = _pr()
    mix = res_core.QMixWeights(torch.zeros(3, 2, 0), torch.zeros(3, 0), torch.zeros(3, 0), torch.zeros(3))
    raises(["mix", "w1", "E"], qmix, pr, backend, mix=mix)


# --------------------------------------------------------------------------
# dtypes
# --------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("bad", [torch.int64, torch.int32, torch.float16, torch.bool])
def test_integer_or_half_tensors(backend, bad):
    pr = _pr()
    q_bad = pr["q"].to(bad)
    raises("agent_qs", qmix, pr, backend, agent_qs=q_bad)
    raises("target_agent_qs", qmix, pr, backend, target_agent_qs=q_bad)
    raises("agent_qs", vdn, pr, backend, agent_qs=q_bad, target_agent_qs=q_bad)
    raises("agent_qs", full, pr, backend, agent_qs=q_bad)
    raises("agent_qs", call, "greedy_actions", backend, q_bad)
    raises(["mix", "w1"], qmix, pr, backend, mix=pr["mix"]._replace(w1=pr["mix"].w1.to(bad)))
    raises(["target_mix", "b2"], qmix, pr, backend, target_mix=pr["tmix"]._replace(b2=pr["tmix"].b2.to(bad)))
    raises("logits", call, "softmax_value", backend, torch.zeros(3, 4).to(bad), torch.zeros(3, 4), 1.0)
    raises("values", call, "softmax_value", backend, torch.zeros(3, 4), torch.zeros(3, 4).to(bad), 1.0)
    r = torch.zeros(2, 5, 1)
    raises("rewards", call, "discounted_returns", backend, r.to(bad), r, 0.9)
    raises("rewards", call, "lambda_returns", backend, r.to(bad), r, r, r, 0.9, 0.5)
    raises("target_qs", call, "td_lambda_targets", backend, r[:, :4], r[:, :4], r[:, :4], r.to(bad), 0.9, 0.5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float16_rejected_not_silently_cast(backend):
    pr = _pr()
    raises("agent_qs", vdn, pr, backend, agent_qs=pr["q"].half(), target_agent_qs=pr["tq"].half())


@pytest.mark.parametrize("backend", BACKENDS)
def test_not_a_tensor(backend):
    pr = _pr()
    raises("agent_qs", qmix, pr, backend, agent_qs=pr["q"].tolist())
    raises(["mix"], qmix, pr, backend, mix=(1, 2))
    raises("rewards", call, "discounted_returns", backend, [[1.0, 2.0]], torch.ones(1, 2), 0.9)


# --------------------------------------------------------------------------
# avail_actions leaving an agent without actions
# --------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_agent_without_available_action(backend):
    # 7 states, 4 agents: state 5, agent 3 has nothing available
    pr = _pr(lead=(7,), n=4, K=3)
    av = torch.ones(7, 4, 3, dtype=torch.bool)
    av[5, 3] = False
    for fn in (lambda: qmix(pr, backend, avail_actions=av),
               lambda: vdn(pr, backend, avail_actions=av),
               lambda: call("greedy_actions", backend, pr["q"], av)):
        msg = raises("avail_actions", fn)
        nums = re.findall(r"\d+", msg)
        assert "5" in nums and "3" in nums, f"batch index 5 / agent 3 not in {msg!r}"


@pytest.mark.parametrize("backend", BACKENDS)
def test_agent_without_available_action_multi_dim_batch(backend):
    # leading shape (2, 3): state (1, 2) (flat 5), agent 0
    pr = _pr(lead=(2, 3), n=2, K=3)
    av = torch.ones(2, 3, 2, 3, dtype=torch.bool)
    av[1, 2, 0] = False
    msg = raises("avail_actions", qmix, pr, backend, avail_actions=av)
    compact = msg.replace(" ", "")
    assert "(1,2)" in compact or "[1,2]" in compact or re.search(r"\b5\b", msg), msg


# --------------------------------------------------------------------------
# scalars: beta, gamma, lambda
# --------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("beta", [-1.0, -1e-9, math.inf, -math.inf, math.nan])
def test_bad_beta(backend, beta):
    pr = _pr()
    raises("beta", qmix, pr, backend, beta=beta)
    raises("beta", vdn, pr, backend, beta=beta)
    raises("beta", full, pr, backend, beta=beta)
    raises("beta", call, "softmax_value", backend, torch.zeros(3, 4), torch.zeros(3, 4), beta)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gamma", [-0.1, 1.0001, 2.0, math.nan, math.inf])
def test_bad_gamma(backend, gamma):
    r = torch.zeros(2, 5, 1)
    raises("gamma", call, "discounted_returns", backend, r, r, gamma)
    raises("gamma", call, "lambda_returns", backend, r, r, r, r, gamma, 0.5)
    raises("gamma", call, "td_lambda_targets", backend, r[:, :4], r[:, :4], r[:, :4], r, gamma, 0.5)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("lam", [-0.1, 1.5, math.nan, -math.inf])
def test_bad_lambda(backend, lam):
    r = torch.zeros(2, 5, 1)
    raises("td_lambda", call, "lambda_returns", backend, r, r, r, r, 0.9, lam)
    raises("td_lambda", call, "td_lambda_targets", backend, r[:, :4], r[:, :4], r[:, :4], r, 0.9, lam)


@pytest.mark.parametrize("backend", BACKENDS)
def test_boundary_scalars_accepted(backend):
    r = torch.ones(2, 5, 1)
    for g in (0.0, 1.0):
        call("discounted_returns", backend, r, r, g)
        for lam in (0.0, 1.0):
            call("lambda_returns", backend, r, r, 0 * r, r, g, lam)
            call("td_lambda_targets", backend, r[:, :4], 0 * r[:, :4], r[:, :4], r, g, lam)
    pr = _pr()
    qmix(pr, backend, beta=0.0)
    qmix(pr, backend, beta=0)  # a Python int is a fine beta


# --------------------------------------------------------------------------
# backends and sizes
# --------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_rust_backend_with_cuda_tensor():
    pr = _pr()
    cuda = dict(q=pr["q"].cuda(), tq=pr["tq"].cuda(), mix=res_core.QMixWeights(*(x.cuda() for x in pr["mix"])),
                tmix=res_core.QMixWeights(*(x.cuda() for x in pr["tmix"])))
    raises(["backend", "rust", "cuda", "CUDA"], qmix, cuda, "rust")
    raises(["backend", "rust", "cuda", "CUDA"], vdn, cuda, "rust")
    raises(["backend", "rust", "cuda", "CUDA"], full, cuda, "rust")
    # auto on CUDA is the torch path and works
    v, _ = qmix(cuda, "auto")
    assert v.is_cuda


def test_unknown_backend():
    pr = _pr()
    for b in ("numpy", "RUST", "", None):
        raises("backend", qmix, pr, b)
        raises("backend", vdn, pr, b)
        raises("backend", full, pr, b)


@pytest.mark.parametrize("backend", BACKENDS)
def test_full_space_above_max_joint_actions(backend):
    pr = _pr(n=3, K=5)  # 125 joint actions
    raises("max_joint_actions", full, pr, backend, max_joint_actions=124)
    full(pr, backend, max_joint_actions=125)  # exactly at the limit is fine
    # the default limit (65536): 4^9 = 262144 joint actions, refused before any allocation
    big = make_problem(0, (1,), 9, 4, 2, torch.float32)
    raises("max_joint_actions", full, big, backend)
    # K^n overflowing 64 bits must not wrap around into "small"
    huge = make_problem(0, (1,), 40, 3, 1, torch.float32)  # 3^40 > 2^63
    raises("max_joint_actions", full, huge, backend)
    huge = make_problem(0, (1,), 64, 2, 1, torch.float32)  # 2^64 wraps to 0 in u64
    raises("max_joint_actions", full, huge, backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_greedy_out_of_range(backend):
    q = torch.zeros(2, 3, 4)
    raises("greedy", call, "subspace_utilities", backend, q, torch.full((2, 3), 4, dtype=torch.int64))
    raises("greedy", call, "subspace_utilities", backend, q, torch.full((2, 3), -1, dtype=torch.int64))
    raises("greedy", call, "subspace_mask", backend, torch.full((2, 3), 7, dtype=torch.int64),
           torch.ones(2, 3, 4, dtype=torch.bool))
    raises("greedy", call, "subspace_utilities", backend, q, torch.zeros(2, 3))  # float greedy


@pytest.mark.parametrize("backend", BACKENDS)
def test_softmax_mask_excluding_a_whole_row(backend):
    mask = torch.tensor([[True, False], [False, False]])
    raises("mask", call, "softmax_value", backend, torch.zeros(2, 2), torch.zeros(2, 2), 1.0, mask=mask)


@pytest.mark.parametrize("backend", BACKENDS)
def test_large_max_joint_actions_is_fine(backend):
    # a limit above any machine integer only means "no limit" for a small problem
    pr = _pr(n=2, K=3)
    a = full(pr, backend)
    for limit in (2**40, 2**64, 2**100):
        b = full(pr, backend, max_joint_actions=limit)
        assert torch.equal(a, b)
    raises("max_joint_actions", full, pr, backend, max_joint_actions=0)
    raises("max_joint_actions", full, pr, backend, max_joint_actions=-5)


def test_bad_thread_count():
    for bad in (0, -1, 1.5, True, "2", 10**6):
        raises("threads", res_core.set_num_threads, bad)


@pytest.mark.parametrize("backend", BACKENDS)
def test_numpy_and_tensor_scalars_are_numbers(backend):
    import numpy as np

    pr = _pr()
    expected = qmix(pr, backend, beta=0.5)[0]
    for beta in (np.float32(0.5), np.float64(0.5), torch.tensor(0.5)):
        assert torch.equal(qmix(pr, backend, beta=beta)[0], expected)
    r = torch.ones(2, 5, 1)
    assert torch.equal(call("discounted_returns", backend, r, r, np.float64(0.5)), call("discounted_returns", backend, r, r, 0.5))
    raises("beta", qmix, pr, backend, beta=torch.zeros(2))


@pytest.mark.parametrize("backend", BACKENDS)
def test_mixed_dtypes(backend):
    pr = _pr(torch.float32)
    raises("target_agent_qs", qmix, pr, backend, target_agent_qs=pr["tq"].double())
    raises(["mix", "w1"], qmix, pr, backend, mix=res_core.QMixWeights(*(x.double() for x in pr["mix"])))
    raises("values", call, "softmax_value", backend, torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.float64), 1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_subspace_mask_needs_k(backend):
    raises(["n_actions", "avail_actions"], call, "subspace_mask", backend, torch.zeros(2, 3, dtype=torch.int64))


# --------------------------------------------------------------------------
# edge cases where the backends used to disagree (issue 11): each asserts
# both backends against an independent value, or the same exception
# --------------------------------------------------------------------------

import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402

import numpy as np  # noqa: E402

import oracle  # noqa: E402
import res_core.reference as reference  # noqa: E402
from conftest import DTYPES, assert_close, to_np  # noqa: E402


def _same_error(fn, names):
    """fn(backend) raises the same exception type on both backends, naming `names` (a string)."""
    kinds = set()
    for backend in BACKENDS:
        with pytest.raises(ERR) as ei:
            fn(backend)
        assert names in str(ei.value), f"{backend}: {ei.value!r} does not name {names}"
        kinds.add(ei.type)
    assert len(kinds) == 1, f"the backends raise different exceptions: {kinds}"


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("side", ["q", "tq", "both"])
def test_agent_row_of_minus_inf(dtype, side):
    # agent 1 of state 0 (and, for "both", agent 2's target row of state 2) has only -inf
    # utilities: every Q_tot is finite (elu(-inf) = -1), so is the target
    pr = make_problem(3, (4,), 3, 5, 6, dtype)
    if side in ("q", "both"):
        pr["q"][0, 1] = float("-inf")
    if side in ("tq", "both"):
        pr["tq"][0, 1] = float("-inf")
        pr["tq"][2, 2] = float("-inf")
    np_q, np_tq = to_np(pr["q"]), to_np(pr["tq"])
    want, want_greedy, _ = oracle.qmix_subspace_target(np_q, np_tq, pr["np_mix"], pr["np_tmix"], 0.7)
    assert np.isfinite(want).all()
    for backend in BACKENDS:
        values, greedy = qmix(pr, backend, beta=0.7)
        assert_close(values, want, dtype, what=f"{backend}, -inf row on {side}")
        assert np.array_equal(greedy.numpy(), want_greedy)


@pytest.mark.parametrize("dtype", DTYPES)
def test_vdn_target_row_of_minus_inf(dtype):
    # VDN's Q_tot is the sum: a target row of -inf makes every target value -inf (not NaN)
    pr = make_problem(4, (3,), 3, 4, 1, dtype)
    pr["tq"][1, 0] = float("-inf")
    for backend in BACKENDS:
        values, _ = vdn(pr, backend)
        assert values[1].item() == float("-inf"), backend
        assert torch.isfinite(values[[0, 2]]).all(), backend


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", [(3, 0), (3, 0, 1), (0, 0)])
def test_returns_over_zero_steps(backend, shape):
    r = torch.zeros(shape, dtype=torch.float64)
    for out in (call("discounted_returns", backend, r, r, 0.9),
                call("lambda_returns", backend, r, r, r, r, 0.9, 0.5),
                call("td_lambda_targets", backend, r, r, r, torch.zeros(shape[0], 1, 1, dtype=torch.float64), 0.9, 0.5)):
        assert tuple(out.shape)[:2] == shape[:2] and out.numel() == 0 and out.dtype == torch.float64


def _greedy_limit(pr):
    """The beta -> inf limit of the subspace and full-space targets of monotone QMIX (w1, w2 >= 0):
    Q_tot is largest at the greedy joint action (each entry lowers one agent's utility), so the
    softmax puts all weight there: the target network's Q_tot at the greedy joint action."""
    np_q, np_tq = pr["np_q"], pr["np_tq"]
    greedy = oracle.greedy_actions(np_q)
    out = np.zeros(np_q.shape[:-2])
    for idx in np.ndindex(*out.shape):
        w1, b1, w2, b2 = (x[idx] for x in pr["np_tmix"])
        u = [np_tq[idx][b, greedy[idx][b]] for b in range(np_q.shape[-2])]
        out[idx] = oracle.qmix_q_tot(u, w1.tolist(), b1.tolist(), w2.tolist(), float(b2))
    return out


@pytest.mark.parametrize("dtype, beta, scale", [(torch.float32, 1e38, 10.0), (torch.float64, 1e300, 1e10)])
def test_overflowing_beta_gives_the_limit(dtype, beta, scale):
    # beta·Q_tot overflows the dtype (every output was NaN); the softmax is computed as
    # exp(beta·(Q - max Q)), so the result is the beta -> inf limit on both backends
    pr = make_problem(5, (6,), 3, 4, 5, dtype, scale=scale)
    assert beta * float(qmix(pr, "torch", beta=0.0)[0].abs().max()) > torch.finfo(dtype).max
    want = _greedy_limit(pr)
    for backend in BACKENDS:
        assert_close(qmix(pr, backend, beta=beta)[0], want, dtype, what=f"qmix {backend}")
        assert_close(full(pr, backend, beta=beta), want, dtype, what=f"full {backend}")
        # VDN: the greedy joint action's target sum
        vdn_want = np.take_along_axis(pr["np_tq"], oracle.greedy_actions(pr["np_q"])[..., None], -1).sum((-1, -2))
        assert_close(vdn(pr, backend, beta=beta)[0], vdn_want, dtype, what=f"vdn {backend}")
        # softmax_value: the mean of the values at the largest logit (two of them here)
        logits = torch.tensor([[3.0, 5.0, 5.0, -4.0]], dtype=dtype) * scale
        values = torch.tensor([[100.0, 1.0, 2.0, -100.0]], dtype=dtype)
        assert_close(call("softmax_value", backend, logits, values, beta), [1.5], dtype, what=f"softmax {backend}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_beta_infinite_in_the_dtype(backend):
    # 1e39 is a finite float64 but infinite as float32: refused for float32 inputs only
    pr32, pr64 = _pr(torch.float32), _pr(torch.float64)
    for fn in (qmix, vdn, full):
        raises("beta", fn, pr32, backend, beta=1e39)
    assert torch.isfinite(qmix(pr64, backend, beta=1e39)[0]).all()
    assert torch.isfinite(vdn(pr64, backend, beta=1e39)[0]).all()
    assert torch.isfinite(full(pr64, backend, beta=1e39)).all()
    raises("beta", call, "softmax_value", backend, torch.zeros(2, 3), torch.zeros(2, 3), 1e39)
    _same_error(lambda b: qmix(pr32, b, beta=1e39), "beta")


@pytest.mark.parametrize("backend", BACKENDS)
def test_full_space_astronomical_joint_actions(backend):
    # K**n = 2**20000: refused by comparing n·log2 K with the limit's log, no 6000-digit integer
    huge = make_problem(0, (1,), 20000, 2, 1, torch.float32)
    msg = raises("max_joint_actions", full, huge, backend)
    assert "2**20000" in msg
    # and a limit too large to print is printed as its magnitude
    msg = raises("max_joint_actions", full, huge, backend, max_joint_actions=10**5000)
    assert "10**5000" in msg
    _same_error(lambda b: full(huge, b), "max_joint_actions")


def test_full_space_torch_memory_is_bounded_by_chunks(monkeypatch):
    # the torch reference materializes (states, K**n, n) utilities; over a batch it evaluates
    # the states in chunks of at most FULL_SPACE_CHUNK_ELEMENTS (per-state K**n is what
    # max_joint_actions bounds). Shrink the budget so that 25 states need several chunks.
    # the case, B·T = 800 states of K**n = 2**16 (the default limit), E = 32: a few
    # states per chunk (the whole batch was 3.4 GB of utilities in float32)
    per_state = 2**16 * (16 + 2 * 32 + 4)
    assert 1 <= reference.full_space_chunk_states(16, 2, 32) * per_state <= reference.FULL_SPACE_CHUNK_ELEMENTS
    n, k, e = 4, 3, 5
    budget = 4 * k**n * (n + 2 * e + 4)  # 4 states per chunk
    monkeypatch.setattr(reference, "FULL_SPACE_CHUNK_ELEMENTS", budget)
    seen = []
    real_mix = reference.mix_q_tot

    def spy(utilities, mix):
        seen.append(utilities.numel())
        return real_mix(utilities, mix)

    monkeypatch.setattr(reference, "mix_q_tot", spy)
    pr = make_problem(6, (5, 5), n, k, e, torch.float64)
    got = full(pr, "torch", beta=1.5)
    assert seen and max(seen) <= 4 * k**n * n < 25 * k**n * n, seen
    want, _ = oracle.full_space_target(pr["np_q"], pr["np_tq"], pr["np_mix"], pr["np_tmix"], 1.5)
    assert_close(got, want, torch.float64, what="chunked torch")
    assert_close(full(pr, "rust", beta=1.5), want, torch.float64, what="rust")


@pytest.mark.parametrize("backend", BACKENDS)
def test_n_actions_must_be_an_integer(backend):
    g = torch.zeros(4, 3, dtype=torch.int64)
    for bad in (2.7, 3.0, True, "3", torch.tensor(3.0)):
        raises("n_actions", call, "subspace_mask", backend, g, n_actions=bad)
    for bad in (0, -2):
        raises("n_actions", call, "subspace_mask", backend, g, n_actions=bad)
    _same_error(lambda b: call("subspace_mask", b, g, n_actions=2.7), "n_actions")
    # an integer of any integral type is fine, and the mask is the oracle's
    g = torch.tensor([[0, 2, 1], [1, 1, 0]])
    for ok in (3, np.int64(3)):
        got = call("subspace_mask", backend, g, n_actions=ok, dedup=True)
        assert np.array_equal(got.numpy(), oracle.subspace_mask(g.numpy(), 3, dedup=True))


@pytest.mark.parametrize("backend", BACKENDS)
def test_n_actions_beyond_the_address_space(backend):
    # 12·2**62 mask entries: a ValueError naming n_actions before any allocation
    g = torch.zeros(4, 3, dtype=torch.int64)
    _same_error(lambda b: call("subspace_mask", b, g, n_actions=2**62), "n_actions")
    _same_error(lambda b: call("subspace_mask", b, g, n_actions=10**30), "n_actions")


def test_refused_allocation_is_a_memory_error_not_an_abort():
    # 4·3·10**14 bytes exceed the 47-bit address space, so the allocation fails whatever the
    # overcommit policy (10**12, the case, aborted the interpreter with rc 134)
    script = textwrap.dedent("""
        import torch, res_core
        g = torch.zeros(4, 3, dtype=torch.long)
        try:
            res_core.subspace_mask(g, n_actions=10**14, backend="rust")
        except MemoryError as e:
            print("rust:", type(e).__name__, e)
        try:
            res_core.subspace_mask(g, n_actions=10**14, backend="torch")
        except (MemoryError, RuntimeError) as e:
            print("torch:", type(e).__name__)
        print("alive:", res_core.subspace_mask(g, n_actions=3).shape)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    rust = next(line for line in lines if line.startswith("rust:"))
    assert "MemoryError" in rust and "n_actions" in rust, rust
    assert any(line.startswith("torch:") for line in lines), done.stdout
    assert "alive: torch.Size([4, 3, 3])" in lines, done.stdout


def test_an_empty_result_numpy_cannot_shape_is_a_value_error_not_a_crash():
    # no states, but (n, K, n) = 2**61 float64 entries per state: numpy refuses such an array
    # even empty, so the native module must refuse it first (a crash otherwise: in a subprocess)
    script = textwrap.dedent("""
        import numpy as np
        from res_core import _core
        q, g = np.zeros((0, 2**20, 2**21)), np.zeros((0, 2**20), np.int64)
        try:
            _core.subspace_utilities(q, g)
        except ValueError as e:
            print("refused:", e)
        print("empty:", _core.subspace_utilities(q[:, :2**10, :2**10].copy(), g[:, :2**10].copy()).shape)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert "refused: subspace_utilities: an output of shape [0, 1048576, 2097152, 1048576] exceeds the address space" \
        in done.stdout, done.stdout
    assert "empty: (0, 1024, 1024, 1024)" in done.stdout, done.stdout
