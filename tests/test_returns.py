"""discounted_returns, td_lambda_targets, lambda_returns: hand-computed cases,
a loop oracle, and parity of td_lambda_targets with PyMARL's loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from hypothesis import given
from hypothesis import strategies as st

import oracle
from conftest import BACKENDS, DTYPES, assert_close, call, noncontig, to_np

GAMMAS = [0.0, 0.5, 0.9, 0.99, 1.0]
LAMBDAS = [0.0, 0.3, 0.8, 1.0]


def pymarl_build_td_lambda_targets(rewards, terminated, mask, target_qs, n_agents, gamma, td_lambda):
    """Straight transcription of PyMARL's src/utils/rl_utils.py::build_td_lambda_targets."""
    # Assumes  <target_qs > in B*T*A and <reward >, <terminated >, <mask > in (at least) B*T-1*1
    # Initialise  last  lambda -return  for  not  terminated  episodes
    ret = target_qs.new_zeros(*target_qs.shape)
    ret[:, -1] = target_qs[:, -1] * (1 - th.sum(terminated, dim=1))
    # Backwards  recursive  update  of the "forward  view"
    for t in range(ret.shape[1] - 2, -1, -1):
        ret[:, t] = td_lambda * gamma * ret[:, t + 1] + mask[:, t] \
            * (rewards[:, t] + (1 - td_lambda) * gamma * target_qs[:, t + 1] * (1 - terminated[:, t]))
    # Returns lambda-return from t=0 to t=T-1, i.e. in B*T-1*A
    return ret[:, 0:-1]


def episodes(rng, B, T, *, allow_empty=True, terminal_p=0.5):
    """PyMARL-style padded batch over T steps: mask = 1 on a prefix (the episode),
    terminated = 1 at the episode's last step if it ended by termination."""
    mask = np.zeros((B, T))
    term = np.zeros((B, T))
    for b in range(B):
        L = int(rng.integers(0 if allow_empty else 1, T + 1))
        if b == 0:
            L = T  # always one full-length row
        mask[b, :L] = 1
        if L > 0 and rng.random() < terminal_p:
            term[b, L - 1] = 1
    return mask, term


# --------------------------------------------------------------------------
# discounted_returns
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_discounted_returns_hand(backend, dtype):
    # gamma = 0.5
    # row 0: r = [1, 2, 4, 8], mask [1, 1, 1, 0]:
    #   R3 = 0, R2 = 4, R1 = 2 + 0.5*4 = 4, R0 = 1 + 0.5*4 = 3
    # row 1: r = [1, 1, 1, 1], mask all 1: R3 = 1, R2 = 1.5, R1 = 1.75, R0 = 1.875
    # row 2: r = [1, 2, 4, 8], mask [1, 1, 0, 1] (a mask hole): sums stop at the hole:
    #   R0 = 1 + 0.5*2 = 2, R1 = 2, R2 = 0, R3 = 8
    r = th.tensor([[1.0, 2, 4, 8], [1, 1, 1, 1], [1, 2, 4, 8]], dtype=dtype)
    m = th.tensor([[1.0, 1, 1, 0], [1, 1, 1, 1], [1, 1, 0, 1]], dtype=dtype)
    want = [[3.0, 4, 4, 0], [1.875, 1.75, 1.5, 1], [2, 2, 0, 8]]
    got = call("discounted_returns", backend, r, m, 0.5)
    assert got.dtype == dtype and got.shape == r.shape
    assert got.tolist() == want  # exact in binary floating point
    # PyMARL's (B, T, 1) layout
    got = call("discounted_returns", backend, r[..., None], m[..., None], 0.5)
    assert tuple(got.shape) == (3, 4, 1)
    assert got[..., 0].tolist() == want
    # gamma = 0: the reward itself (where mask); gamma = 1: undiscounted tail sums
    assert call("discounted_returns", backend, r, m, 0.0).tolist() == [[1, 2, 4, 0], [1, 1, 1, 1], [1, 2, 0, 8]]
    assert call("discounted_returns", backend, r, m, 1.0).tolist() == [[7, 6, 4, 0], [4, 3, 2, 1], [3, 2, 0, 8]]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(seed=st.integers(0, 2**31 - 1), B=st.integers(1, 5), T=st.integers(1, 30),
       gamma=st.sampled_from(GAMMAS), three_d=st.booleans(), holes=st.booleans(), nc=st.booleans())
