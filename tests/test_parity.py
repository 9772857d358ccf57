"""Parity of both backends ("rust", "torch") with the float64 brute-force oracle.

Tolerances are the issue's: float64 1e-10*(1+|ref|), float32 1e-4*(1+|ref|),
plus the oracle's conditioning allowance (tests/oracle.py) which is ~0 except
where beta times the logits' rounding error is large on a non-saturated softmax.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import oracle
import res_core
from conftest import BACKENDS, DTYPES, EPS, assert_close, call, make_problem, noncontig, random_avail, to_np

BETAS = [0.0, 1e-3, 0.05, 5.0, 1e4]
_ORACLE_CACHE: dict = {}
LEADS = [(1,), (3,), (2, 3), (2, 1, 2), (5,)]


@st.composite
def problem_params(draw, max_n=4, max_k=5, max_e=4):
    return dict(
        seed=draw(st.integers(0, 2**31 - 1)),
        lead=draw(st.sampled_from(LEADS)),
        n=draw(st.integers(1, max_n)),
        K=draw(st.integers(1, max_k)),
        E=draw(st.integers(1, max_e)),
        scale=draw(st.sampled_from([1.0, 1e4])),
        ties=draw(st.booleans()),
        avail=draw(st.booleans()),
        non_contiguous=draw(st.booleans()),
        double=draw(st.booleans()),
        beta=draw(st.sampled_from(BETAS)),
        dedup=draw(st.booleans()),
    )


def _problem(p, dtype, **over):
    kw = {k: p[k] for k in ("scale", "ties", "avail", "non_contiguous", "double")}
    kw.update(over)
    return make_problem(p["seed"], p["lead"], p["n"], p["K"], p["E"], dtype, **kw)


def _mask_kwargs_for_K(K):
    """subspace_mask has no K when avail_actions is None: find the library's name for it."""
    params = inspect.signature(res_core.subspace_mask).parameters
    for name in ("n_actions", "num_actions", "actions", "K", "k"):
        if name in params:
            return {name: K}
    return None


# --------------------------------------------------------------------------
# greedy_actions / subspace_utilities / subspace_mask: exact
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(p=problem_params(max_k=6))
def test_greedy_actions_exact(backend, dtype, p):
    pr = _problem(p, dtype)
    g = call("greedy_actions", backend, pr["q"], pr["avail"])
    assert g.dtype == torch.int64
    assert tuple(g.shape) == p["lead"] + (p["n"],)
    np.testing.assert_array_equal(g.numpy(), oracle.greedy_actions(pr["np_q"], pr["np_avail"]))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_greedy_ties_go_to_lowest_index(backend, dtype):
    q = torch.tensor([[[1.0, 3.0, 3.0, 0.0], [2.0, 2.0, 2.0, 2.0], [5.0, 1.0, 5.0, 5.0]]], dtype=dtype)
    g = call("greedy_actions", backend, q)
    assert g.tolist() == [[1, 0, 0]]
    av = torch.tensor([[[True, False, True, True], [False, False, True, True], [False, True, True, True]]])
    g = call("greedy_actions", backend, q, av)
    assert g.tolist() == [[2, 2, 2]]
    # the best action unavailable: argmax over what is left
    av = torch.tensor([[[True, False, False, True], [True] * 4, [False, True, False, False]]])
    assert call("greedy_actions", backend, q, av).tolist() == [[0, 0, 1]]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(p=problem_params())
def test_subspace_utilities_exact(backend, dtype, p):
    pr = _problem(p, dtype)
    greedy = torch.tensor(oracle.greedy_actions(pr["np_q"], pr["np_avail"]))
    u = call("subspace_utilities", backend, pr["q"], greedy)
    n, K = p["n"], p["K"]
    assert u.dtype == dtype
    assert tuple(u.shape) == p["lead"] + (n, K, n)
    # pure gathers: bitwise equal to the inputs
    np.testing.assert_array_equal(to_np(u), oracle.subspace_utilities(pr["np_q"], greedy.numpy()))


@pytest.mark.parametrize("backend", BACKENDS)
@given(p=problem_params(max_k=6))
def test_subspace_mask_exact(backend, p):
    pr = _problem(p, torch.float64)
    n, K = p["n"], p["K"]
    greedy_np = oracle.greedy_actions(pr["np_q"], pr["np_avail"])
    greedy = torch.tensor(greedy_np)
    if pr["avail"] is None:
        kw = _mask_kwargs_for_K(K)
        if kw is None:
            # no K argument: the mask can only be built from avail_actions
            av = torch.ones(p["lead"] + (n, K), dtype=torch.bool)
            m = call("subspace_mask", backend, greedy, av, dedup=p["dedup"])
        else:
            m = call("subspace_mask", backend, greedy, None, dedup=p["dedup"], **kw)
    else:
        m = call("subspace_mask", backend, greedy, pr["avail"], dedup=p["dedup"])
    assert m.dtype == torch.bool
    assert tuple(m.shape) == p["lead"] + (n, K)
    np.testing.assert_array_equal(m.numpy(), oracle.subspace_mask(greedy_np, K, pr["np_avail"], p["dedup"]))
    if p["dedup"]:
        # the greedy joint action counts exactly once per state
        for idx in np.ndindex(*p["lead"]):
            copies = sum(bool(m[idx + (a, int(greedy_np[idx + (a,)]))]) for a in range(n))
            assert copies == 1


