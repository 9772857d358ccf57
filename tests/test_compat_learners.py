"""res_core.compat.res_qmix_target / res_vdn_target run inside learner code shaped like
PyMARL's (the RES authors' QLearner) and pymarl2's (NQLearner), against a transcription of the
authors' per-joint-action loop, under both unavailable-action semantics.

Each case builds two learners with the same weights, one computing the RES target with the
authors' loop and one with the one-line replacement, trains both on the same batch (masks,
-9999999, zero-padded avail_actions after episode end, dead agents with only the no-op) and
compares the targets at every real step and the loss.
"""

from __future__ import annotations

import pytest
import torch
from conftest import BACKENDS, RTOL, assert_close

import res_core
from _pymarl_family import LearnerArgs, NMixer, NQLearner, PyMARLQMixer, Pymarl2QMixer, QLearner, make_batch
from res_core.compat import pymarl_qmix_weights, res_qmix_target, res_vdn_target

SEMANTICS = ["exclude", "authors"]
DTYPES = [torch.float64, torch.float32]


def _pair(learner_cls, args, backend, unavailable, dtype, *, pass_mask=True):
    loop = learner_cls(args, "loop", unavailable, backend, dtype, seed=3)
    fast = learner_cls(args, "res_core", unavailable, backend, dtype, seed=3, pass_mask=pass_mask)
    return loop, fast


def _compare(loop, fast, batch, dtype, steps=2):
    """Trains both learners `steps` times on the batch; targets at real steps and losses agree."""
    mask = batch["filled"][:, :-1].to(dtype)
    mask[:, 1:] = mask[:, 1:] * (1 - batch["terminated"][:, :-2].to(dtype))
    real = mask.squeeze(-1) != 0  # (B, T-1)
    for step in range(steps):
        loss_loop, loss_fast = loop.train(batch), fast.train(batch)
        got, want = fast.last_target_max_qvals, loop.last_target_max_qvals
        assert got.shape == (batch.batch_size, batch.max_seq_length - 1, 1) and got.dtype == dtype
        assert torch.isfinite(got).all(), "padding must give finite values"
        assert_close(got.squeeze(-1)[real], want.squeeze(-1)[real], dtype, what=f"target, update {step}")
        assert_close(torch.tensor(loss_fast), torch.tensor(loss_loop), dtype, what=f"loss, update {step}")
        if fast.args.mixer == "qmix":  # these mixers are QMIX: the fused kernel, verified, computed it
            assert fast.last_target_info.path == "fused", fast.last_target_info
    return got, real


