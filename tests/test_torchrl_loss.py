"""res_core.torchrl.RESQMixerLoss against independent references: its TD target per transition
(read back from the priority it writes) against a float64 brute force through TorchRL's own mixer
forward, with action masks and terminal states; its loss and gradients against a hand-written
TorchRL-style loop; TD(lambda) against the recursion written out; target="max" with
double_q=False against TorchRL's own QMixerLoss."""
from __future__ import annotations

import copy
import warnings

import pytest
import torch

pytest.importorskip("torchrl")
from _torchrl_reference import max_next_values, mixer_value, res_next_values  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModule, TensorDictSequential  # noqa: E402
from torchrl.modules import MLP, QMixer, QValueModule, VDNMixer  # noqa: E402
from torchrl.objectives import QMixerLoss, ValueEstimators  # noqa: E402

from res_core.torchrl import RESQMixerLoss  # noqa: E402

warnings.filterwarnings("ignore", category=UserWarning, module="torchrl")
N, K, D, GAMMA = 3, 4, 5, 0.9


def _networks(kind, seed=0):
    torch.manual_seed(seed)
    mlp = MLP(in_features=D, out_features=K, depth=1, num_cells=8).double()
    net = TensorDictModule(mlp, in_keys=[("agents", "observation")], out_keys=[("agents", "action_value")])
    qv = QValueModule(action_value_key=("agents", "action_value"), action_mask_key=("agents", "action_mask"),
                      out_keys=[("agents", "action"), ("agents", "action_value"), ("agents", "chosen_action_value")],
                      action_space="categorical")
    policy = TensorDictSequential(net, qv)
    if kind == "qmix":
        mixer = TensorDictModule(QMixer((N, D), 8, N, "cpu").double(), in_keys=[("agents", "chosen_action_value"),
                                 ("agents", "observation")], out_keys=["chosen_action_value"])
    else:
        mixer = TensorDictModule(VDNMixer(N, "cpu"), in_keys=[("agents", "chosen_action_value")],
                                 out_keys=["chosen_action_value"])
    return policy, mixer


def _batch(lead, seed=1):
    g = torch.Generator().manual_seed(seed)
    def mask():
        m = torch.rand(*lead, N, K, generator=g) > 0.4
        m[..., 1] = True
        return m
    terminated = torch.rand(*lead, 1, generator=g) < 0.3
    next_mask = mask()
    next_mask[terminated.squeeze(-1)] = False  # a terminal state: no action available (as SMAC pads it)
    return TensorDict({
        "agents": TensorDict({"observation": torch.randn(*lead, N, D, generator=g, dtype=torch.float64),
                              "action": torch.full((*lead, N), 1), "action_mask": mask()}, [*lead, N]),
        "discounted_return": torch.randn(*lead, 1, generator=g, dtype=torch.float64),
        "next": TensorDict({
            "agents": TensorDict({"observation": torch.randn(*lead, N, D, generator=g, dtype=torch.float64),
                                  "action_mask": next_mask}, [*lead, N]),
            "reward": torch.randn(*lead, 1, generator=g, dtype=torch.float64),
            "terminated": terminated, "done": terminated | (torch.rand(*lead, 1, generator=g) < 0.2)}, list(lead)),
    }, list(lead))


def _loss(kind, **kw):
    policy, mixer = _networks(kind)
    loss = RESQMixerLoss(policy, mixer, action_space="categorical", **kw)
    # Target parameters that differ from the current ones, as after some training.
    target_policy, target_mixer = copy.deepcopy(policy), copy.deepcopy(mixer)
    torch.manual_seed(7)
    with torch.no_grad():
        for p in list(target_policy.parameters()) + list(target_mixer.parameters()):
            p.add_(0.3 * torch.randn_like(p))
    loss.target_local_value_network_params.data.update_(TensorDict.from_module(target_policy).data)
    if list(target_mixer.parameters()):
        loss.target_mixer_network_params.data.update_(TensorDict.from_module(target_mixer).data)
    return loss, policy, mixer, target_policy, target_mixer


def _reference(td, policy, mixer, target_policy, target_mixer, beta, double_q=True, target="res"):
    """Hand-written: utilities from the raw MLPs, Q_tot and next values through TorchRL's mixer forward."""
    lead = td.batch_size
    mlp, target_mlp = policy.module[0].module, target_policy.module[0].module
    mix, target_mix = mixer.module, target_mixer.module
    obs, nobs = td["agents", "observation"], td["next", "agents", "observation"]
    flat = lambda t: t.reshape(-1, *t.shape[len(lead):])  # noqa: E731
    q = mlp(obs)  # (*B, n, K), with grad
    chosen = q.gather(-1, td["agents", "action"].unsqueeze(-1))  # (*B, n, 1)
    q_tot = (mix(chosen, obs) if mix.needs_state else mix(chosen)).squeeze(-1)  # (*B)
    with torch.no_grad():
        nq, ntq = (mlp(nobs), target_mlp(nobs)) if double_q else (target_mlp(nobs), target_mlp(nobs))
        avail, term = td["next", "agents", "action_mask"], td["next", "terminated"].reshape(-1)
        states = flat(nobs) if mix.needs_state else None
        select = mix if double_q else target_mix
        live = (~term).nonzero().squeeze(-1)
        value = torch.zeros(term.shape, dtype=torch.float64)
        args = (flat(nq)[live], flat(ntq)[live])
        st = None if states is None else states[live]
        if target == "res":
            value[live] = res_next_values(*args, select, target_mix, st, flat(avail)[live], beta)
        else:
            value[live] = max_next_values(*args, target_mix, st, flat(avail)[live])
    return q_tot, value.reshape(lead)


