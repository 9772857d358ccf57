"""res_core.compat.res_qmix_target computes the user's mixer's function, or refuses.

Every value is checked against one independent reference: a float64 loop over the mixer's own
forward (a float64 copy of it) on every joint action of the greedy subspace, one state at a time,
with the softmax written out. Mixers: the PyMARL-family transcriptions, subclasses that change
the function (an extra output layer, softplus for elu, monotonicity switched off by a class
attribute or a property), ones that keep it (3-layer hypernetworks, another hypernet_embed),
a VDN-like sum, a QPLEX-style head, and res_core.nn's own.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from conftest import BACKENDS
from torch import nn

import res_core
from _pymarl_family import LearnerArgs, NMixer, PyMARLQMixer, Pymarl2QMixer, VDNMixer
from res_core import compat
from res_core import nn as rnn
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


def _run_case(make, dtype, beta=0.7, unavailable="exclude", seed=0, **kw):
    mixer, target_mixer = _pair(make, dtype, seed)
    mac_out, target_mac_out, states, avail = _data(seed + 1, dtype)
    got, info = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, beta,
                                unavailable=unavailable, return_info=True, **kw)
    want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, beta, unavailable=unavailable)
    _assert_matches(got, want, dtype)
    return info


# --------------------------------------------------------------------------------------------
# Mixers


class ExtraLayerQMixer(PyMARLQMixer):
    """QMIX followed by a small output network: not QMIX's function."""

    def __init__(self):
        super().__init__(N, S, 8, 2)
        self.out = nn.Sequential(nn.Linear(1, 8), nn.Tanh(), nn.Linear(8, 1))
        with torch.no_grad():
            self.out[2].bias.fill_(10.0)

    def forward(self, agent_qs, states):
        return self.out(super().forward(agent_qs, states))


class SoftplusQMixer(PyMARLQMixer):
    """QMIX with softplus instead of elu in the hidden layer."""

    def __init__(self):
        super().__init__(N, S, 8, 1)

    def forward(self, agent_qs, states):
        b = agent_qs.size(0)
        s = states.reshape(-1, self.state_dim)
        w1 = torch.abs(self.hyper_w_1(s)).view(-1, self.n_agents, self.embed_dim)
        hidden = F.softplus(torch.bmm(agent_qs.reshape(-1, 1, self.n_agents), w1) + self.hyper_b_1(s).view(-1, 1, self.embed_dim))
        w2 = torch.abs(self.hyper_w_final(s)).view(-1, self.embed_dim, 1)
        return (torch.bmm(hidden, w2) + self.V(s).view(-1, 1, 1)).view(b, -1, 1)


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


class ThreeLayerHypernetQMixer(PyMARLQMixer):
    """PyMARL's forward, 3-layer hypernetworks with hypernet_embed 7: still QMIX."""

    def __init__(self):
        super().__init__(N, S, 8, 2, hypernet_embed=7)
        self.hyper_w_1 = nn.Sequential(nn.Linear(S, 7), nn.ReLU(), nn.Linear(7, 7), nn.ReLU(), nn.Linear(7, 8 * N))
        self.hyper_w_final = nn.Sequential(nn.Linear(S, 7), nn.ReLU(), nn.Linear(7, 7), nn.ReLU(), nn.Linear(7, 8))


class SumMixer(nn.Module):
    """A VDN-like mixer written differently from PyMARL's VDNMixer."""

    def forward(self, agent_qs, states):
        return agent_qs.sum(dim=-1, keepdim=True)


class QplexStyleMixer(nn.Module):
    """A QPLEX-style dueling head on (agent_qs, states): V(s) + sum_i |w_i(s)| q_i +
    sum_i lambda_i(s, q)·(q_i - mean q), lambda from an attention over state and utilities."""

    def __init__(self):
        super().__init__()
        self.w = nn.Linear(S, N)
        self.v = nn.Sequential(nn.Linear(S, 8), nn.ReLU(), nn.Linear(8, 1))
        self.attention = nn.Linear(S + N, N)

    def forward(self, agent_qs, states):
        lam = torch.sigmoid(self.attention(torch.cat([states, agent_qs], dim=-1)))  # (B, T, n)
        advantage = agent_qs - agent_qs.mean(-1, keepdim=True)
        return (self.w(states).abs() * agent_qs).sum(-1, keepdim=True) + self.v(states) + (lam * advantage).sum(-1, keepdim=True)