MIXERS = {
    "pymarl-hl1": dict(mixer_family="pymarl", hypernet_layers=1),
    "pymarl-hl2": dict(mixer_family="pymarl", hypernet_layers=2),
    "pymarl2-qmix-abs": dict(mixer_family="pymarl2_qmix", hypernet_layers=2, abs=True),
    "pymarl2-qmix-noabs": dict(mixer_family="pymarl2_qmix", hypernet_layers=1, abs=False),
    "nmix-abs": dict(mixer_family="nmix", abs=True),
    "nmix-noabs": dict(mixer_family="nmix", abs=False),
    "nmix-softplus": dict(mixer_family="nmix", abs=True, qmix_pos_func="softplus", qmix_pos_func_beta=2.0),
    "nmix-quadratic": dict(mixer_family="nmix", abs=True, qmix_pos_func="quadratic"),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
@pytest.mark.parametrize("mixer", list(MIXERS))
def test_authors_learner_float64(mixer, unavailable, backend):
    args = LearnerArgs(n_agents=3, n_actions=5, state_dim=7, obs_dim=6, **MIXERS[mixer])
    batch = make_batch(args, 6, 9, seed=11)
    loop, fast = _pair(QLearner, args, backend, unavailable, torch.float64)
    got, real = _compare(loop, fast, batch, torch.float64)
    assert (got.squeeze(-1)[~real] == 0).all(), "padding steps give 0"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
@pytest.mark.parametrize("mixer", ["pymarl-hl2", "pymarl2-qmix-noabs", "nmix-abs"])
def test_authors_learner_float32(mixer, unavailable, backend):
    args = LearnerArgs(n_agents=4, n_actions=6, state_dim=8, obs_dim=5, **MIXERS[mixer])
    batch = make_batch(args, 5, 8, seed=12, dtype=torch.float32)
    loop, fast = _pair(QLearner, args, backend, unavailable, torch.float32)
    _compare(loop, fast, batch, torch.float32)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("mixer", ["nmix-abs", "nmix-noabs", "pymarl2-qmix-abs"])
def test_pymarl2_nq_learner(mixer, dtype, unavailable, backend):
    args = LearnerArgs(n_agents=3, n_actions=4, state_dim=6, obs_dim=5, **MIXERS[mixer])
    batch = make_batch(args, 4, 10, seed=13, dtype=dtype, full_episodes=2)
    loop, fast = _pair(NQLearner, args, backend, unavailable, dtype)
    _compare(loop, fast, batch, dtype)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
def test_batch_size_equal_to_episode_limit(unavailable, backend):
    # B == T-1 (batch_size == episode_limit): a (B, T-1) target would broadcast silently
    # against rewards (B, T-1, 1) to (B, T-1, T-1); the result must be (B, T-1, 1).
    args = LearnerArgs(n_agents=3, n_actions=5, state_dim=7, obs_dim=6)
    batch = make_batch(args, 7, 8, seed=14)
    loop, fast = _pair(QLearner, args, backend, unavailable, torch.float64)
    _compare(loop, fast, batch, torch.float64)
    args = LearnerArgs(n_agents=2, n_actions=3, state_dim=4, obs_dim=3)
    batch = make_batch(args, 6, 6, seed=15)  # B == T
    loop, fast = _pair(QLearner, args, backend, unavailable, torch.float64)
    _compare(loop, fast, batch, torch.float64)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
def test_mask_none_treats_steps_without_actions_as_padding(unavailable, backend):
    args = LearnerArgs(n_agents=3, n_actions=5, state_dim=7, obs_dim=6)
    batch = make_batch(args, 6, 9, seed=16)
    loop, fast = _pair(QLearner, args, backend, unavailable, torch.float64, pass_mask=False)
    got, real = _compare(loop, fast, batch, torch.float64)
    # every real next state has actions; the zero-padded ones give 0
    padded = ~(batch["avail_actions"][:, 1:] != 0).any(-1).all(-1)  # (B, T-1)
    assert padded.any() and (got.squeeze(-1)[padded] == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_vdn_in_the_authors_learner(dtype, unavailable, backend):
    args = LearnerArgs(n_agents=3, n_actions=5, state_dim=7, obs_dim=6, mixer="vdn")
    batch = make_batch(args, 5, 8, seed=17, dtype=dtype)
    loop, fast = _pair(QLearner, args, backend, unavailable, dtype)
    _compare(loop, fast, batch, dtype)


# --------------------------------------------------------------------------------------------
# Direct properties


def _inputs(seed, b=3, t=6, n=3, k=4, s=5, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    mac_out = torch.randn(b, t, n, k, generator=g, dtype=dtype)
    target_mac_out = torch.randn(b, t, n, k, generator=g, dtype=dtype)
    states = torch.randn(b, t, s, generator=g, dtype=dtype)
    avail = (torch.rand(b, t, n, k, generator=g) < 0.6).to(torch.int32)
    avail[..., 1] = 1
    return mac_out, target_mac_out, states, avail


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
def test_prefilled_minus_9999999_changes_nothing(unavailable, backend):
    mac_out, target_mac_out, states, avail = _inputs(20)
    torch.manual_seed(0)
    mixer, target_mixer = PyMARLQMixer(3, 5, 8, 2).double(), PyMARLQMixer(3, 5, 8, 2).double()
    kw = dict(unavailable=unavailable, layout="pymarl2", backend=backend)
    plain = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.5, **kw)
    filled = res_qmix_target(mac_out.masked_fill(avail == 0, -9999999), target_mac_out.masked_fill(avail == 0, -9999999),
                             mixer, target_mixer, states, avail, 0.5, **kw)
    assert torch.equal(plain, filled)
    vdn_plain = res_vdn_target(mac_out, target_mac_out, avail, 0.5, **kw)
    vdn_filled = res_vdn_target(mac_out.masked_fill(avail == 0, -9999999), target_mac_out.masked_fill(avail == 0, -9999999),
                                avail, 0.5, **kw)
    assert torch.equal(vdn_plain, vdn_filled)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_two_semantics_differ_and_agree_without_unavailable_actions(backend):
    mac_out, target_mac_out, states, avail = _inputs(21)
    torch.manual_seed(1)
    mixer, target_mixer = PyMARLQMixer(3, 5, 8, 1).double(), PyMARLQMixer(3, 5, 8, 1).double()
    tmo = target_mac_out[:, 1:]
    exclude = res_qmix_target(mac_out, tmo, mixer, target_mixer, states, avail, 0.5, backend=backend)
    authors = res_qmix_target(mac_out, tmo, mixer, target_mixer, states, avail, 0.5, unavailable="authors", backend=backend)
    assert not torch.allclose(exclude, authors)
    everything = torch.ones_like(avail)
    a = res_qmix_target(mac_out, tmo, mixer, target_mixer, states, everything, 0.5, backend=backend)
    b = res_qmix_target(mac_out, tmo, mixer, target_mixer, states, None, 0.5, unavailable="authors", backend=backend)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nmix_weights_reproduce_the_mixer(backend):
    args = LearnerArgs(n_agents=3, n_actions=4, state_dim=5, obs_dim=2, qmix_pos_func="softplus", qmix_pos_func_beta=3.0)
    torch.manual_seed(2)
    for abs_flag in (True, False):
        mixer = NMixer(args, abs=abs_flag).double()
        states = torch.randn(2, 4, 5, dtype=torch.float64)
        q = torch.randn(2, 4, 3, dtype=torch.float64)
        mix = pymarl_qmix_weights(mixer, states)
        ours = (torch.nn.functional.elu(torch.einsum("btn,btne->bte", q, mix.w1) + mix.b1) * mix.w2).sum(-1) + mix.b2
        torch.testing.assert_close(ours, mixer(q, states).squeeze(-1), rtol=1e-12, atol=1e-12)


def test_abs_weights_must_agree_with_the_mixer():
    args = LearnerArgs(n_agents=2, n_actions=3, state_dim=4, obs_dim=2, abs=False, hypernet_layers=1)
    mixer = Pymarl2QMixer(args)
    with pytest.raises(ValueError, match="abs_weights=True contradicts the mixer's own abs=False"):
        pymarl_qmix_weights(mixer, torch.randn(3, 4), abs_weights=True)
    w = pymarl_qmix_weights(mixer, torch.randn(3, 4))
    assert (w.w1 < 0).any()  # abs=False read from the mixer


# --------------------------------------------------------------------------------------------
# Bad input


@pytest.fixture
def qmix_case():
    mac_out, target_mac_out, states, avail = _inputs(30)
    torch.manual_seed(3)
    return dict(mac_out=mac_out, target_mac_out=target_mac_out[:, 1:], mixer=PyMARLQMixer(3, 5, 8, 1).double(),
                target_mixer=PyMARLQMixer(3, 5, 8, 1).double(), states=states, avail_actions=avail, beta=0.5)


def _call(case, **override):
    kw = {**case, **override}
    extra = {k: kw.pop(k) for k in ("layout", "unavailable", "mask", "backend") if k in kw}
    return res_qmix_target(kw["mac_out"], kw["target_mac_out"], kw["mixer"], kw["target_mixer"], kw["states"],
                           kw["avail_actions"], kw["beta"], **extra)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_shapes_and_names(qmix_case, backend):
    c = qmix_case
    with pytest.raises(ValueError, match=r"target_mac_out: .* layout='pymarl'.*that is the layout='pymarl2' shape"):
        _call(c, target_mac_out=torch.zeros(3, 6, 3, 4, dtype=torch.float64), backend=backend)
    with pytest.raises(ValueError, match=r"target_mac_out: .* layout='pymarl2'.*that is the layout='pymarl' shape"):
        _call(c, layout="pymarl2", backend=backend)
    with pytest.raises(ValueError, match=r"mac_out: expected shape \(B, T, n, K\)"):
        _call(c, mac_out=torch.zeros(3, 6, 12, dtype=torch.float64), backend=backend)
    with pytest.raises(ValueError, match=r"states: expected batch\['state'\] of shape \(B, T, state_dim\)"):
        _call(c, states=c["states"][:, 1:], backend=backend)
    with pytest.raises(ValueError, match=r"avail_actions: expected batch\['avail_actions'\]"):
        _call(c, avail_actions=c["avail_actions"][:, 1:], backend=backend)
    with pytest.raises(ValueError, match=r"mask: expected shape \(3, 5\) or \(3, 5, 1\)"):
        _call(c, mask=torch.ones(3, 6, 1), backend=backend)
    with pytest.raises(ValueError, match="layout: expected one of"):
        _call(c, layout="epymarl", backend=backend)
    with pytest.raises(ValueError, match="unavailable: expected one of"):
        _call(c, unavailable="mask", backend=backend)
    with pytest.raises(ValueError, match="beta: expected a finite number"):
        _call(c, beta=-1.0, backend=backend)
    with pytest.raises(TypeError, match="target_mac_out: dtype"):
        _call(c, target_mac_out=c["target_mac_out"].float(), backend=backend)
    with pytest.raises(TypeError, match="mixer: expected a PyMARL-style QMixer"):
        _call(c, mixer=torch.nn.Linear(5, 5), backend=backend)
    with pytest.raises(ValueError, match=r"target_mac_out: expected \(B, T-1, n, K\)"):
        res_vdn_target(c["mac_out"], c["mac_out"], c["avail_actions"], 0.5, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unavailable", SEMANTICS)
def test_real_step_without_available_action_names_the_batch_index(qmix_case, unavailable, backend):
    c = qmix_case
    avail = c["avail_actions"].clone()
    avail[1, 4, 2] = 0  # agent 2 at step 4 of episode 1: next state of transition 3
    mask = torch.ones(3, 5, 1)
    msg = r"avail_actions: agent 2 has no available action at batch index \(1, 4\) .* \(mask\[1, 3\] = 1\)"
    with pytest.raises(ValueError, match=msg):
        _call(c, avail_actions=avail, mask=mask, unavailable=unavailable, backend=backend)
    with pytest.raises(ValueError, match=msg):
        res_vdn_target(c["mac_out"], c["target_mac_out"], avail, 0.5, mask=mask, unavailable=unavailable, backend=backend)
    # the same step marked as padding: 0 there, and the other steps unchanged
    mask[1, 3] = 0
    padded = _call(c, avail_actions=avail, mask=mask, unavailable=unavailable, backend=backend)
    assert padded[1, 3, 0] == 0
    full = _call(c, unavailable=unavailable, backend=backend)
    keep = mask.squeeze(-1) != 0
    torch.testing.assert_close(padded.squeeze(-1)[keep], full.squeeze(-1)[keep], rtol=0, atol=0)


def test_lower_level_mask_and_keepdim():
    mac_out, target_mac_out, states, avail = _inputs(31)
    q, tq, av = mac_out[:, 1:], target_mac_out[:, 1:], avail[:, 1:] != 0
    av[0, 2] = False  # a zero-padded state
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[0, 2] = False
    for backend in BACKENDS:
        with pytest.raises(ValueError, match=r"agent 0 at batch index \(0, 2\) has no available action"):
            res_core.vdn_subspace_target(q, tq, 0.5, avail_actions=av, backend=backend)
        values, _ = res_core.vdn_subspace_target(q, tq, 0.5, avail_actions=av, mask=mask, keepdim=True, backend=backend)
        unmasked, _ = res_core.vdn_subspace_target(q[1:], tq[1:], 0.5, avail_actions=av[1:], backend=backend)
        assert values.shape == (3, 5, 1) and values[0, 2, 0] == 0
        assert_close(values[1:, :, 0], unmasked, torch.float64, what=f"vdn[{backend}]")
    assert RTOL[torch.float64] == 1e-10
