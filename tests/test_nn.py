"""Networks: DRQN shapes and step/sequence equivalence; QMixer weights vs forward vs the fused kernels."""
from __future__ import annotations

import itertools

import pytest
import torch

import res_core
from res_core.nn import QMixer, RNNAgent, VDNMixer


def test_agent_shapes_and_step_equals_sequence():
    torch.manual_seed(0)
    B, T, n, obs_dim, K = 3, 6, 4, 7, 5
    agent = RNNAgent(obs_dim, n, K, rnn_hidden_dim=16)
    obs = torch.randn(B, T, n, obs_dim)
    actions = torch.randint(0, K, (B, T, n))
    last = torch.cat([torch.full((B, 1, n), -1), actions[:, :-1]], dim=1)  # (B, T, n)
    inputs = agent.build_inputs(obs, last)  # (B, T, n, in)
    assert inputs.shape == (B, T, n, obs_dim + K + n)
    # no previous action at t=0: zero one-hot; the agent id one-hot is the identity
    assert torch.all(inputs[:, 0, :, obs_dim:obs_dim + K] == 0)
    assert torch.equal(inputs[0, 0, :, obs_dim + K:], torch.eye(n))
    qs_seq, h_seq = agent(inputs, agent.init_hidden(B))
    assert qs_seq.shape == (B, T, n, K) and h_seq.shape == (B, n, 16)
    h = agent.init_hidden(B)
    steps = []
    for t in range(T):
        q, h = agent.step(inputs[:, t], h)
        steps.append(q)
    torch.testing.assert_close(torch.stack(steps, 1), qs_seq, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(h, h_seq, rtol=1e-5, atol=1e-6)


def torch_inputs(obs, last, n_actions, n_agents):
    """The DRQN input written with torch's one_hot and cat (the formula build_inputs had before)."""
    onehot = torch.nn.functional.one_hot(last.clamp(min=0), n_actions).to(obs.dtype) * (last >= 0).unsqueeze(-1)
    ids = torch.eye(n_agents, dtype=obs.dtype).expand(*obs.shape[:-2], n_agents, n_agents)
    return torch.cat([obs, onehot, ids], dim=-1)


@pytest.mark.parametrize("lead, dtype", [((8,), torch.float32), ((4, 26), torch.float32), ((2, 3), torch.float64), ((0, 5), torch.float32)])
def test_build_inputs_equals_the_one_hot_formula(lead, dtype):
    torch.manual_seed(3)
    n, d, K = 3, 7, 5
    agent = RNNAgent(d, n, K)
    obs = torch.randn(*lead, n, d, dtype=dtype)
    last = torch.randint(-1, K, (*lead, n))
    got = agent.build_inputs(obs, last)
    assert got.dtype == dtype and got.shape == (*lead, n, d + K + n)
    assert torch.equal(got, torch_inputs(obs, last, K, n))


def test_build_inputs_bad_input():
    agent = RNNAgent(4, 2, 3)
    obs = torch.zeros(5, 2, 4)
    with pytest.raises(ValueError, match=r"last_actions must be in \[-1, 3\)"):
        agent.build_inputs(obs, torch.full((5, 2), 3))
    with pytest.raises(ValueError, match=r"last_actions must be in \[-1, 3\)"):
        agent.build_inputs(obs, torch.full((5, 2), -2))
    with pytest.raises(ValueError, match=r"expected obs \(\.\.\., 2, 4\)"):
        agent.build_inputs(torch.zeros(5, 2, 5), torch.zeros(5, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="same leading shape"):
        agent.build_inputs(obs, torch.zeros(4, 2, dtype=torch.int64))


def test_agents_share_parameters_but_ids_differ():
    torch.manual_seed(1)
    agent = RNNAgent(3, 2, 4, rnn_hidden_dim=8)
    obs = torch.zeros(1, 1, 2, 3)  # same observation for both agents
    qs, _ = agent(agent.build_inputs(obs, torch.full((1, 1, 2), -1)), agent.init_hidden(1))
    assert not torch.allclose(qs[0, 0, 0], qs[0, 0, 1])  # distinguished by the id one-hot


def test_qmixer_weights_shapes_monotone_and_forward():
    torch.manual_seed(2)
    n, S, E = 3, 11, 8
    mixer = QMixer(n, S, mixing_embed_dim=E, hypernet_embed=16)
    states = torch.randn(4, 5, S)
    w = mixer.weights(states)
    assert isinstance(w, res_core.QMixWeights)
    assert w.w1.shape == (4, 5, n, E) and w.b1.shape == (4, 5, E) and w.w2.shape == (4, 5, E) and w.b2.shape == (4, 5)
    assert (w.w1 >= 0).all() and (w.w2 >= 0).all()
    q = torch.randn(4, 5, n)
    expected = (torch.nn.functional.elu(torch.einsum("btn,btne->bte", q, w.w1) + w.b1) * w.w2).sum(-1) + w.b2
    torch.testing.assert_close(mixer(q, states), expected)
    # monotone in every agent's utility
    bumped = q.clone()
    bumped[..., 1] += 1.0
    assert (mixer(bumped, states) >= mixer(q, states) - 1e-6).all()


def test_vdn_mixer_sums():
    q = torch.randn(2, 3, 4)
    torch.testing.assert_close(VDNMixer()(q, None), q.sum(-1))


def _brute_subspace(mixer_cur, mixer_tgt, state, q, tq, beta, dedup):
    """Eq. 19 by enumeration with the mixers' own forward: greedy from q, then U_1 u ... u U_n
    (with dedup=False the greedy joint action is counted once per agent, n times)."""
    n, K = q.shape[-2:]
    greedy = q.argmax(-1)
    joint = []
    for a in range(n):
        for k in range(K):
            u = greedy.clone()
            u[a] = k
            if dedup and k == greedy[a] and a > 0:
                continue
            joint.append(u)
    joint = torch.stack(joint)  # (M, n)
    rows = torch.arange(n)
    w = mixer_cur(q[rows, joint], state.expand(len(joint), -1))  # (M,)
    v = mixer_tgt(tq[rows, joint], state.expand(len(joint), -1))  # (M,)
    return (torch.softmax(beta * w, 0) * v).sum()


@pytest.mark.parametrize("dedup", [False, True])
@pytest.mark.parametrize("beta", [0.05, 1.0, 20.0])
def test_qmixer_weights_feed_the_subspace_kernel(beta, dedup):
    """The weights QMixer exposes are what res_core's fused kernel expects (same Q_tot)."""
    torch.manual_seed(3)
    n, K, S = 3, 4, 6
    cur, tgt = QMixer(n, S, 8, 16), QMixer(n, S, 8, 16)
    states = torch.randn(5, S)
    q, tq = torch.randn(5, n, K), torch.randn(5, n, K)
    with torch.no_grad():
        values, greedy = res_core.qmix_subspace_target(q, tq, cur.weights(states), tgt.weights(states), beta, dedup=dedup)
        assert values.shape == (5,) and greedy.shape == (5, n)
        assert torch.equal(greedy, q.argmax(-1))
        for i in range(5):
            ref = _brute_subspace(cur, tgt, states[i], q[i], tq[i], beta, dedup)
            assert abs(float(values[i]) - float(ref)) < 1e-4, (i, float(values[i]), float(ref))


def test_qmixer_weights_feed_the_full_space_kernel():
    torch.manual_seed(4)
    n, K, S, beta = 2, 3, 5, 0.7
    cur, tgt = QMixer(n, S, 4, 8), QMixer(n, S, 4, 8)
    states = torch.randn(3, S)
    q, tq = torch.randn(3, n, K), torch.randn(3, n, K)
    with torch.no_grad():
        got = res_core.full_space_target(q, tq, cur.weights(states), tgt.weights(states), beta)
        for i in range(3):
            joint = torch.tensor(list(itertools.product(range(K), repeat=n)))  # (K^n, n)
            rows = torch.arange(n)
            w = cur(q[i][rows, joint], states[i].expand(len(joint), -1))
            v = tgt(tq[i][rows, joint], states[i].expand(len(joint), -1))
            ref = (torch.softmax(beta * w, 0) * v).sum()
            assert abs(float(got[i]) - float(ref)) < 1e-4