def test_discounted_returns_oracle(backend, dtype, seed, B, T, gamma, three_d, holes, nc):
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((B, T))
    if holes:
        m = (rng.random((B, T)) < 0.7).astype(float)
    else:
        m, _ = episodes(rng, B, T)
    if three_d:
        r, m = r[..., None], m[..., None]
    rt, mt = th.tensor(r, dtype=dtype), th.tensor(m, dtype=dtype)
    if nc:
        rt, mt = noncontig(rt), noncontig(mt)
    got = call("discounted_returns", backend, rt, mt, gamma)
    ref = oracle.discounted_returns(to_np(rt), m, gamma)
    assert got.dtype == dtype and got.shape == rt.shape
    eps = 2.0**-23 if dtype == th.float32 else 2.0**-52
    # rounding allowance of a T-step recursion
    extra = 4 * T * eps * np.abs(r).sum(axis=1, keepdims=True)
    assert_close(got, ref, dtype, extra=np.broadcast_to(extra, ref.shape), what="discounted_returns")
    assert (got[th.tensor(m) == 0] == 0).all()


# --------------------------------------------------------------------------
# td_lambda_targets: parity with PyMARL's loop
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(seed=st.integers(0, 2**31 - 1), B=st.integers(1, 6), T=st.integers(2, 25), A=st.sampled_from([1, 1, 3]),
       gamma=st.sampled_from(GAMMAS), lam=st.sampled_from(LAMBDAS), nc=st.booleans())