def test_subspace_mask_hand_case():
    # n=3, K=2, greedy (1, 0, 1): dedup keeps agent 0's greedy entry only
    greedy = torch.tensor([[1, 0, 1]])
    av = torch.ones(1, 3, 2, dtype=torch.bool)
    for backend in BACKENDS:
        m = call("subspace_mask", backend, greedy, av, dedup=True)
        assert m.tolist() == [[[True, True], [False, True], [True, False]]]
        m = call("subspace_mask", backend, greedy, av, dedup=False)
        assert m.tolist() == [[[True, True]] * 3]
        av2 = torch.tensor([[[False, True], [True, True], [True, False]]])
        m = call("subspace_mask", backend, greedy, av2, dedup=False)
        assert m.tolist() == av2.tolist()


# --------------------------------------------------------------------------
# softmax_value
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(
    seed=st.integers(0, 2**31 - 1),
    lead=st.sampled_from(LEADS),
    m=st.integers(1, 12),
    beta=st.sampled_from(BETAS),
    scale=st.sampled_from([1.0, 1e4]),
    use_mask=st.booleans(),
    ties=st.booleans(),
    nc=st.booleans(),
)
def test_softmax_value_parity(backend, dtype, seed, lead, m, beta, scale, use_mask, ties, nc):
    rng = np.random.default_rng(seed)
    shape = lead + (m,)
    lg = (rng.integers(-2, 3, size=shape).astype(float) if ties else rng.standard_normal(shape)) * scale
    vs = rng.standard_normal(shape) * scale
    mask = random_avail(rng, shape, p=0.5) if use_mask else None
    lg_t, vs_t = torch.tensor(lg, dtype=dtype), torch.tensor(vs, dtype=dtype)
    mask_t = None if mask is None else torch.tensor(mask)
    if nc:
        lg_t, vs_t = noncontig(lg_t), noncontig(vs_t)
        mask_t = None if mask_t is None else noncontig(mask_t)
    got = call("softmax_value", backend, lg_t, vs_t, beta, mask=mask_t)
    assert got.dtype == dtype and tuple(got.shape) == lead
    lg64, vs64 = to_np(lg_t), to_np(vs_t)
    ref = np.zeros(lead)
    extra = np.zeros(lead)
    eps = EPS[dtype]
    for idx in np.ndindex(*lead):
        keep = [i for i in range(m) if mask is None or mask[idx + (i,)]]
        logits = [float(lg64[idx + (i,)]) for i in keep]
        values = [float(vs64[idx + (i,)]) for i in keep]
        d_logit = 4 * eps * max(abs(x) for x in logits)
        d_value = eps * (m + 8) * max(abs(x) for x in values)
        ref[idx], extra[idx] = oracle._softmax_with_cond(logits, values, beta, d_logit, d_value)
        # the plain scalar oracle agrees with the conditioned one
        assert math.isclose(ref[idx], oracle.softmax_value_scalar(logits, values, beta), rel_tol=1e-12,
                            abs_tol=1e-12 * scale)
    assert_close(got, ref, dtype, extra, what="softmax_value")


@pytest.mark.parametrize("backend", BACKENDS)
def test_softmax_value_hand_cases(backend):
    lg = torch.tensor([[0.0, math.log(3.0)], [1.0, 1.0]], dtype=torch.float64)
    vs = torch.tensor([[4.0, 8.0], [2.0, 6.0]], dtype=torch.float64)
    # beta=1: weights 1/4, 3/4 -> 1 + 6 = 7; second row uniform -> 4
    got = call("softmax_value", backend, lg, vs, 1.0)
    np.testing.assert_allclose(got.numpy(), [7.0, 4.0], rtol=1e-14)
    # mask out entry 1 of row 0 -> 4
    mask = torch.tensor([[True, False], [True, True]])
    got = call("softmax_value", backend, lg, vs, 1.0, mask=mask)
    np.testing.assert_allclose(got.numpy(), [4.0, 4.0], rtol=1e-14)
    # beta=0: plain mean
    got = call("softmax_value", backend, lg, vs, 0.0)
    np.testing.assert_allclose(got.numpy(), [6.0, 4.0], rtol=1e-14)
    # huge logits are max-shifted: no overflow
    big = torch.tensor([[1e6, 1e6 - math.log(3.0)]], dtype=torch.float64)
    got = call("softmax_value", backend, big, torch.tensor([[8.0, 4.0]], dtype=torch.float64), 1.0)
    np.testing.assert_allclose(got.numpy(), [7.0], rtol=1e-9)


# --------------------------------------------------------------------------
# fused targets
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(p=problem_params())
def test_qmix_subspace_target_parity(backend, dtype, p):
    pr = _problem(p, dtype)
    values, greedy = res_core.qmix_subspace_target(
        pr["q"], pr["tq"], pr["mix"], pr["tmix"], p["beta"],
        avail_actions=pr["avail"], dedup=p["dedup"], backend=backend)
    ref, ref_g, extra = oracle.qmix_subspace_target(
        pr["np_q"], pr["np_tq"], pr["np_mix"], pr["np_tmix"], p["beta"],
        avail=pr["np_avail"], dedup=p["dedup"], eps=EPS[dtype])
    assert values.dtype == dtype and greedy.dtype == torch.int64
    assert tuple(values.shape) == p["lead"] and tuple(greedy.shape) == p["lead"] + (p["n"],)
    np.testing.assert_array_equal(greedy.numpy(), ref_g)
    assert_close(values, ref, dtype, extra, what=f"qmix_subspace_target[{backend}]")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(p=problem_params())
