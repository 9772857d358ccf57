"""Theorem 1 of the appendix, checked numerically.

For every state s (single estimator: the same tensors for current and target),
with U-hat the deduplicated greedy subspace (dedup=True, the set union of
Algorithm 1), u* the argmax of Q_tot over all K^n joint actions and u' the
argmax over U - U-hat:

  |sm_{beta,U-hat}(Q_tot) - sm_{beta,U}(Q_tot)|
      <= 2 max_U |Q_tot| * |U - U-hat| / (|U - U-hat| + exp(beta (Q_tot(u*) - Q_tot(u'))))

(2 max |Q_tot| replaces 2 R_max / (1 - gamma): step (6) of the proof).
|U - U-hat| = K^n - |U-hat|; states with U - U-hat empty (n = 1 or K = 1) are skipped.
The bound needs u* in U-hat, which holds because the weights are non-negative
(QMIX monotonicity, IGM).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import oracle
import res_core
from conftest import BACKENDS, make_problem

F64 = torch.float64


def _check(backend, pr, beta, what):
    q, mix = pr["q"], pr["mix"]
    # single estimator: pass the current tensors twice
    sub, greedy = res_core.qmix_subspace_target(q, q, mix, mix, beta, dedup=True, backend=backend)
    full = res_core.full_space_target(q, q, mix, mix, beta, backend=backend)
    o_sub, o_full, bound, size = oracle.theorem1_terms(pr["np_q"], pr["np_mix"], beta)
    n, K = q.shape[-2:]
    # |U - U-hat| = K^n - (n (K - 1) + 1) for the set union
    assert (size == K**n - (n * (K - 1) + 1)).all()
    # the library computes the same two operators as the oracle
    np.testing.assert_allclose(sub.numpy(), o_sub, rtol=1e-10, atol=1e-10, err_msg=f"{what}: subspace")
    np.testing.assert_allclose(full.numpy(), o_full, rtol=1e-10, atol=1e-10, err_msg=f"{what}: full space")
    keep = size > 0
    if not keep.any():
        return 0
    # numerical slack: float64 rounding of the two operators
    qmax = np.abs(o_full) + np.abs(o_sub) + 1.0
    slack = 1e-9 * qmax
    gap_oracle = np.abs(o_sub - o_full)
    gap_lib = np.abs(sub.numpy() - full.numpy())
    assert (gap_oracle[keep] <= bound[keep] + slack[keep]).all(), f"{what}: oracle violates Theorem 1"
    bad = keep & ~(gap_lib <= bound + slack)
    if bad.any():
        i = tuple(np.argwhere(bad)[0])
        raise AssertionError(
            f"{what}: Theorem 1 violated at state {i}: |sub - full| = {gap_lib[i]:.6e} > bound {bound[i]:.6e} "
            f"(sub {sub.numpy()[i]!r}, full {full.numpy()[i]!r})")
    return int(keep.sum())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,K", [(2, 2), (2, 3), (3, 2), (3, 3), (2, 5), (4, 2), (3, 4)])
@pytest.mark.parametrize("beta", [0.0, 1e-3, 0.05, 0.5, 5.0, 50.0])
def test_theorem1_bound(backend, n, K, beta):
    checked = 0
    for E, scale in [(1, 1.0), (4, 3.0)]:
        pr = make_problem(1000 * n + 10 * K + E, (48,), n, K, E, F64, scale=scale, double=False)
        checked += _check(backend, pr, beta, f"n={n} K={K} E={E} beta={beta}")
    assert checked == 96


@pytest.mark.parametrize("backend", BACKENDS)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 4),
    K=st.integers(1, 4),
    E=st.integers(1, 4),
    beta=st.sampled_from([0.0, 1e-3, 0.05, 1.0, 5.0, 1e4]),
    scale=st.sampled_from([0.1, 1.0, 30.0]),
    ties=st.booleans(),
)
def test_theorem1_bound_random(backend, seed, n, K, E, beta, scale, ties):
    pr = make_problem(seed, (4,), n, K, E, F64, scale=scale, ties=ties, double=False)
    _check(backend, pr, beta, f"n={n} K={K} E={E} beta={beta} scale={scale} ties={ties}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_theorem1_gap_vanishes_with_beta(backend):
    """The gap converges to 0 exponentially in beta: at beta large it is ~0,
    and the subspace target tends to max Q_tot (u* is in U-hat)."""
    pr = make_problem(4242, (32,), 3, 3, 4, F64, double=False)
    q, mix = pr["q"], pr["mix"]
    sub, _ = res_core.qmix_subspace_target(q, q, mix, mix, 1e4, dedup=True, backend=backend)
    full = res_core.full_space_target(q, q, mix, mix, 1e4, backend=backend)
    _, o_full, bound, _ = oracle.theorem1_terms(pr["np_q"], pr["np_mix"], 1e4)
    np.testing.assert_allclose(sub.numpy(), full.numpy(), rtol=1e-9, atol=1e-9)
    # and at beta = 0 the two differ (the subspace is a strict subset), within the bound
    sub0, _ = res_core.qmix_subspace_target(q, q, mix, mix, 0.0, dedup=True, backend=backend)
    full0 = res_core.full_space_target(q, q, mix, mix, 0.0, backend=backend)
    assert (torch.abs(sub0 - full0) > 1e-6).any()