class SoftplusPositiveQMixer(PyMARLQMixer):
    """PyMARL's (registered) forward, but its positive map is softplus: the recognized forward
    calls a method the weights reader does not mirror, so only the run-time check sees it."""

    def __init__(self):
        super().__init__(N, S, 8, 1)

    def _positive(self, w):
        return F.softplus(w)


def _nmix(**kw):
    args = LearnerArgs(n_agents=N, n_actions=K, state_dim=S, obs_dim=2, mixing_embed_dim=8, **kw)
    return lambda: NMixer(args, abs=args.abs)


def _pymarl2_qmix(**kw):
    args = LearnerArgs(n_agents=N, n_actions=K, state_dim=S, obs_dim=2, mixing_embed_dim=8, mixer_family="pymarl2_qmix", **kw)
    return lambda: Pymarl2QMixer(args)


# (make, the path it must take)
CASES = {
    "pymarl-qmix-hl1": (lambda: PyMARLQMixer(N, S, 8, 1), "fused"),
    "pymarl-qmix-hl2": (lambda: PyMARLQMixer(N, S, 8, 2), "fused"),
    "pymarl2-qmix-noabs": (_pymarl2_qmix(abs=False), "fused"),
    "nmix-abs": (_nmix(abs=True), "fused"),
    "nmix-noabs": (_nmix(abs=False), "fused"),
    "nmix-softplus": (_nmix(abs=True, qmix_pos_func="softplus", qmix_pos_func_beta=2.0), "fused"),
    "extra-output-layer": (ExtraLayerQMixer, "generic"),
    "softplus-hidden": (SoftplusQMixer, "generic"),
    "abs-off-class-attribute": (ClassAttributeNoAbsMixer, "fused"),
    "abs-off-property": (PropertyNoAbsMixer, "fused"),
    "three-layer-hypernets": (ThreeLayerHypernetQMixer, "fused"),
    "pymarl-vdn": (VDNMixer, "fused"),
    "vdn-like-sum": (SumMixer, "generic"),
    "qplex-style": (QplexStyleMixer, "generic"),
    "res_core-nn-qmix": (lambda: rnn.QMixer(N, S, 8, 5), "fused"),
    "res_core-nn-vdn": (rnn.VDNMixer, "fused"),
    "softplus-positive-map": (SoftplusPositiveQMixer, "generic"),
}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", list(CASES))
def test_each_mixer_gives_its_own_function(case, dtype):
    make, path = CASES[case]
    info = _run_case(make, dtype)
    assert isinstance(info, compat.TargetInfo) and info.path == path, info


@pytest.mark.parametrize("unavailable", ["exclude", "authors"])
@pytest.mark.parametrize("case", ["pymarl-qmix-hl2", "extra-output-layer", "qplex-style", "pymarl-vdn"])
def test_both_unavailable_semantics_and_padding(case, unavailable):
    make, path = CASES[case]
    mixer, target_mixer = _pair(make, torch.float64, 4)
    mac_out, target_mac_out, states, avail = _data(5, torch.float64, b=4, t=6)
    mask = torch.ones(4, 5, 1)
    mask[1, 3:] = 0
    avail[1, 4:] = 0  # zero-padded after the episode's end, as PyMARL's runner leaves it
    for backend in BACKENDS:
        got, info = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.4, mask=mask,
                                    unavailable=unavailable, backend=backend, return_info=True)
        want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.4, unavailable=unavailable,
                                mask=mask)
        _assert_matches(got, want, torch.float64)
        assert info.path == path and (got.squeeze(-1)[mask.squeeze(-1) == 0] == 0).all()


# --------------------------------------------------------------------------------------------
# The silent wrong answers of reading mixers by module names (old API only: they run on older code)


def test_subclass_with_its_own_forward_is_not_taken_for_qmix():
    mixer, target_mixer = _pair(ExtraLayerQMixer, torch.float64)
    mac_out, target_mac_out, states, avail = _data(1)
    got = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    _assert_matches(got, want, torch.float64)


@pytest.mark.parametrize("make", [ClassAttributeNoAbsMixer, PropertyNoAbsMixer], ids=["class-attribute", "property"])
def test_abs_false_outside_the_instance_dict_is_read(make):
    mixer, target_mixer = _pair(make, torch.float64)
    mac_out, target_mac_out, states, avail = _data(1)
    got = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    _assert_matches(got, want, torch.float64)