def test_vdn_subspace_target_parity(backend, dtype, p):
    pr = _problem(p, dtype)
    values, greedy = res_core.vdn_subspace_target(
        pr["q"], pr["tq"], p["beta"], avail_actions=pr["avail"], dedup=p["dedup"], backend=backend)
    ref, ref_g, extra = oracle.vdn_subspace_target(
        pr["np_q"], pr["np_tq"], p["beta"], avail=pr["np_avail"], dedup=p["dedup"], eps=EPS[dtype])
    assert values.dtype == dtype and greedy.dtype == torch.int64
    assert tuple(values.shape) == p["lead"]
    np.testing.assert_array_equal(greedy.numpy(), ref_g)
    assert_close(values, ref, dtype, extra, what=f"vdn_subspace_target[{backend}]")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(p=problem_params(max_n=4, max_k=4, max_e=3))
def test_full_space_target_parity(backend, dtype, p):
    pr = _problem(p, dtype, avail=False)
    values = res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], p["beta"], backend=backend)
    ref, extra = oracle.full_space_target(pr["np_q"], pr["np_tq"], pr["np_mix"], pr["np_tmix"], p["beta"],
                                          eps=EPS[dtype])
    assert values.dtype == dtype and tuple(values.shape) == p["lead"]
    assert_close(values, ref, dtype, extra, what=f"full_space_target[{backend}]")


@pytest.mark.parametrize("backend", BACKENDS)
def test_extreme_shapes_n1_k1_e1(backend):
    """n = 1, K = 1, E = 1 together and separately, both dtypes."""
    for dtype in DTYPES:
        for n, K, E in [(1, 1, 1), (1, 5, 1), (4, 1, 1), (1, 1, 6), (3, 4, 1)]:
            pr = make_problem(7 * n + K + E, (4,), n, K, E, dtype)
            for dedup in (False, True):
                v, g = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 0.05,
                                                     dedup=dedup, backend=backend)
                ref, ref_g, extra = oracle.qmix_subspace_target(pr["np_q"], pr["np_tq"], pr["np_mix"],
                                                                pr["np_tmix"], 0.05, dedup=dedup, eps=EPS[dtype])
                np.testing.assert_array_equal(g.numpy(), ref_g)
                assert_close(v, ref, dtype, extra, what=f"qmix n={n} K={K} E={E}")
            if K == 1:
                # a single joint action: the target is exactly Q_tot(target_mix) at it
                vf = res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, backend=backend)
                assert_close(vf, ref, dtype, extra, what="full K=1")


@pytest.mark.parametrize("backend", BACKENDS)
def test_dedup_irrelevant_for_single_agent(backend):
    pr = make_problem(3, (6,), 1, 5, 3, torch.float64)
    a, _ = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, dedup=False, backend=backend)
    b, _ = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, dedup=True, backend=backend)
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-12)
    # and with n = 1 the subspace *is* the full space
    f = res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, backend=backend)
    np.testing.assert_allclose(a.numpy(), f.numpy(), rtol=1e-10)


# --------------------------------------------------------------------------
# hand-computed cases
# --------------------------------------------------------------------------