def test_td_lambda_targets_match_pymarl(backend, dtype, seed, B, T, A, gamma, lam, nc):
    rng = np.random.default_rng(seed)
    mask, term = episodes(rng, B, T - 1)
    rewards = th.tensor(rng.standard_normal((B, T - 1, 1)), dtype=dtype)
    terminated = th.tensor(term[..., None], dtype=dtype)
    mask = th.tensor(mask[..., None], dtype=dtype)
    target_qs = th.tensor(rng.standard_normal((B, T, A)) * 5, dtype=dtype)
    want = pymarl_build_td_lambda_targets(rewards, terminated, mask, target_qs, 3, gamma, lam)
    args = (rewards, terminated, mask, target_qs)
    if nc:
        args = tuple(noncontig(x) for x in args)
    got = call("td_lambda_targets", backend, *args, gamma, lam)
    assert got.dtype == dtype and tuple(got.shape) == (B, T - 1, A)
    assert_close(got, to_np(want), dtype, what="td_lambda_targets vs PyMARL")
    # "the same numbers": the loop is the same sequence of roundings, so bitwise equal
    assert th.equal(got, want), f"not bitwise: max |diff| {(got - want).abs().max().item():.3g}"
    # 2-D target_qs (B, T) -> (B, T-1)
    if A == 1:
        got2 = call("td_lambda_targets", backend, *args[:3], args[3][..., 0], gamma, lam)
        assert tuple(got2.shape) == (B, T - 1) and th.equal(got2, want[..., 0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_td_lambda_targets_flags_whose_sum_overflows_are_pymarls_nan(backend):
    # finite terminated flags whose sum overflows float32: PyMARL's (1 - sum_t terminated_t) is
    # -inf and 0·(-inf) = NaN; found by fuzzing, where the kernel's own check expected zeros
    big = th.finfo(th.float32).max
    terminated = th.tensor([[big, big], [0.0, 1.0]])[..., None]  # (B, T-1, 1)
    rewards, mask = th.zeros_like(terminated), th.ones_like(terminated)
    target_qs = th.zeros(2, 3, 2)  # (B, T, A)
    want = pymarl_build_td_lambda_targets(rewards, terminated, mask, target_qs, 2, 0.99, 0.6)
    got = call("td_lambda_targets", backend, rewards, terminated, mask, target_qs, 0.99, 0.6)
    assert th.isnan(want[0]).all() and th.equal(want[1], th.zeros(2, 2))  # the transcription's value
    assert th.isnan(got[0]).all() and th.equal(got[1], want[1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_td_lambda_targets_hand(backend):
    # B = 2, T = 3 (2 steps), A = 1, gamma = 0.5, lambda = 0.5
    # row 0: r = [1, 2], no termination, mask [1, 1], q = [10, 20, 40]
    #   ret2 = 40; ret1 = 0.25*40 + (2 + 0.25*40) = 22; ret0 = 0.25*22 + (1 + 0.25*20) = 11.5
    # row 1: r = [1, 2], terminated at t=0, mask [1, 0], q = [10, 20, 40]
    #   ret2 = 40 * (1 - 1) = 0; ret1 = 0 + 0 = 0; ret0 = 0 + 1*(1 + 0.25*20*0) = 1
    r = th.tensor([[[1.0], [2.0]], [[1.0], [2.0]]], dtype=th.float64)
    d = th.tensor([[[0.0], [0.0]], [[1.0], [0.0]]], dtype=th.float64)
    m = th.tensor([[[1.0], [1.0]], [[1.0], [0.0]]], dtype=th.float64)
    q = th.tensor([[[10.0], [20.0], [40.0]]] * 2, dtype=th.float64)
    got = call("td_lambda_targets", backend, r, d, m, q, 0.5, 0.5)
    assert got.tolist() == [[[11.5], [22.0]], [[1.0], [0.0]]]


# --------------------------------------------------------------------------
# lambda_returns
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_lambda_returns_hand(backend, dtype):
    # gamma = 0.5, lambda = 0.5, r = [1, 2, 4, 8], V_{t+1} = next_values[t] = [2, 4, 6, 8]
    # row 0: cut by the mask after t=2 (mask [1,1,1,0], no termination): bootstrap at t=2
    #   G2 = 4 + 0.5*6 = 7
    #   G1 = 2 + 0.5*(0.5*4 + 0.5*7) = 4.75
    #   G0 = 1 + 0.5*(0.5*2 + 0.5*4.75) = 2.6875;  G3 = 0
    # row 1: terminated at t=1 (mask [1,1,0,0]):
    #   G1 = 2;  G0 = 1 + 0.5*(0.5*2 + 0.5*2) = 2;  G2 = G3 = 0
    # row 2: cut by the end of the array (mask all 1, no termination):
    #   G3 = 8 + 0.5*8 = 12
    #   G2 = 4 + 0.5*(0.5*6 + 0.5*12) = 8.5
    #   G1 = 2 + 0.5*(0.5*4 + 0.5*8.5) = 5.125
    #   G0 = 1 + 0.5*(0.5*2 + 0.5*5.125) = 2.78125
    # row 3: terminated at the last array step: G3 = 8, G2 = 4 + 0.5*(3 + 4) = 7.5,
    #   G1 = 2 + 0.5*(2 + 3.75) = 4.875, G0 = 1 + 0.5*(1 + 2.4375) = 2.71875
    r = th.tensor([[1.0, 2, 4, 8]] * 4, dtype=dtype)
    v = th.tensor([[2.0, 4, 6, 8]] * 4, dtype=dtype)
    d = th.tensor([[0.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]], dtype=dtype)
    m = th.tensor([[1.0, 1, 1, 0], [1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]], dtype=dtype)
    want = [[2.6875, 4.75, 7, 0], [2, 2, 0, 0], [2.78125, 5.125, 8.5, 12], [2.71875, 4.875, 7.5, 8]]
    got = call("lambda_returns", backend, r, v, d, m, 0.5, 0.5)
    assert got.dtype == dtype and got.shape == r.shape
    assert got.tolist() == want
    got = call("lambda_returns", backend, r[..., None], v[..., None], d[..., None], m[..., None], 0.5, 0.5)
    assert tuple(got.shape) == (4, 4, 1) and got[..., 0].tolist() == want
    # lambda = 0: one-step TD targets r + gamma (1 - d) V (where mask)
    got = call("lambda_returns", backend, r, v, d, m, 0.5, 0.0)
    assert got.tolist() == [[2, 4, 7, 0], [2, 2, 0, 0], [2, 4, 7, 12], [2, 4, 7, 8]]
    # lambda = 1, gamma = 1: Monte Carlo sums bootstrapped once at a cut
    got = call("lambda_returns", backend, r, v, d, m, 1.0, 1.0)
    assert got.tolist() == [[13, 12, 10, 0], [3, 2, 0, 0], [23, 22, 20, 16], [15, 14, 12, 8]]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
@given(seed=st.integers(0, 2**31 - 1), B=st.integers(1, 5), T=st.integers(1, 30), gamma=st.sampled_from(GAMMAS),
       lam=st.sampled_from(LAMBDAS), three_d=st.booleans(), nc=st.booleans())
def test_lambda_returns_oracle(backend, dtype, seed, B, T, gamma, lam, three_d, nc):
    rng = np.random.default_rng(seed)
    m, d = episodes(rng, B, T)
    r = rng.standard_normal((B, T))
    v = rng.standard_normal((B, T)) * 3
    arrs = [r, v, d, m]
    if three_d:
        arrs = [x[..., None] for x in arrs]
    ts = [th.tensor(x, dtype=dtype) for x in arrs]
    if nc:
        ts = [noncontig(x) for x in ts]
    got = call("lambda_returns", backend, *ts, gamma, lam)
    ref = oracle.lambda_returns(*(to_np(x) for x in ts), gamma, lam)
    assert got.dtype == dtype and got.shape == ts[0].shape
    eps = 2.0**-23 if dtype == th.float32 else 2.0**-52
    extra = 8 * T * eps * (np.abs(arrs[0]) + np.abs(arrs[1])).sum(axis=1, keepdims=True)
    assert_close(got, ref, dtype, extra=np.broadcast_to(extra, ref.shape), what="lambda_returns")
    assert (got[th.tensor(arrs[3]) == 0] == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_lambda_returns_lambda1_terminated_equals_discounted(backend):
    """lambda = 1 with terminated episodes: G_t = discounted return (same gamma)."""
    rng = np.random.default_rng(3)
    B, T = 6, 12
    m, _ = episodes(rng, B, T, allow_empty=False)
    d = np.zeros((B, T))
    for b in range(B):
        d[b, int(m[b].sum()) - 1] = 1.0  # every episode terminates
    r = th.tensor(rng.standard_normal((B, T)))
    v = th.tensor(rng.standard_normal((B, T)))
    g = call("lambda_returns", backend, r, v, th.tensor(d), th.tensor(m), 0.9, 1.0)
    R = call("discounted_returns", backend, r, th.tensor(m), 0.9)
    np.testing.assert_allclose(g.numpy(), R.numpy(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bool_and_int_masks_equal_float_masks(backend):
    rng = np.random.default_rng(5)
    B, T = 5, 9
    m, d = episodes(rng, B, T)
    r = th.tensor(rng.standard_normal((B, T, 1)))
    v = th.tensor(rng.standard_normal((B, T, 1)))
    mf, df = th.tensor(m[..., None]), th.tensor(d[..., None])
    q = th.tensor(rng.standard_normal((B, T + 1, 2)))
    for conv in (lambda x: x.bool(), lambda x: x.long(), lambda x: x.float()):
        assert th.equal(call("discounted_returns", backend, r, conv(mf), 0.9),
                        call("discounted_returns", backend, r, mf, 0.9))
        assert th.equal(call("lambda_returns", backend, r, v, conv(df), conv(mf), 0.9, 0.7),
                        call("lambda_returns", backend, r, v, df, mf, 0.9, 0.7))
        assert th.equal(call("td_lambda_targets", backend, r, conv(df), conv(mf), q, 0.9, 0.7),
                        call("td_lambda_targets", backend, r, df, mf, q, 0.9, 0.7))


@pytest.mark.parametrize("backend", BACKENDS)
def test_returns_empty_batch(backend):
    for dtype in DTYPES:
        z = th.zeros(0, 5, 1, dtype=dtype)
        assert tuple(call("discounted_returns", backend, z, z, 0.9).shape) == (0, 5, 1)
        assert tuple(call("lambda_returns", backend, z, z, z, z, 0.9, 0.5).shape) == (0, 5, 1)
        out = call("td_lambda_targets", backend, z[:, :4], z[:, :4], z[:, :4], th.zeros(0, 5, 3, dtype=dtype),
                   0.9, 0.5)
        assert tuple(out.shape) == (0, 4, 3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_returns_nan_stays_in_its_row(backend):
    rng = np.random.default_rng(0)
    B, T = 4, 7
    r = th.tensor(rng.standard_normal((B, T, 1)))
    m = th.ones(B, T, 1, dtype=th.float64)
    d = th.zeros(B, T, 1, dtype=th.float64)
    v = th.tensor(rng.standard_normal((B, T, 1)))
    r2 = r.clone()
    r2[2, 3, 0] = float("nan")
    for name, args in [("discounted_returns", (m, 0.9)), ("lambda_returns", None)]:
        if name == "discounted_returns":
            a, b = call(name, backend, r, m, 0.9), call(name, backend, r2, m, 0.9)
        else:
            a, b = call(name, backend, r, v, d, m, 0.9, 0.5), call(name, backend, r2, v, d, m, 0.9, 0.5)
        assert th.isnan(b[2, :4]).all() and not th.isnan(b[2, 4:]).any()
        keep = [0, 1, 3]
        assert th.equal(a[keep], b[keep])