# --------------------------------------------------------------------------------------------
# fused= and what it reports


def _std_case(dtype=torch.float64, seed=0):
    mixer, target_mixer = _pair(lambda: PyMARLQMixer(N, S, 8, 2), dtype, seed)
    return (*_data(seed + 1, dtype), mixer, target_mixer)


def _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, **kw):
    return res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7, **kw)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", ["exclude", "authors"])
def test_fused_false_matches_fused_on_a_standard_qmixer(unavailable, backend):
    case = _std_case()
    fused, info = _call(*case, unavailable=unavailable, backend=backend, fused=True, return_info=True)
    generic, generic_info = _call(*case, unavailable=unavailable, backend=backend, fused=False, return_info=True)
    auto = _call(*case, unavailable=unavailable, backend=backend)
    assert (info.path, generic_info.path) == ("fused", "generic")
    assert info.family == "registered PyMARLQMixer" and generic_info.family is None
    assert "fused=False" in generic_info.reason
    torch.testing.assert_close(generic, fused, rtol=1e-12, atol=1e-12)
    assert torch.equal(auto, fused)


def test_fused_true_refuses_a_mixer_it_does_not_reproduce():
    mac_out, target_mac_out, states, avail, _, _ = _std_case()
    mixer, target_mixer = _pair(ExtraLayerQMixer, torch.float64)
    with pytest.raises(ValueError, match=r"fused=True: mixer: ExtraLayerQMixer\.forward is not the code of a mixer the "
                                         r"fused kernel reproduces .* fused='auto'"):
        _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, fused=True)
    _, info = _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, return_info=True)
    assert info.path == "generic" and "ExtraLayerQMixer.forward is not the code" in info.reason


def test_fused_true_refuses_when_the_run_time_check_fails():
    # SoftplusPositiveQMixer inherits the registered forward, but its positive map is softplus:
    # only the comparison at the greedy joint action sees that the weights reader is wrong for it
    mac_out, target_mac_out, states, avail, _, _ = _std_case()
    mixer, target_mixer = _pair(SoftplusPositiveQMixer, torch.float64)
    with pytest.raises(ValueError, match=r"fused=True: mixer: the fused registered PyMARLQMixer Q_tot of the greedy joint "
                                         r"action differs from SoftplusPositiveQMixer's own forward"):
        _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, fused=True)
    _, info = _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, return_info=True)
    assert info.path == "generic" and "does not compute the function the fused kernel assumes" in info.reason


def test_fused_true_refuses_hypernetworks_for_another_number_of_agents():
    mac_out, target_mac_out, states, avail, _, _ = _std_case()
    mixer, target_mixer = _pair(lambda: PyMARLQMixer(N + 1, S, 8, 2), torch.float64)
    with pytest.raises(ValueError, match=r"fused=True: mixer: PyMARLQMixer: hypernetwork outputs .* are not QMIX weights "
                                         r"for 3 agents"):
        _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, fused=True)


def test_the_family_is_reported():
    mac_out, target_mac_out, states, avail, _, _ = _std_case()
    for make, family in ((lambda: rnn.QMixer(N, S, 8, 5), "res_core.nn QMixer"), (rnn.VDNMixer, "res_core.nn VDNMixer"),
                         (_nmix(), "registered NMixer")):
        mixer, target_mixer = _pair(make, torch.float64)
        _, info = _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, return_info=True)
        assert info.family == family and info.path == "fused"


def test_mixers_of_different_kinds_take_the_generic_path():
    mac_out, target_mac_out, states, avail, mixer, _ = _std_case()
    _, info = _call(mac_out, target_mac_out, states, avail, mixer, VDNMixer(), return_info=True)
    assert info.path == "generic" and "one kernel needs both of one kind" in info.reason


@pytest.mark.parametrize("unavailable", ["exclude", "authors"])
def test_the_generic_path_names_a_real_step_without_an_action(unavailable):
    mac_out, target_mac_out, states, avail, _, _ = _std_case()
    mixer, target_mixer = _pair(ExtraLayerQMixer, torch.float64)
    avail[1, 3, 2] = 0  # agent 2 at step 3 of episode 1: the next state of transition 2
    with pytest.raises(ValueError, match=r"avail_actions: agent 2 has no available action at batch index \(1, 3\) .* "
                                         r"\(mask\[1, 2\] = 1\)"):
        _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, mask=torch.ones(3, 4, 1), unavailable=unavailable)


