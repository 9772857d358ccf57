"""The learner's loss and gradients against an independent float64 loop, for every preset.

The reference never calls the learner, the DRQN module or a res_core operator: it runs the DRQN by
its equations (fc, ReLU, PyTorch's GRU gates, fc) step by step, evaluates the current and the
target mixers' own ``forward`` on every joint action it needs, takes the softmax over the greedy
subspace (or the max, the full joint space, the per-agent softmax) with the weights from the
network the preset names, applies ``(1 - terminated)`` and the padding mask, computes the
discounted return by a backward loop, and forms the RES loss. Every parameter of both target
networks is perturbed, so current-versus-target selection matters; the batches hold terminated
episodes, episodes cut by the limit, padding and unavailable actions; beta is 0.05 (the paper's,
near-uniform weights) and 5 (far from uniform).
"""
from __future__ import annotations

import copy
import itertools
import math

import pytest
import torch

from torch.func import functional_call

from res_core.app.buffer import EpisodeBatch
from res_core.app.config import PRESETS, TrainConfig, resolve
from res_core.app.learner import Learner

N_AGENTS, N_ACTIONS, OBS_DIM, STATE_DIM, T = 3, 4, 5, 7, 6
GAMMA, LAMBDA = 0.9, 0.3
# (length, terminated at its last real step): cut by the limit, terminal, short and cut, terminal at the limit
EPISODES = ((T, False), (4, True), (2, True), (3, False), (T, True))


def make_batch(seed: int) -> EpisodeBatch:
    """B = len(EPISODES) padded episodes with random observations, states, rewards and action masks."""
    g = torch.Generator().manual_seed(seed)
    B = len(EPISODES)
    filled = torch.zeros(B, T)
    terminated = torch.zeros(B, T)
    for b, (length, term) in enumerate(EPISODES):
        filled[b, :length] = 1.0
        terminated[b, length - 1] = float(term)
    avail = torch.rand(B, T + 1, N_AGENTS, N_ACTIONS, generator=g) < 0.6
    avail[..., int(torch.randint(N_ACTIONS, (1,), generator=g))] = True  # at least one action each
    actions = torch.multinomial(avail[:, :T].reshape(-1, N_ACTIONS).float(), 1, generator=g)  # available ones
    actions = actions.reshape(B, T, N_AGENTS) * filled[..., None].long()  # padding stores action 0
    real_slot = (torch.arange(T + 1)[None] <= torch.tensor([length for length, _ in EPISODES])[:, None]).float()
    return EpisodeBatch(
        obs=torch.randn(B, T + 1, N_AGENTS, OBS_DIM, generator=g) * real_slot[..., None, None],  # zero padding
        state=torch.randn(B, T + 1, STATE_DIM, generator=g),
        avail=avail, actions=actions, reward=torch.randn(B, T, generator=g) * filled,
        terminated=terminated, filled=filled)


def make_learner(algo: str, beta: float, seed: int) -> Learner:
    p = PRESETS[algo]
    cfg = resolve(TrainConfig(algo=algo, gamma=GAMMA, res_beta=beta, res_lambda=0.0 if p.regularizer == "none" else LAMBDA,
                              rnn_hidden_dim=16, mixing_embed_dim=8, hypernet_embed=12, out="unused"))
    torch.manual_seed(seed)
    learner = Learner(cfg, N_AGENTS, N_ACTIONS, OBS_DIM, STATE_DIM)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():  # both target networks differ from the current ones in every parameter
        for prm in [*learner.target_agent.parameters(), *learner.target_mixer.parameters()]:
            prm.add_(0.15 * torch.randn(prm.shape, generator=g))
    return learner