@pytest.mark.parametrize("kind", ["qmix", "vdn"])
@pytest.mark.parametrize("double_q", [True, False])
def test_td0_target_and_loss_equal_the_brute_force(kind, double_q):
    loss, *nets = _loss(kind, res_beta=0.8, res_lambda=0.25, double_q=double_q)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((9,))
    out = loss(td)
    assert loss.last_target_info.path == "fused", loss.last_target_info
    q_tot, value = _reference(td, *nets, 0.8, double_q=double_q)
    r, term = td["next", "reward"].squeeze(-1), td["next", "terminated"].squeeze(-1)
    y = r + GAMMA * (~term) * value
    torch.testing.assert_close(td["td_error"].squeeze(-1), (q_tot - y).pow(2).detach(), rtol=1e-9, atol=1e-9)
    ret = td["discounted_return"].squeeze(-1)
    want_td, want_reg = (q_tot - y).pow(2).mean(), 0.25 * (q_tot - ret).pow(2).mean()
    torch.testing.assert_close(out["loss_td"], want_td.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["loss_res_reg"], want_reg.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["loss"], (want_td + want_reg).detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["target_value_mean"], y.mean(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["discounted_return_mean"], ret.mean(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["q_tot_minus_return_mean"], (q_tot - ret).mean().detach(), rtol=1e-10, atol=1e-10)
    assert bool(term.any()) and bool((~term).any())  # the batch has both


@pytest.mark.parametrize("kind", ["qmix", "vdn"])
def test_gradients_equal_a_hand_written_loop(kind):
    loss, policy, mixer, target_policy, target_mixer = _loss(kind, res_beta=0.5, res_lambda=0.5)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((8,), seed=3)
    loss(td.clone())["loss"].backward()
    theirs = {name: p.grad.clone() for name, p in loss.named_parameters() if p.grad is not None}
    loss.zero_grad()
    q_tot, value = _reference(td, policy, mixer, target_policy, target_mixer, 0.5)
    y = td["next", "reward"].squeeze(-1) + GAMMA * (~td["next", "terminated"].squeeze(-1)) * value
    ((q_tot - y).pow(2).mean() + 0.5 * (q_tot - td["discounted_return"].squeeze(-1)).pow(2).mean()).backward()
    ours = {name: p.grad.clone() for name, p in loss.named_parameters() if p.grad is not None}
    assert theirs.keys() == ours.keys() and len(ours) >= 4
    for name in ours:
        torch.testing.assert_close(theirs[name], ours[name], rtol=1e-9, atol=1e-10, msg=name)


def test_the_regularizer_averages_over_the_known_returns_only():
    loss, *nets = _loss("qmix", res_beta=0.8, res_lambda=0.25)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((9,), seed=8)
    known = torch.tensor([True, False, True, True, False, True, False, True, True]).unsqueeze(-1)
    td["discounted_return_known"] = known
    td["discounted_return"][~known] = 1e6  # unknown returns must not enter
    out = loss(td.clone())
    q_tot, _ = _reference(td, *nets, 0.8)
    ret, k = td["discounted_return"].squeeze(-1), known.squeeze(-1)
    want = 0.25 * (q_tot[k] - ret[k]).pow(2).sum() / k.sum()
    torch.testing.assert_close(out["loss_res_reg"], want.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["discounted_return_mean"], ret[k].mean(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["q_tot_minus_return_mean"], (q_tot[k] - ret[k]).mean().detach(),
                               rtol=1e-10, atol=1e-10)
    del td["discounted_return_known"]  # without the key every return counts
    assert float(loss(td.clone())["loss_res_reg"]) > 1e10


def test_without_the_regularizer_the_return_is_logged_where_the_batch_has_it():
    """QMIX's arm (res_lambda = 0) logs the same mean return and bias as RES's, and needs no return."""
    loss, *nets = _loss("qmix", res_beta=0.8, res_lambda=0.0)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((9,), seed=5)
    out = loss(td.clone())
    q_tot, _ = _reference(td, *nets, 0.8)
    ret = td["discounted_return"].squeeze(-1)
    assert float(out["loss_res_reg"]) == 0.0
    torch.testing.assert_close(out["discounted_return_mean"], ret.mean(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["q_tot_minus_return_mean"], (q_tot - ret).mean().detach(), rtol=1e-10, atol=1e-10)
    del td["discounted_return"]
    out = loss(td.clone())
    assert "discounted_return_mean" not in out.keys() and "q_tot_minus_return_mean" not in out.keys()
    torch.testing.assert_close(out["q_tot_mean"], q_tot.mean().detach(), rtol=1e-10, atol=1e-10)


def test_td_lambda_over_sequences_equals_the_recursion():
    loss, *nets = _loss("qmix", res_beta=0.6, res_lambda=0.0)
    loss.make_value_estimator(ValueEstimators.TDLambda, gamma=GAMMA, lmbda=0.7)
    td = _batch((2, 6), seed=5)
    td.refine_names(..., "time")
    loss(td)
    q_tot, value = _reference(td, *nets, 0.6)
    r, term, done = (td["next", k].squeeze(-1) for k in ("reward", "terminated", "done"))
    y = torch.zeros_like(r)
    for b in range(r.shape[0]):
        g = None
        for t in reversed(range(r.shape[1])):
            boot = GAMMA * (~term[b, t]) * value[b, t]
            if g is None or done[b, t]:  # the batch's end or an episode's end: bootstrap only
                g = r[b, t] + boot
            else:
                g = r[b, t] + (1 - 0.7) * boot + 0.7 * GAMMA * (~term[b, t]) * g
            y[b, t] = g
    # TorchRL's vectorized TD(lambda) goes through float32 discount matrices: ~1e-7 relative.
    torch.testing.assert_close(td["td_error"].squeeze(-1), (q_tot - y).pow(2).detach(), rtol=1e-5, atol=1e-6)


def test_max_target_with_double_q_false_is_torchrls_own_qmixer_loss():
    loss, policy, mixer, target_policy, target_mixer = _loss("qmix", res_beta=None, res_lambda=0.0, target="max",
                                                             double_q=False)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    theirs = QMixerLoss(policy, mixer, action_space="categorical")
    theirs.target_local_value_network_params.data.update_(loss.target_local_value_network_params.data)
    theirs.target_mixer_network_params.data.update_(loss.target_mixer_network_params.data)
    theirs.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((10,), seed=4)
    torch.testing.assert_close(loss(td.clone())["loss"], theirs(td.clone())["loss"], rtol=1e-12, atol=1e-12)


def test_max_target_with_double_q_selects_with_the_current_network():
    loss, *nets = _loss("qmix", res_beta=None, res_lambda=0.0, target="max")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((9,), seed=6)
    loss(td)
    q_tot, value = _reference(td, *nets, None, target="max")
    y = td["next", "reward"].squeeze(-1) + GAMMA * (~td["next", "terminated"].squeeze(-1)) * value
    torch.testing.assert_close(td["td_error"].squeeze(-1), (q_tot - y).pow(2).detach(), rtol=1e-9, atol=1e-9)


def test_bad_arguments_are_named():
    policy, mixer = _networks("qmix")
    with pytest.raises(ValueError, match="res_beta"):
        RESQMixerLoss(policy, mixer, res_beta=None, res_lambda=0.1, action_space="categorical")
    with pytest.raises(ValueError, match="res_lambda"):
        RESQMixerLoss(policy, mixer, res_beta=0.1, res_lambda=-1.0, action_space="categorical")
    with pytest.raises(ValueError, match="target"):
        RESQMixerLoss(policy, mixer, res_beta=0.1, res_lambda=0.1, target="softmax", action_space="categorical")
    loss = RESQMixerLoss(policy, mixer, res_beta=0.1, res_lambda=0.1, action_space="categorical")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    td = _batch((4,))
    del td["discounted_return"]
    with pytest.raises(KeyError, match="discounted_return"):
        loss(td)
    loss.set_keys(discounted_return="my_return")
    td["my_return"] = torch.zeros(4, 1, dtype=torch.float64)
    assert torch.isfinite(loss(td)["loss"])
    assert "my_return" in loss.in_keys and ("next", "agents", "action_mask") in loss.in_keys


def test_mixer_value_helper_is_torchrls_forward():
    """The reference calls the mixer as TorchRL's QMixerLoss does: (*B, n, 1) and a state."""
    _, mixer = _networks("qmix")
    chosen, state = torch.randn(N, dtype=torch.float64), torch.randn(N, D, dtype=torch.float64)
    got = mixer_value(mixer.module, chosen, state)
    td = TensorDict({"agents": TensorDict({"chosen_action_value": chosen.reshape(1, N, 1),
                                           "observation": state.reshape(1, N, D)}, [1, N])}, [1])
    assert got == pytest.approx(float(mixer(td)["chosen_action_value"].reshape(())), abs=1e-12)