def test_fused_must_be_auto_true_or_false():
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match=r"fused: expected 'auto', True or False"):
            _call(*_std_case(), fused=bad)


def test_an_unregistered_copy_of_the_same_code_is_recognized_and_a_changed_one_is_not():
    # recognition is by code: a class defined elsewhere with a forward that differs only in
    # comments, docstring and layout is the registered family; one changed token is not
    compat.register_fused_mixer(_RegisteredQMix)
    mac_out, target_mac_out, states, avail, _, _ = _std_case()
    for cls, path in ((_RegisteredQMix, "fused"), (_SameCodeQMix, "fused"), (_ChangedCodeQMix, "generic")):
        mixer, target_mixer = _pair(cls, torch.float64)
        got, info = _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, return_info=True)
        assert info.path == path, (cls, info)
        want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
        _assert_matches(got, want, torch.float64)


class _RegisteredQMix(nn.Module):
    def __init__(self):
        super().__init__()
        self.n_agents, self.embed_dim = N, 5
        self.hyper_w_1, self.hyper_b_1 = nn.Linear(S, 5 * N), nn.Linear(S, 5)
        self.hyper_w_final, self.V = nn.Linear(S, 5), nn.Linear(S, 1)

    def forward(self, agent_qs, states):
        """QMIX."""
        w1 = torch.abs(self.hyper_w_1(states)).unflatten(-1, (self.n_agents, self.embed_dim))
        hidden = F.elu((agent_qs.unsqueeze(-1) * w1).sum(-2) + self.hyper_b_1(states))
        return (hidden * torch.abs(self.hyper_w_final(states))).sum(-1, keepdim=True) + self.V(states)


class _SameCodeQMix(_RegisteredQMix):
    def forward(self, agent_qs, states):
        # the same computation, other comments and line breaks, no docstring
        w1 = torch.abs(self.hyper_w_1(states)).unflatten(
            -1, (self.n_agents, self.embed_dim))
        hidden = F.elu((agent_qs.unsqueeze(-1) * w1).sum(-2)
                       + self.hyper_b_1(states))
        return (hidden * torch.abs(self.hyper_w_final(states))).sum(-1, keepdim=True) + self.V(states)  # Q_tot


class _ChangedCodeQMix(_RegisteredQMix):
    def forward(self, agent_qs, states):
        w1 = torch.abs(self.hyper_w_1(states)).unflatten(-1, (self.n_agents, self.embed_dim))
        hidden = F.selu((agent_qs.unsqueeze(-1) * w1).sum(-2) + self.hyper_b_1(states))
        return (hidden * torch.abs(self.hyper_w_final(states))).sum(-1, keepdim=True) + self.V(states)


def test_register_fused_mixer_checks_its_arguments():
    with pytest.raises(TypeError, match="cls: expected an nn.Module subclass"):
        compat.register_fused_mixer(lambda q, s: q)
    with pytest.raises(ValueError, match="kind: expected one of"):
        compat.register_fused_mixer(SumMixer, kind="sum")
    with pytest.raises(ValueError, match="weights: a kind='vdn' mixer has no weights"):
        compat.register_fused_mixer(SumMixer, kind="vdn", weights=lambda m, s: None)


def test_a_module_whose_forward_takes_other_arguments_is_refused():
    mac_out, target_mac_out, states, avail, mixer, _ = _std_case()
    with pytest.raises(TypeError, match=r"target_mixer: expected a PyMARL-style QMixer or other mixer whose forward takes "
                                        r"\(agent_qs, states\); Linear.forward\(input"):
        _call(mac_out, target_mac_out, states, avail, mixer, nn.Linear(3, 1).double())


# --------------------------------------------------------------------------------------------
# Dtypes