def _hand_qmix(dtype):
    # n=2, K=2, E=1.  agent_qs: agent 0 = [1, 0], agent 1 = [0, 2]  -> greedy (0, 1).
    # mix: w1 = [[1], [2]], b1 = [-3], w2 = [2], b2 = 1:
    #   Q_tot(u0, u1) = 2*elu(u0 + 2*u1 - 3) + 1
    #   (0,1): h = 1 + 4 - 3 = 2      -> Q = 5
    #   (1,1): h = 0 + 4 - 3 = 1      -> Q = 3
    #   (0,0): h = 1 + 0 - 3 = -2     -> Q = 2(e^-2 - 1) + 1 = 2e^-2 - 1
    #   (1,0): h = -3                 -> Q = 2e^-3 - 1         (not in the subspace)
    # subspace rows: agent 0: (0,1), (1,1); agent 1: (0,0), (0,1)
    # target_mix: w1 = [[1],[1]], b1 = [0], w2 = [1], b2 = 0 and target_agent_qs
    # agent 0 = [1, 2], agent 1 = [3, 5]: all h >= 0 so Q_tot = u0 + u1:
    #   (0,1) -> 6, (1,1) -> 7, (0,0) -> 4, (1,0) -> 5
    q = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]], dtype=dtype)
    tq = torch.tensor([[[1.0, 2.0], [3.0, 5.0]]], dtype=dtype)
    mix = res_core.QMixWeights(torch.tensor([[[1.0], [2.0]]], dtype=dtype), torch.tensor([[-3.0]], dtype=dtype),
                               torch.tensor([[2.0]], dtype=dtype), torch.tensor([1.0], dtype=dtype))
    tmix = res_core.QMixWeights(torch.tensor([[[1.0], [1.0]]], dtype=dtype), torch.tensor([[0.0]], dtype=dtype),
                                torch.tensor([[1.0]], dtype=dtype), torch.tensor([0.0], dtype=dtype))
    return q, tq, mix, tmix


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_hand_computed_qmix(backend, dtype):
    q, tq, mix, tmix = _hand_qmix(dtype)
    tol = dict(rtol=1e-6 if dtype == torch.float32 else 1e-13, atol=0)
    e = math.exp
    c = 2 * e(-2) - 1  # Q_tot of (0,0)
    # beta = 0: plain means of the target values
    v, g = res_core.qmix_subspace_target(q, tq, mix, tmix, 0.0, dedup=True, backend=backend)
    assert g.tolist() == [[0, 1]]
    np.testing.assert_allclose(v.numpy(), [(6 + 7 + 4) / 3], **tol)
    v, _ = res_core.qmix_subspace_target(q, tq, mix, tmix, 0.0, dedup=False, backend=backend)
    np.testing.assert_allclose(v.numpy(), [(6 + 7 + 4 + 6) / 4], **tol)
    # beta = 1, double estimators: weights e^5, e^3, e^c (, e^5 again without dedup)
    v, _ = res_core.qmix_subspace_target(q, tq, mix, tmix, 1.0, dedup=True, backend=backend)
    exp_dedup = (6 * e(5) + 7 * e(3) + 4 * e(c)) / (e(5) + e(3) + e(c))
    np.testing.assert_allclose(v.numpy(), [exp_dedup], **tol)
    v, _ = res_core.qmix_subspace_target(q, tq, mix, tmix, 1.0, dedup=False, backend=backend)
    exp_nodedup = (12 * e(5) + 7 * e(3) + 4 * e(c)) / (2 * e(5) + e(3) + e(c))
    np.testing.assert_allclose(v.numpy(), [exp_nodedup], **tol)
    # single estimator (current tensors twice), beta = 1: values are the logits themselves
    v, _ = res_core.qmix_subspace_target(q, q, mix, mix, 1.0, dedup=True, backend=backend)
    exp_single = (5 * e(5) + 3 * e(3) + c * e(c)) / (e(5) + e(3) + e(c))
    np.testing.assert_allclose(v.numpy(), [exp_single], **tol)
    # full space adds joint action (1,0): logit 2e^-3 - 1, value 5
    d = 2 * e(-3) - 1
    v = res_core.full_space_target(q, tq, mix, tmix, 1.0, backend=backend)
    exp_full = (6 * e(5) + 7 * e(3) + 4 * e(c) + 5 * e(d)) / (e(5) + e(3) + e(c) + e(d))
    np.testing.assert_allclose(v.numpy(), [exp_full], **tol)
    v = res_core.full_space_target(q, tq, mix, tmix, 0.0, backend=backend)
    np.testing.assert_allclose(v.numpy(), [(6 + 7 + 4 + 5) / 4], **tol)
    # avail: agent 1's action 1 unavailable -> greedy (0, 0); subspace
    # agent 0: (0,0) Q=c val 4, (1,0) Q=d val 5; agent 1: (0,0) [dup], (0,1) unavailable
    av = torch.tensor([[[True, True], [True, False]]])
    v, g = res_core.qmix_subspace_target(q, tq, mix, tmix, 1.0, avail_actions=av, dedup=True, backend=backend)
    assert g.tolist() == [[0, 0]]
    np.testing.assert_allclose(v.numpy(), [(4 * e(c) + 5 * e(d)) / (e(c) + e(d))], **tol)
    v, g = res_core.qmix_subspace_target(q, tq, mix, tmix, 1.0, avail_actions=av, dedup=False, backend=backend)
    np.testing.assert_allclose(v.numpy(), [(8 * e(c) + 5 * e(d)) / (2 * e(c) + e(d))], **tol)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_hand_computed_vdn(backend, dtype):
    # agent_qs [[1, 0], [0, 2]] -> greedy (0, 1); logits (sum of utilities):
    # (0,1) 3, (1,1) 2, (0,0) 1 [, (0,1) 3 again]; target [[1,2],[3,5]] values 6, 7, 4 [, 6].
    # beta = ln 2: weights 8, 4, 2 [, 8]:  dedup (48+28+8)/14 = 6, no dedup 132/22 = 6
    # beta = 0: dedup 17/3, no dedup 23/4
    q = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]], dtype=dtype)
    tq = torch.tensor([[[1.0, 2.0], [3.0, 5.0]]], dtype=dtype)
    tol = dict(rtol=1e-6 if dtype == torch.float32 else 1e-13)
    for beta, dedup, want in [(0.0, True, 17 / 3), (0.0, False, 23 / 4), (math.log(2), True, 6.0),
                              (math.log(2), False, 6.0)]:
        v, g = res_core.vdn_subspace_target(q, tq, beta, dedup=dedup, backend=backend)
        assert g.tolist() == [[0, 1]]
        np.testing.assert_allclose(v.numpy(), [want], **tol)
    # beta = ln 3 single estimator, dedup: logits 3, 2, 1 -> weights 27, 9, 3: (81+18+3)/39
    v, _ = res_core.vdn_subspace_target(q, q, math.log(3), dedup=True, backend=backend)
    np.testing.assert_allclose(v.numpy(), [102 / 39], **tol)