# ----------------------------------------------------------------------------- the reference
def drqn_utilities(agent, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """One episode by the DRQN's equations: obs (T+1, n, d), actions (T, n) -> Q (T+1, n, K) float64.

    x_t = [o_t | onehot(u_{t-1}) (zeros at t = 0) | onehot(agent)], e = relu(W1 x + b1),
    r = σ(W_ir e + b_ir + W_hr h + b_hr), z = σ(W_iz e + b_iz + W_hz h + b_hz),
    ñ = tanh(W_in e + b_in + r ⊙ (W_hn h + b_hn)), h' = (1 − z) ⊙ ñ + z ⊙ h, Q = W2 h' + b2.
    """
    w = {k: v.double() for k, v in agent.named_parameters()}
    H = w["fc1.weight"].shape[0]
    (W_ir, W_iz, W_in), (W_hr, W_hz, W_hn) = w["rnn.weight_ih_l0"].split(H), w["rnn.weight_hh_l0"].split(H)
    (b_ir, b_iz, b_in), (b_hr, b_hz, b_hn) = w["rnn.bias_ih_l0"].split(H), w["rnn.bias_hh_l0"].split(H)
    h = torch.zeros(N_AGENTS, H, dtype=torch.float64)
    out = []
    for t in range(obs.shape[0]):
        last = torch.zeros(N_AGENTS, N_ACTIONS, dtype=torch.float64)
        if t > 0:
            last[torch.arange(N_AGENTS), actions[t - 1]] = 1.0
        x = torch.cat([obs[t].double(), last, torch.eye(N_AGENTS, dtype=torch.float64)], 1)  # (n, d + K + n)
        e = torch.relu(x @ w["fc1.weight"].T + w["fc1.bias"])
        r = torch.sigmoid(e @ W_ir.T + b_ir + h @ W_hr.T + b_hr)
        z = torch.sigmoid(e @ W_iz.T + b_iz + h @ W_hz.T + b_hz)
        cand = torch.tanh(e @ W_in.T + b_in + r * (h @ W_hn.T + b_hn))
        h = (1 - z) * cand + z * h
        out.append(h @ w["fc2.weight"].T + w["fc2.bias"])
    return torch.stack(out)  # (T+1, n, K)


def softmax_mean(logits: list[torch.Tensor], values: list[torch.Tensor], beta: float) -> torch.Tensor:
    """Σ_i exp(β l_i − β max l) v_i / Σ_i exp(β l_i − β max l), written out."""
    m = max(float(x) for x in logits)
    weights = [torch.exp(beta * (x - m)) for x in logits]
    return sum(wi * vi for wi, vi in zip(weights, values)) / sum(weights)


def operator_value(cfg, mixer, target_mixer, q_next, tq_next, avail, s_next) -> torch.Tensor:
    """The target operator at one next state s' (float64): q_next / tq_next (n, K) current / target utilities."""
    sel_q, sel_mixer = (q_next, mixer) if cfg.double_q else (tq_next, target_mixer)
    allowed = [[k for k in range(N_ACTIONS) if avail[a, k]] for a in range(N_AGENTS)]

    def q_tot(net, q, joint):  # the mixer's own forward on one joint action
        return net(q[torch.arange(N_AGENTS), torch.tensor(joint)][None], s_next[None])[0]

    greedy = [max(allowed[a], key=lambda k: (float(sel_q[a, k]), -k)) for a in range(N_AGENTS)]  # ties: lowest index
    if cfg.target == "max":
        return q_tot(target_mixer, tq_next, greedy)
    if cfg.target == "agentwise":
        per_agent = torch.stack([softmax_mean([sel_q[a, k] for k in allowed[a]], [tq_next[a, k] for k in allowed[a]],
                                              cfg.res_beta) for a in range(N_AGENTS)])
        return target_mixer(per_agent[None], s_next[None])[0]
    if cfg.target == "full":
        joints = list(itertools.product(range(N_ACTIONS), repeat=N_AGENTS))
    else:  # the greedy subspace, the greedy joint action once per agent (the authors' count)
        joints = [greedy[:a] + [k] + greedy[a + 1:] for a in range(N_AGENTS) for k in allowed[a]]
    return softmax_mean([q_tot(sel_mixer, sel_q, u) for u in joints], [q_tot(target_mixer, tq_next, u) for u in joints],
                        cfg.res_beta)


def float64_forward(module):
    """The module's own forward with its parameters cast to float64 (differentiable in the originals)."""
    params = {k: v.double() for k, v in module.named_parameters()}
    return lambda *args: functional_call(module, params, args)


def reference_loss(learner: Learner, batch: EpisodeBatch):
    """(loss, q_tot (B, T), target (B, T)) in float64, by loops; the current networks carry gradients."""
    cfg = learner.cfg
    agent, target_agent = learner.agent, learner.target_agent
    mixer, target_mixer = float64_forward(learner.mixer), float64_forward(learner.target_mixer)
    B = batch.batch_size
    q_tot = torch.zeros(B, T, dtype=torch.float64)
    target = torch.zeros(B, T, dtype=torch.float64)
    for b in range(B):
        qs = drqn_utilities(agent, batch.obs[b], batch.actions[b])  # (T+1, n, K), with gradient
        with torch.no_grad():
            tqs = drqn_utilities(target_agent, batch.obs[b], batch.actions[b])
        states = batch.state[b].double()
        for t in range(T):
            chosen = qs[t, torch.arange(N_AGENTS), batch.actions[b, t]]  # (n,)
            q_tot[b, t] = mixer(chosen[None], states[t][None])[0]
            with torch.no_grad():
                target[b, t] = operator_value(cfg, mixer, target_mixer, qs[t + 1].detach(), tqs[t + 1],
                                              batch.avail[b, t + 1], states[t + 1])
    mask, reward, not_done = batch.filled.double(), batch.reward.double(), 1.0 - batch.terminated.double()
    returns = torch.zeros(B, T, dtype=torch.float64)
    for b in range(B):
        acc = 0.0
        for t in reversed(range(T)):
            acc = (reward[b, t] + cfg.gamma * acc) * mask[b, t]  # the return stops where the episode does
            returns[b, t] = acc
    y = reward + cfg.gamma * not_done * target
    n_valid = mask.sum()
    td_loss = (((q_tot - y) * mask) ** 2).sum() / n_valid
    diff = q_tot - returns
    if cfg.regularizer == "re_plus":
        diff = diff.clamp(min=0.0)
    reg_loss = ((diff * mask) ** 2).sum() / n_valid if cfg.regularizer != "none" else torch.zeros((), dtype=torch.float64)
    return td_loss + cfg.res_lambda * reg_loss, q_tot, target


# ----------------------------------------------------------------------------- the tests
PRESET_NAMES = [name for name in PRESETS if PRESETS[name].target != "full"]


@pytest.mark.parametrize("beta", [0.05, 5.0])
@pytest.mark.parametrize("algo", PRESET_NAMES)
def test_loss_and_gradients_match_the_float64_loop(algo, beta):
    learner = make_learner(algo, beta, seed=3)
    batch = make_batch(seed=11)
    loss, stats = learner.loss(batch)
    ref, q_tot, target = reference_loss(learner, batch)
    assert math.isclose(loss.item(), ref.item(), rel_tol=3e-5, abs_tol=1e-6), (loss.item(), ref.item())
    mask = batch.filled.double()
    assert math.isclose(stats["q_taken_mean"], float((q_tot.detach() * mask).sum() / mask.sum()), rel_tol=1e-4, abs_tol=1e-6)
    # the current network's gradient: the learner's float32 pass (native DRQN backward) against autograd
    # through the float64 loop
    grads = torch.autograd.grad(loss, learner.params)
    ref_grads = torch.autograd.grad(ref, learner.params)
    for g, rg in zip(grads, ref_grads):
        assert torch.allclose(g, rg, rtol=2e-4, atol=2e-6), (g - rg).abs().max()


def test_the_reference_sees_what_the_mutations_change():
    """The batches and networks make each learner choice matter: terminal steps, the estimator's
    network, current-versus-target mixer weights (a check of the test itself)."""
    batch = make_batch(seed=11)
    learner = make_learner("res_qmix", 5.0, seed=3)
    ref, _, target = reference_loss(learner, batch)
    single = copy.copy(learner)
    single.cfg = resolve(TrainConfig(**{**learner.cfg.__dict__, "algo": "res_qmix_single", "double_q": False}))
    assert abs(reference_loss(single, batch)[0].item() - ref.item()) > 1e-3
    # the target network's mixer is not the current one
    s = batch.state[0, 1:].double()
    q = torch.randn(T, N_AGENTS, dtype=torch.float64)
    assert (float64_forward(learner.mixer)(q, s) - float64_forward(learner.target_mixer)(q, s)).abs().max() > 1e-2
    assert batch.terminated.sum() >= 2 and (1 - batch.filled).sum() >= 5 and not batch.avail.all()


def test_full_space_target_against_the_loop_and_bounded_by_the_max():
    """target 'full' (all K^n joint actions, no masks): the loop's value; ≤ the max over the joint
    actions; → the double-Q max as beta → ∞."""
    batch = make_batch(seed=5)
    batch.avail[:] = True
    for beta in (0.05, 5.0):
        learner = make_learner("res_qmix_full", beta, seed=2)
        loss, _ = learner.loss(batch)
        assert math.isclose(loss.item(), reference_loss(learner, batch)[0].item(), rel_tol=3e-5, abs_tol=1e-6)
    learner = make_learner("res_qmix_full", 0.05, seed=2)
    with torch.no_grad():
        qs, tqs = learner.agent_qs(learner.agent, batch), learner.agent_qs(learner.target_agent, batch)
        full = learner.target_values(batch, qs, tqs).double()  # (B, T)
        joints = torch.tensor(list(itertools.product(range(N_ACTIONS), repeat=N_AGENTS)))  # (K^n, n)
        tq = tqs[:, 1:].double()  # (B, T, n, K)
        per_joint = tq[..., torch.arange(N_AGENTS), joints]  # (B, T, K^n, n)
        s = batch.state[:, 1:, None].double().expand(-1, -1, len(joints), -1)
        values = float64_forward(learner.target_mixer)(per_joint, s)  # (B, T, K^n)
        assert (full <= values.max(-1).values + 1e-5).all()
        learner.cfg = resolve(TrainConfig(**{**learner.cfg.__dict__, "res_beta": 1e4}))
        sharp = learner.target_values(batch, qs, tqs).double()
        sel = float64_forward(learner.mixer)(qs[:, 1:].double()[..., torch.arange(N_AGENTS), joints], s)
        best = sel.argmax(-1, keepdim=True)  # the joint action the current network ranks first
        assert torch.allclose(sharp, values.gather(-1, best)[..., 0], atol=1e-4)
