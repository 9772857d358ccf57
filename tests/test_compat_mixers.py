"""res_core.compat.res_qmix_target computes the user's mixer's function.

Every value is checked against one independent reference: a float64 loop over the mixer's own
forward (a float64 copy of it) on every joint action of the greedy subspace, one state at a time,
with the softmax written out.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch

from _pymarl_family import PyMARLQMixer
from res_core.compat import res_qmix_target

N, K, S = 3, 4, 6
TOL = {torch.float32: 5e-6, torch.float64: 1e-12}


# --------------------------------------------------------------------------------------------
# The reference


@torch.no_grad()
def reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, beta, *, unavailable="exclude",
                     mask=None):
    """float64, one state at a time: greedy actions, then for every agent a and action k the
    mixers' own forward on the joint action (k for a, greedy for the others), then
    sum_j exp(beta·(l_j - max l)) v_j / sum_j exp(beta·(l_j - max l)) over the counted entries.
    target_mac_out is (B, T-1, n, K) (PyMARL's layout); returns (B, T-1)."""
    mixer64, target64 = copy.deepcopy(mixer).double(), copy.deepcopy(target_mixer).double()
    q, tq, s = mac_out[:, 1:].double(), target_mac_out.double(), states[:, 1:].double()
    av = torch.ones(q.shape, dtype=torch.bool) if avail is None else avail[:, 1:] != 0
    if unavailable == "authors":
        q, tq = q.masked_fill(~av, -9999999.0), tq.masked_fill(~av, -9999999.0)
    b, t1, n, k = q.shape
    out = torch.zeros(b, t1, dtype=torch.float64)
    for i in range(b):
        for t in range(t1):
            if mask is not None and mask.reshape(b, t1)[i, t] == 0:
                continue
            count = torch.ones(n, k, dtype=torch.bool) if unavailable == "authors" else av[i, t]
            pick = q[i, t] if unavailable == "authors" else q[i, t].masked_fill(~av[i, t], -math.inf)
            greedy = pick.argmax(-1)  # (n,), first maximum
            logits, values, counted = [], [], []
            for a in range(n):
                for action in range(k):
                    joint = greedy.clone()
                    joint[a] = action
                    agents = torch.arange(n)
                    st = s[i, t].reshape(1, 1, -1)
                    logits.append(float(mixer64(q[i, t][agents, joint].reshape(1, 1, n), st).reshape(())))
                    values.append(float(target64(tq[i, t][agents, joint].reshape(1, 1, n), st).reshape(())))
                    counted.append(bool(count[a, action]))
            top = max(lg for lg, c in zip(logits, counted) if c)
            weights = [math.exp(beta * (lg - top)) if c else 0.0 for lg, c in zip(logits, counted)]
            out[i, t] = sum(w * v for w, v in zip(weights, values)) / sum(weights)
    return out


def _data(seed, dtype=torch.float64, b=3, t=5, n=N, k=K, s=S, p_avail=0.6):
    g = torch.Generator().manual_seed(seed)
    mac_out = torch.randn(b, t, n, k, generator=g, dtype=dtype)
    target_mac_out = torch.randn(b, t - 1, n, k, generator=g, dtype=dtype)  # PyMARL's, already [:, 1:]
    states = torch.randn(b, t, s, generator=g, dtype=dtype)
    avail = (torch.rand(b, t, n, k, generator=g) < p_avail).to(torch.int32)
    avail[..., 0] = 1
    return mac_out, target_mac_out, states, avail


def _pair(make, dtype, seed=0):
    """Two mixers of one class with different weights (current and target network)."""
    torch.manual_seed(seed)
    mixer = make().to(dtype)
    target_mixer = make().to(dtype)
    return mixer, target_mixer


def _assert_matches(got, want, dtype):
    assert got.shape == want.shape + (1,) and got.dtype == dtype
    err = ((got.squeeze(-1).double() - want).abs() / (1 + want.abs())).max()
    assert err <= TOL[dtype], f"max relative error {float(err):.3g} > {TOL[dtype]}"


# --------------------------------------------------------------------------------------------
# Mixers


class ClassAttributeNoAbsMixer(PyMARLQMixer):
    """Monotonicity off by a class attribute, read by the mixer's own positive map."""

    abs = False

    def __init__(self):
        super().__init__(N, S, 8, 2)

    def _positive(self, w):
        return w.abs() if self.abs else w


class PropertyNoAbsMixer(ClassAttributeNoAbsMixer):
    """Monotonicity off by a property."""

    @property
    def abs(self):
        return self.monotone

    def __init__(self):
        super().__init__()
        self.monotone = False


# --------------------------------------------------------------------------------------------
# The silent wrong answers of reading mixers by module names (old API only: they run on older code)


@pytest.mark.parametrize("make", [ClassAttributeNoAbsMixer, PropertyNoAbsMixer], ids=["class-attribute", "property"])
def test_abs_false_outside_the_instance_dict_is_read(make):
    mixer, target_mixer = _pair(make, torch.float64)
    mac_out, target_mac_out, states, avail = _data(1)
    got = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    _assert_matches(got, want, torch.float64)