# --------------------------------------------------------------------------
# API contract: auto backend, reference module, leading shapes, grads, NaN
# --------------------------------------------------------------------------


def test_auto_is_rust_on_cpu_and_reference_is_torch_backend():
    for dtype in DTYPES:
        pr = make_problem(11, (17,), 3, 4, 5, dtype, avail=True)
        args = (pr["q"], pr["tq"], pr["mix"], pr["tmix"], 0.7)
        a = res_core.qmix_subspace_target(*args, avail_actions=pr["avail"], backend="auto")
        r = res_core.qmix_subspace_target(*args, avail_actions=pr["avail"], backend="rust")
        t = res_core.qmix_subspace_target(*args, avail_actions=pr["avail"], backend="torch")
        ref = res_core.reference.qmix_subspace_target(*args, avail_actions=pr["avail"])
        assert torch.equal(a[0], r[0]) and torch.equal(a[1], r[1])
        assert torch.equal(t[0], ref[0]) and torch.equal(t[1], ref[1])
        a = res_core.vdn_subspace_target(pr["q"], pr["tq"], 0.7, backend="auto")
        r = res_core.vdn_subspace_target(pr["q"], pr["tq"], 0.7, backend="rust")
        assert torch.equal(a[0], r[0])
        a = res_core.full_space_target(*args, backend="auto")
        r = res_core.full_space_target(*args, backend="rust")
        assert torch.equal(a, r)


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_leading_dims(backend):
    """agent_qs (n, K) and weights without a batch dim: a single state."""
    pr = make_problem(5, (1,), 3, 4, 2, torch.float64, avail=True)
    q, tq = pr["q"][0], pr["tq"][0]
    mix = res_core.QMixWeights(*(x[0] for x in pr["mix"]))
    tmix = res_core.QMixWeights(*(x[0] for x in pr["tmix"]))
    v, g = res_core.qmix_subspace_target(q, tq, mix, tmix, 5.0, avail_actions=pr["avail"][0], backend=backend)
    v1, g1 = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0,
                                           avail_actions=pr["avail"], backend=backend)
    assert v.shape == () and tuple(g.shape) == (3,)
    np.testing.assert_allclose(v.numpy(), v1[0].numpy(), rtol=1e-12)
    assert torch.equal(g, g1[0])
    vv, _ = res_core.vdn_subspace_target(q, tq, 5.0, backend=backend)
    assert vv.shape == ()
    vf = res_core.full_space_target(q, tq, mix, tmix, 5.0, backend=backend)
    assert vf.shape == ()
    assert tuple(call("greedy_actions", backend, q).shape) == (3,)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_batch_returns_empty(backend, dtype):
    for lead in [(0,), (2, 0), (0, 3)]:
        pr = make_problem(0, lead, 3, 4, 2, dtype)
        v, g = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 1.0, backend=backend)
        assert tuple(v.shape) == lead and v.dtype == dtype
        assert tuple(g.shape) == lead + (3,) and g.dtype == torch.int64
        v, g = res_core.vdn_subspace_target(pr["q"], pr["tq"], 1.0, backend=backend)
        assert tuple(v.shape) == lead and tuple(g.shape) == lead + (3,)
        v = res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 1.0, backend=backend)
        assert tuple(v.shape) == lead and v.dtype == dtype
        g = call("greedy_actions", backend, pr["q"])
        assert tuple(g.shape) == lead + (3,)
        u = call("subspace_utilities", backend, pr["q"], g)
        assert tuple(u.shape) == lead + (3, 4, 3)
        m = call("subspace_mask", backend, g, torch.ones(lead + (3, 4), dtype=torch.bool), dedup=True)
        assert tuple(m.shape) == lead + (3, 4)
        s = call("softmax_value", backend, torch.zeros(lead + (5,), dtype=dtype),
                 torch.zeros(lead + (5,), dtype=dtype), 1.0)
        assert tuple(s.shape) == lead and s.dtype == dtype


