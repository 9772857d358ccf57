"""res_core.compat on TorchRL's mixers (torchrl.modules.models.multiagent): their (*B, n, 1)
convention, the fused path for QMixer and VDNMixer exactly, their own forward for anything else,
and the run-time check once per mixer when asked. Values against a float64 brute force through
the mixers' own forward (tests/_torchrl_reference.py)."""
from __future__ import annotations

import pytest
import torch

pytest.importorskip("torchrl")
from _torchrl_reference import res_next_values  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.modules.models.multiagent import Mixer, QMixer, VDNMixer  # noqa: E402

from res_core import _compat_mixers as mx  # noqa: E402
from res_core import compat  # noqa: E402

N, K, STATE = 3, 5, (3, 2)
TOL = {torch.float32: 2e-5, torch.float64: 1e-10}


class ReluQMixer(QMixer):
    """QMixer with ReLU in place of ELU: another function, same modules."""

    def mix(self, chosen_action_value, state):
        bs = chosen_action_value.shape[:-2]
        state = state.view(-1, self.state_dim)
        q = chosen_action_value.view(-1, 1, self.n_agents)
        w1 = torch.abs(self.hyper_w_1(state)).view(-1, self.n_agents, self.embed_dim)
        hidden = torch.relu(torch.bmm(q, w1) + self.hyper_b_1(state).view(-1, 1, self.embed_dim))
        w_final = torch.abs(self.hyper_w_final(state)).view(-1, self.embed_dim, 1)
        return (torch.bmm(hidden, w_final) + self.V(state).view(-1, 1, 1)).view(*bs, 1)


class SquareSum(Mixer):
    """A state-free TorchRL mixer that is not a sum."""

    def __init__(self, n_agents):
        super().__init__(needs_state=False, state_shape=torch.Size([]), n_agents=n_agents, device="cpu")

    def mix(self, chosen_action_value, state):
        return (chosen_action_value ** 2).sum(dim=-2)


def _data(dtype, m=7, seed=0, masked=True):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(m, N, K, generator=g, dtype=dtype)
    tq = torch.randn(m, N, K, generator=g, dtype=dtype)
    states = torch.randn(m, *STATE, generator=g, dtype=dtype)
    avail = None
    if masked:
        avail = torch.rand(m, N, K, generator=g) > 0.4
        avail[..., 0] = True  # every agent has an action
    return q, tq, states, avail


def _pair(cls, dtype, *args):
    torch.manual_seed(1)
    return cls(*args).to(dtype), cls(*args).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torchrl_qmixer_is_fused_and_equals_its_own_forward(dtype):
    mixer, target = _pair(QMixer, dtype, STATE, 8, N, "cpu")
    q, tq, states, avail = _data(dtype)
    got, info = compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.7, return_info=True)
    assert info.path == "fused" and info.family == "TorchRL QMixer", info
    want = res_next_values(q, tq, mixer, target, states, avail, 0.7)
    torch.testing.assert_close(got.double(), want, rtol=TOL[dtype], atol=TOL[dtype])
    # the (B, T) form of res_qmix_target on the same states: step t+1 of a 2-step batch
    mac_out = torch.stack([q, q], 1)
    full, info2 = compat.res_qmix_target(mac_out, tq.unsqueeze(1), mixer, target, torch.stack([states, states], 1),
                                         torch.stack([avail, avail], 1), 0.7, return_info=True)
    assert info2.path == "fused"
    torch.testing.assert_close(full.reshape(-1).double(), want, rtol=TOL[dtype], atol=TOL[dtype])


def test_torchrl_vdn_mixer_is_fused_without_states():
    mixer = VDNMixer(N, "cpu")
    q, tq, _, avail = _data(torch.float64)
    got, info = compat.res_qmix_next_value(q, tq, mixer, mixer, None, avail, 2.0, return_info=True)
    assert info.path == "fused" and info.family == "TorchRL VDNMixer", info
    torch.testing.assert_close(got, res_next_values(q, tq, mixer, mixer, None, avail, 2.0), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("make", [lambda: ReluQMixer(STATE, 8, N, "cpu"), lambda: SquareSum(N)])
def test_other_torchrl_mixers_run_their_own_forward(make):
    torch.manual_seed(2)
    mixer, target = make().double(), make().double()
    q, tq, states, avail = _data(torch.float64)
    states = states if mixer.needs_state else None
    got, info = compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, return_info=True)
    assert info.path == "generic" and "mix is not the code" in info.reason, info
    torch.testing.assert_close(got, res_next_values(q, tq, mixer, target, states, avail, 0.5), rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="fused=True"):
        compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, fused=True)