@pytest.mark.parametrize("fused", ["auto", False])
def test_mixed_dtypes_name_the_arguments(fused):
    mac_out, target_mac_out, states, avail, mixer, target_mixer = _std_case(torch.float32)
    cases = [
        # float64 utilities, float32 mixers
        (dict(mac_out=mac_out.double(), target_mac_out=target_mac_out.double(), states=states.double()),
         r"mixer: its parameters are torch.float32 but mac_out is torch.float64; convert one of them"),
        # float32 utilities, float64 states
        (dict(states=states.double()), r"states: batch\['state'\] is torch.float64 but mac_out is torch.float32"),
        (dict(target_mixer=copy.deepcopy(target_mixer).double()),
         r"target_mixer: its parameters are torch.float64 but target_mac_out is torch.float32"),
        (dict(target_mac_out=target_mac_out.double()), r"target_mac_out: dtype torch.float64 differs from mac_out's torch.float32"),
    ]
    base = dict(mac_out=mac_out, target_mac_out=target_mac_out, states=states, avail=avail, mixer=mixer,
                target_mixer=target_mixer)
    for override, message in cases:
        kw = {**base, **override}
        with pytest.raises(ValueError, match=message) as err:
            _call(kw["mac_out"], kw["target_mac_out"], kw["states"], kw["avail"], kw["mixer"], kw["target_mixer"], fused=fused)
        assert isinstance(err.value, TypeError)  # dtype errors were TypeErrors: both hold
        assert "mix.w1" not in str(err.value) and "mat1" not in str(err.value)


# --------------------------------------------------------------------------------------------
# pymarl2's (B, T, 1) layout


@pytest.mark.parametrize("fused", ["auto", False])
def test_pymarl2_full_layout_is_pymarl2s_target_max_qvals(fused):
    mac_out, _, states, avail, mixer, target_mixer = _std_case()
    full_target = torch.randn(3, 5, N, K, dtype=torch.float64)  # pymarl2 keeps all T steps
    mask = torch.ones(3, 4, 1, dtype=torch.float64)
    nxt = res_qmix_target(mac_out, full_target, mixer, target_mixer, states, avail, 0.7, layout="pymarl2", mask=mask,
                          fused=fused)
    full = res_qmix_target(mac_out, full_target, mixer, target_mixer, states, avail, 0.7, layout="pymarl2_full", mask=mask,
                           fused=fused)
    assert nxt.shape == (3, 4, 1) and full.shape == (3, 5, 1)
    assert (full[:, 0] == 0).all() and torch.equal(full[:, 1:], nxt)
    want = reference_target(mac_out, full_target[:, 1:], mixer, target_mixer, states, avail, 0.7)
    _assert_matches(nxt, want, torch.float64)
    # what pymarl2's nq_learner does with it: TD(lambda) over target_max_qvals (B, T, 1)
    rewards, terminated = torch.randn(3, 4, 1, dtype=torch.float64), torch.zeros(3, 4, 1, dtype=torch.float64)
    targets = res_core.td_lambda_targets(rewards, terminated, mask, full, 0.99, 0.6)
    prepended = torch.cat([torch.zeros_like(nxt[:, :1]), nxt], dim=1)
    assert torch.equal(targets, res_core.td_lambda_targets(rewards, terminated, mask, prepended, 0.99, 0.6))
    vdn = compat.res_vdn_target(mac_out, full_target, avail, 0.7, layout="pymarl2_full", mask=mask)
    assert vdn.shape == (3, 5, 1) and (vdn[:, 0] == 0).all()


def test_pymarl2_layout_shape_errors_say_what_to_do():
    mac_out, target_mac_out, states, avail, mixer, target_mixer = _std_case()
    with pytest.raises(ValueError, match=r"target_mac_out: expected \(B, T, n, K\), all T steps .* in layout='pymarl2_full'.*"
                                         r"that is the layout='pymarl' shape"):
        _call(mac_out, target_mac_out, states, avail, mixer, target_mixer, layout="pymarl2_full")
    with pytest.raises(ValueError, match=r"that is the layout='pymarl2' shape \(or 'pymarl2_full', which returns all T steps\)"):
        _call(mac_out, torch.randn(3, 5, N, K, dtype=torch.float64), states, avail, mixer, target_mixer)
    # the (B, T-1, 1) next-state values where TD(lambda) wants all T steps: the error says how to get them
    nxt = _call(mac_out, torch.randn(3, 5, N, K, dtype=torch.float64), states, avail, mixer, target_mixer, layout="pymarl2")
    rewards = torch.randn(3, 4, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"target_qs: .* has T-1 steps, as many as rewards.*layout='pymarl2_full'.*prepend"):
        res_core.td_lambda_targets(rewards, torch.zeros_like(rewards), torch.ones_like(rewards), nxt, 0.99, 0.6)