@pytest.mark.parametrize("backend", BACKENDS)
def test_requires_grad_inputs_give_no_graph(backend):
    pr = make_problem(9, (6,), 3, 4, 3, torch.float32)
    q = pr["q"].clone().requires_grad_(True)
    tq = pr["tq"].clone().requires_grad_(True)
    mix = res_core.QMixWeights(*(x.clone().requires_grad_(True) for x in pr["mix"]))
    tmix = res_core.QMixWeights(*(x.clone().requires_grad_(True) for x in pr["tmix"]))
    v, g = res_core.qmix_subspace_target(q, tq, mix, tmix, 5.0, backend=backend)
    v0, g0 = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, backend=backend)
    assert not v.requires_grad and v.grad_fn is None
    assert torch.equal(v, v0) and torch.equal(g, g0)
    v, _ = res_core.vdn_subspace_target(q, tq, 5.0, backend=backend)
    assert not v.requires_grad and v.grad_fn is None
    v = res_core.full_space_target(q, tq, mix, tmix, 5.0, backend=backend)
    assert not v.requires_grad and v.grad_fn is None
    u = call("subspace_utilities", backend, q, g)
    assert not u.requires_grad
    s = call("softmax_value", backend, q[..., 0], tq[..., 0], 1.0)
    assert not s.requires_grad and s.grad_fn is None


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("where", ["agent_qs", "target_agent_qs"])
def test_nan_propagates_to_exactly_the_affected_states(backend, dtype, where):
    B, n, K, E = 9, 3, 4, 4
    pr = make_problem(21, (B,), n, K, E, dtype)
    clean_q = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, backend=backend)[0]
    clean_vdn = res_core.vdn_subspace_target(pr["q"], pr["tq"], 5.0, backend=backend)[0]
    clean_full = res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, backend=backend)
    bad_states = [1, 4, 8]
    q, tq = pr["q"].clone(), pr["tq"].clone()
    target = q if where == "agent_qs" else tq
    # a NaN at a greedy entry, at a non-greedy entry, and at the last agent
    greedy = call("greedy_actions", backend, pr["q"])
    target[1, 0, int(greedy[1, 0])] = float("nan")
    target[4, 1, (int(greedy[4, 1]) + 1) % K] = float("nan")
    target[8, n - 1, K - 1] = float("nan")
    for name, got, clean in [
        ("qmix", res_core.qmix_subspace_target(q, tq, pr["mix"], pr["tmix"], 5.0, backend=backend)[0], clean_q),
        ("qmix-dedup", res_core.qmix_subspace_target(q, tq, pr["mix"], pr["tmix"], 5.0, dedup=True,
                                                     backend=backend)[0], None),
        ("vdn", res_core.vdn_subspace_target(q, tq, 5.0, backend=backend)[0], clean_vdn),
        ("full", res_core.full_space_target(q, tq, pr["mix"], pr["tmix"], 5.0, backend=backend), clean_full),
    ]:
        isnan = torch.isnan(got)
        assert isnan.tolist() == [s in bad_states for s in range(B)], f"{name}: NaN at {isnan.tolist()}"
        if clean is not None:
            ok = [s for s in range(B) if s not in bad_states]
            assert torch.equal(got[ok], clean[ok]), f"{name}: clean states changed"


@pytest.mark.parametrize("backend", BACKENDS)
def test_inputs_are_not_modified(backend):
    pr = make_problem(77, (5,), 3, 4, 3, torch.float32, avail=True, non_contiguous=True)
    tensors = [pr["q"], pr["tq"], *pr["mix"], *pr["tmix"], pr["avail"]]
    before = [t.clone() for t in tensors]
    res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, avail_actions=pr["avail"],
                                  dedup=True, backend=backend)
    res_core.vdn_subspace_target(pr["q"], pr["tq"], 5.0, avail_actions=pr["avail"], backend=backend)
    res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, backend=backend)
    g = call("greedy_actions", backend, pr["q"], pr["avail"])
    g0 = g.clone()
    call("subspace_utilities", backend, pr["q"], g)
    call("subspace_mask", backend, g, pr["avail"], dedup=True)
    for t, b in zip(tensors, before):
        assert torch.equal(t, b)
    assert torch.equal(g, g0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_greedy_is_always_an_available_action(backend, dtype):
    """Even when the available actions' utilities are -inf (or the unavailable ones larger):
    the argmax runs over available actions only."""
    inf = float("inf")
    q = torch.tensor([[[-inf, -inf, -inf], [5.0, -inf, 1.0], [9.0, 9.0, -inf]]], dtype=dtype)
    av = torch.tensor([[[False, True, True], [False, True, False], [False, False, True]]])
    assert call("greedy_actions", backend, q, av).tolist() == [[1, 1, 2]]
    _, g = res_core.vdn_subspace_target(q, q, 1.0, avail_actions=av, backend=backend)
    assert g.tolist() == [[1, 1, 2]]


@pytest.mark.parametrize("backend", BACKENDS)
def test_integer_avail_actions_like_pymarl(backend):
    """PyMARL stores avail_actions as integer 0/1 tensors: same results as bool."""
    pr = make_problem(31, (4, 3), 3, 5, 4, torch.float32, avail=True)
    a = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, avail_actions=pr["avail"],
                                      dedup=True, backend=backend)
    for dt in (torch.int64, torch.int32, torch.uint8):
        b = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0,
                                          avail_actions=pr["avail"].to(dt), dedup=True, backend=backend)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
        assert torch.equal(call("greedy_actions", backend, pr["q"], pr["avail"].to(dt)), a[1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_views_offsets_and_broadcast_weights(backend):
    """Storage offsets, transposed layouts and stride-0 (expanded) mixing weights."""
    dtype = torch.float64
    pr = make_problem(5, (6,), 3, 4, 5, dtype)
    want = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 0.5, backend=backend)[0]
    # offset views: the same data at the end of a larger buffer
    big_q = torch.cat([torch.randn(2, 3, 4, dtype=dtype), pr["q"]])[2:]
    assert big_q.storage_offset() > 0
    # transposed storage: (6, 4, 3) buffer viewed as (6, 3, 4)
    t_tq = pr["tq"].transpose(1, 2).contiguous().transpose(1, 2)
    assert not t_tq.is_contiguous()
    got = res_core.qmix_subspace_target(big_q, t_tq, pr["mix"], pr["tmix"], 0.5, backend=backend)[0]
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-12)
    # one set of weights for every state, expanded (stride 0)
    one = res_core.QMixWeights(*(x[:1] for x in pr["mix"]))
    expanded = res_core.QMixWeights(*(x.expand(6, *x.shape[1:]) for x in one))
    repeated = res_core.QMixWeights(*(x.repeat(6, *([1] * (x.dim() - 1))) for x in one))
    a = res_core.qmix_subspace_target(pr["q"], pr["tq"], expanded, expanded, 0.5, backend=backend)[0]
    b = res_core.qmix_subspace_target(pr["q"], pr["tq"], repeated, repeated, 0.5, backend=backend)[0]
    assert torch.equal(a, b)
    a = res_core.full_space_target(pr["q"], pr["tq"], expanded, expanded, 0.5, backend=backend)
    b = res_core.full_space_target(pr["q"], pr["tq"], repeated, repeated, 0.5, backend=backend)
    assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", DTYPES)