def test_a_torchrl_mixer_overriding_forward_is_not_fused():
    class Doubled(QMixer):
        def forward(self, *inputs):
            return 2 * super().forward(*inputs)

    torch.manual_seed(3)
    mixer, target = Doubled(STATE, 8, N, "cpu").double(), Doubled(STATE, 8, N, "cpu").double()
    q, tq, states, avail = _data(torch.float64)
    got, info = compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, return_info=True)
    assert info.path == "generic" and "overrides forward" in info.reason, info
    torch.testing.assert_close(got, res_next_values(q, tq, mixer, target, states, avail, 0.5), rtol=1e-10, atol=1e-10)


def test_registering_one_torchrl_mixer_does_not_claim_the_others():
    """TorchRL mixers share Mixer.forward; registration keys on `mix`, so registering one class
    leaves another (here a non-sum) on its own forward."""
    class MySum(Mixer):
        def __init__(self):
            super().__init__(needs_state=False, state_shape=torch.Size([]), n_agents=N, device="cpu")

        def mix(self, chosen_action_value, state):
            return chosen_action_value.sum(dim=-2)

    compat.register_fused_mixer(MySum, kind="vdn")
    q, tq, _, avail = _data(torch.float64)
    assert compat.res_qmix_next_value(q, tq, MySum(), MySum(), None, avail, 1.0, return_info=True)[1].path == "fused"
    other = SquareSum(N)
    got, info = compat.res_qmix_next_value(q, tq, other, other, None, avail, 1.0, return_info=True)
    assert info.path == "generic", info
    torch.testing.assert_close(got, res_next_values(q, tq, other, other, None, avail, 1.0), rtol=1e-10, atol=1e-10)


def test_check_once_checks_each_mixer_once(monkeypatch):
    calls = []
    real = mx.check_at_greedy
    monkeypatch.setattr(mx, "check_at_greedy", lambda *a: (calls.append(a[1]), real(*a))[1])
    mixer, target = _pair(QMixer, torch.float32, STATE, 8, N, "cpu")
    q, tq, states, avail = _data(torch.float32)
    for _ in range(3):
        compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, check="once")
    assert calls == [mixer, target]
    compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5)  # "always"
    assert calls == [mixer, target, mixer, target]
    with pytest.raises(ValueError, match="check: expected one of"):
        compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, check="never")


def test_terminal_rows_are_zero_and_need_no_action():
    mixer, target = _pair(QMixer, torch.float64, STATE, 8, N, "cpu")
    q, tq, states, avail = _data(torch.float64)
    avail[2] = False  # a terminal next state: no action available
    mask = torch.ones(q.shape[0], dtype=torch.bool)
    mask[2] = False
    got = compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, mask=mask)
    keep = mask.nonzero().squeeze(-1)
    assert got[2] == 0
    torch.testing.assert_close(got[keep], res_next_values(q[keep], tq[keep], mixer, target, states[keep], avail[keep], 0.5),
                               rtol=1e-10, atol=1e-10)


def test_bad_flat_inputs_name_the_argument():
    mixer, target = _pair(QMixer, torch.float32, STATE, 8, N, "cpu")
    q, tq, states, avail = _data(torch.float32)
    with pytest.raises(ValueError, match="target_agent_qs"):
        compat.res_qmix_next_value(q, tq[:3], mixer, target, states, avail, 0.5)
    with pytest.raises(ValueError, match="states"):
        compat.res_qmix_next_value(q, tq, mixer, target, states[:2], avail, 0.5)
    with pytest.raises(ValueError, match="mask"):
        compat.res_qmix_next_value(q, tq, mixer, target, states, avail, 0.5, mask=torch.ones(3))
    with pytest.raises(ValueError, match="states"):
        compat.res_qmix_next_value(q, tq, mixer, target, None, avail, 0.5)  # QMixer needs its state
    assert isinstance(mixer, nn.Module)