def test_backends_agree_with_each_other(dtype):
    """rust vs torch directly (both also match the oracle): same greedy, values within tolerance."""
    pr = make_problem(8, (64,), 4, 6, 8, dtype, avail=True)
    for dedup in (False, True):
        r = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, avail_actions=pr["avail"],
                                          dedup=dedup, backend="rust")
        t = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 5.0, avail_actions=pr["avail"],
                                          dedup=dedup, backend="torch")
        assert torch.equal(r[1], t[1])
        assert_close(r[0], to_np(t[0]), dtype, what="rust vs torch")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_softmax_weights_across_the_whole_exponent_range(backend, dtype):
    """Logit gaps from 0 down past the underflow threshold: every weight exp(z - max) matters
    at its own scale (one row per window of gaps), so a poor exp shows up."""
    lo = -760.0 if dtype == torch.float64 else -110.0
    starts = np.linspace(lo, 0.0, 60)
    rows = []
    for s in starts:
        # the max (0) plus a spread of gaps below it, so weights near exp(s) matter
        rows.append(np.concatenate([[0.0], s + np.linspace(-1.0, 1.0, 15)]))
    lg = np.minimum(np.array(rows), 0.0)
    rng = np.random.default_rng(0)
    vs = rng.standard_normal(lg.shape)
    # values: make the non-max entries dominate by putting the max-logit value at 0
    vs[:, 0] = 0.0
    lg_t, vs_t = torch.tensor(lg, dtype=dtype), torch.tensor(vs, dtype=dtype)
    got = call("softmax_value", backend, lg_t, vs_t, 1.0)
    ref = oracle.softmax_value(to_np(lg_t), to_np(vs_t), 1.0)
    # relative to the size of the tail contribution itself (not to 1 + |ref|)
    tail = np.array([sum(math.exp(z) * abs(v) for z, v in zip(r[1:], w[1:])) for r, w in zip(to_np(lg_t), to_np(vs_t))])
    rel = 1e-13 if dtype == torch.float64 else 1e-5
    tiny = 1e-300 if dtype == torch.float64 else 1e-37
    err = np.abs(to_np(got) - ref)
    bad = err > rel * tail + tiny
    assert not bad.any(), f"rows {np.nonzero(bad)[0]}: err {err[bad]}, tail {tail[bad]}"


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_nan_at_unavailable_actions_is_ignored(backend, dtype):
    """Utilities of unavailable actions never enter the target (PyMARL fills them with junk)."""
    pr = make_problem(13, (8,), 3, 5, 4, dtype, avail=True)
    av = pr["avail"].clone()
    av[:, :, 0] = False  # action 0 unavailable for everyone ...
    av[:, :, 1] = True  # ... and every agent keeps one
    q, tq = pr["q"].clone(), pr["tq"].clone()
    q[~av] = float("nan")
    tq[~av] = float("inf")
    clean_q = pr["q"].masked_fill(~av, 0.0)
    clean_tq = pr["tq"].masked_fill(~av, 0.0)
    for dedup in (False, True):
        v, g = res_core.qmix_subspace_target(q, tq, pr["mix"], pr["tmix"], 5.0, avail_actions=av, dedup=dedup,
                                             backend=backend)
        w, h = res_core.qmix_subspace_target(clean_q, clean_tq, pr["mix"], pr["tmix"], 5.0, avail_actions=av,
                                             dedup=dedup, backend=backend)
        assert torch.equal(g, h)
        assert not torch.isnan(v).any()
        np.testing.assert_allclose(v.numpy(), w.numpy(), rtol=1e-5 if dtype == torch.float32 else 1e-12)
        v, _ = res_core.vdn_subspace_target(q, tq, 5.0, avail_actions=av, dedup=dedup, backend=backend)
        w, _ = res_core.vdn_subspace_target(clean_q, clean_tq, 5.0, avail_actions=av, dedup=dedup, backend=backend)
        np.testing.assert_allclose(v.numpy(), w.numpy(), rtol=1e-5 if dtype == torch.float32 else 1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,K,E", [(6, 10, 15), (5, 7, 16), (3, 9, 17), (8, 4, 32), (2, 5, 33), (4, 6, 64)])
def test_parity_wide_embeddings(backend, dtype, n, K, E):
    """Realistic mixer widths (E = 32 in the paper): the kernels' fixed-width (16-lane) hidden-layer
    loops, their remainders, and both together."""
    for seed, beta, scale in [(n * 100 + E, 5.0, 1.0), (n * 100 + E + 1, 0.05, 30.0)]:
        pr = make_problem(seed, (6,), n, K, E, dtype, scale=scale, avail=True)
        for dedup in (False, True):
            _check_qmix_against_oracle(pr, ("wide", seed), backend, dtype, beta, dedup)


def _check_qmix_against_oracle(pr, key, backend, dtype, beta, dedup):
    """qmix_subspace_target on problem `pr` against the float64 oracle, whose result is cached
    under `key` (+ dtype, beta, dedup) so that both backends share it."""
    v, g = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], beta,
                                         avail_actions=pr["avail"], dedup=dedup, backend=backend)
    key = key + (dtype, beta, dedup)
    if key not in _ORACLE_CACHE:
        _ORACLE_CACHE[key] = oracle.qmix_subspace_target(
            pr["np_q"], pr["np_tq"], pr["np_mix"], pr["np_tmix"], beta, avail=pr["np_avail"], dedup=dedup, eps=EPS[dtype])
    ref, ref_g, extra = _ORACLE_CACHE[key]
    np.testing.assert_array_equal(g.numpy(), ref_g)
    n, k = pr["q"].shape[-2:]
    assert_close(v, ref, dtype, extra, what=f"qmix n={n} K={k} E={pr['mix'].w1.shape[-1]} beta={beta} dedup={dedup}")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,K,E", [(3, 5, 32), (4, 5, 32), (10, 16, 32), (27, 10, 32), (32, 3, 32), (33, 3, 8)])
def test_parity_at_benchmark_sizes(backend, dtype, n, K, E):
    """The agent and action counts of bench/ops.py (MPE, world, SMAC-like, large), plus n = 32 (the
    most agents the packed AVX-512 path selects from) and n = 33 (beyond it: the portable path)."""
    seed = 7000 + 100 * n + K
    pr = make_problem(seed, (2, 3), n, K, E, dtype, avail=True)
    for dedup, beta in ((False, 0.05), (True, 5.0)):
        _check_qmix_against_oracle(pr, ("bench", seed), backend, dtype, beta, dedup)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,K,E", [(5, 4, 3), (3, 9, 17), (2, 30, 1), (10, 2, 2)])
def test_full_space_many_joint_actions(backend, dtype, n, K, E):
    """K^n above a few hundred (several blocks of joint actions in the kernel)."""
    pr = make_problem(n * K + E, (3,), n, K, E, dtype)
    for beta in (0.0, 0.5, 5.0):
        v = res_core.full_space_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], beta, backend=backend)
        key = ("full", n, K, E, dtype, beta)
        if key not in _ORACLE_CACHE:  # shared by both backends
            _ORACLE_CACHE[key] = oracle.full_space_target(pr["np_q"], pr["np_tq"], pr["np_mix"], pr["np_tmix"], beta,
                                                          eps=EPS[dtype])
        ref, extra = _ORACLE_CACHE[key]
        assert_close(v, ref, dtype, extra, what=f"full n={n} K={K} E={E} beta={beta}")


def test_the_native_results_come_back_shaped():
    """`res_core._core` returns arrays of their shapes (S, n, ... in its own fixed dims), the
    same numbers `res_core.ops` returns with the caller's leading shape."""
    from res_core import _core
    g = np.random.default_rng(3)
    S, n, K, E = 6, 3, 4, 2
    q, tq = g.standard_normal((S, n, K)), g.standard_normal((S, n, K))
    mix = (g.standard_normal((S, n, E)), g.standard_normal((S, E)), g.standard_normal((S, E)), g.standard_normal(S))
    greedy = _core.greedy_actions(q)
    assert greedy.shape == (S, n) and greedy.dtype == np.int64
    assert _core.subspace_mask(greedy, K).shape == (S, n, K)
    assert _core.subspace_utilities(q, greedy).shape == (S, n, K, n)
    assert _core.softmax_value(q.reshape(S, n * K), tq.reshape(S, n * K), 0.5).shape == (S,)
    values, g_qmix = _core.qmix_subspace_target(q, tq, mix, mix, 0.5)
    assert values.shape == (S,) and g_qmix.shape == (S, n)
    assert [a.shape for a in _core.vdn_subspace_target(q, tq, 0.5)] == [(S,), (S, n)]
    assert _core.full_space_target(q, tq, mix, mix, 0.5).shape == (S,)
    r, ones = g.standard_normal((2, 5)), np.ones((2, 5))
    assert _core.discounted_returns(r, ones, 0.9).shape == (2, 5)
    assert _core.lambda_returns(r, r, ones * 0, ones, 0.9, 0.5).shape == (2, 5)
    assert _core.td_lambda_targets(r, ones * 0, ones, g.standard_normal((2, 6, 3)), 0.9, 0.5).shape == (2, 5, 3)
    # the same numbers as the operator over a leading (2, 3) batch
    t = torch.from_numpy(q.reshape(2, 3, n, K))
    np.testing.assert_array_equal(res_core.greedy_actions(t, backend="rust").numpy(), greedy.reshape(2, 3, n))
    tm = res_core.QMixWeights(*(torch.from_numpy(a.reshape((2, 3) + a.shape[1:])) for a in mix))
    v, gq = res_core.qmix_subspace_target(t, torch.from_numpy(tq.reshape(2, 3, n, K)), tm, tm, 0.5, backend="rust")
    assert v.numpy().tobytes() == values.tobytes() and v.shape == (2, 3) and gq.shape == (2, 3, n)
