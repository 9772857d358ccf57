"""res_core.drqn_step (one acting step of the DRQN agent in one native call) against independent
references: the network written per element in float64, the agent's own sequence path, a
hand-computed case; and its errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import res_core
from res_core import _core
from res_core.nn import RNNAgent

NAMES = ("fc1_weight", "fc1_bias", "weight_ih", "bias_ih", "weight_hh", "bias_hh", "fc2_weight", "fc2_bias")


def agent_params(agent: RNNAgent) -> list[torch.Tensor]:
    r = agent.rnn
    return [agent.fc1.weight, agent.fc1.bias, r.weight_ih_l0, r.bias_ih_l0, r.weight_hh_l0, r.bias_hh_l0,
            agent.fc2.weight, agent.fc2.bias]


def random_params(inputs: int, hidden: int, actions: int, dtype=torch.float64, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = ((hidden, inputs), (hidden,), (3 * hidden, hidden), (3 * hidden,), (3 * hidden, hidden), (3 * hidden,),
              (actions, hidden), (actions,))
    return [torch.rand(s, generator=g, dtype=dtype) - 0.5 for s in shapes]


def network_loop(x, h, params):
    """fc -> relu -> GRU cell -> fc, per element in float64 Python (Cho et al., PyTorch's gate order)."""
    x, h = x.double().numpy(), h.double().numpy()
    w1, b1, wih, bih, whh, bhh, w2, b2 = (p.detach().double().numpy() for p in params)
    hid = h.shape[1]
    sig = lambda v: 1.0 / (1.0 + math.exp(-v))  # noqa: E731
    q, h_next = np.zeros((x.shape[0], w2.shape[0])), np.zeros_like(h)
    for i in range(x.shape[0]):
        a = [max(sum(w1[j, k] * x[i, k] for k in range(x.shape[1])) + b1[j], 0.0) for j in range(hid)]
        gi = [sum(wih[j, k] * a[k] for k in range(hid)) + bih[j] for j in range(3 * hid)]
        gh = [sum(whh[j, k] * h[i, k] for k in range(hid)) + bhh[j] for j in range(3 * hid)]
        for j in range(hid):
            r = sig(gi[j] + gh[j])
            z = sig(gi[hid + j] + gh[hid + j])
            n = math.tanh(gi[2 * hid + j] + r * gh[2 * hid + j])
            h_next[i, j] = (1 - z) * n + z * h[i, j]
        for k in range(w2.shape[0]):
            q[i, k] = sum(w2[k, j] * h_next[i, j] for j in range(hid)) + b2[k]
    return torch.from_numpy(q), torch.from_numpy(h_next)


@pytest.mark.parametrize("backend", ["rust", "torch"])
@pytest.mark.parametrize("m, inputs, hidden, actions", [(5, 4, 6, 3), (1, 1, 1, 1), (33, 9, 8, 5)])
def test_matches_the_network_written_per_element_in_float64(backend, m, inputs, hidden, actions):
    torch.manual_seed(m)
    x, h = 3 * torch.randn(m, inputs, dtype=torch.float64), torch.randn(m, hidden, dtype=torch.float64)
    params = random_params(inputs, hidden, actions, seed=m)
    q, h_next = res_core.drqn_step(x, h, *params, backend=backend)
    q_ref, h_ref = network_loop(x, h, params)
    assert q.dtype == torch.float64 and q.shape == (m, actions) and h_next.shape == (m, hidden)
    torch.testing.assert_close(q, q_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h_next, h_ref, rtol=1e-12, atol=1e-12)


def test_a_hand_computed_step():
    # I = H = K = 1: a = relu(2·1 - 0.5) = 1.5, gi = [1.5, 0, 3], gh = b_hh = [0.5, 0, 1] (h = 0):
    # r = sigmoid(2), z = sigmoid(0) = 1/2, n = tanh(3 + r), h' = n / 2, q = 3 h' + 1
    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    params = [t([2.0]).reshape(1, 1), t(-0.5), t(1.0, 0.0, 2.0).reshape(3, 1), t(0.0, 0.0, 0.0),
              t(0.0, 0.0, 0.0).reshape(3, 1), t(0.5, 0.0, 1.0), t([3.0]).reshape(1, 1), t(1.0)]
    q, h_next = res_core.drqn_step(t([1.0]).reshape(1, 1), t([0.0]).reshape(1, 1), *params)
    h_expected = 0.5 * math.tanh(3.0 + 1.0 / (1.0 + math.exp(-2.0)))
    assert h_next.item() == pytest.approx(h_expected, abs=1e-15)
    assert q.item() == pytest.approx(3.0 * h_expected + 1.0, abs=1e-14)


def test_acting_equals_the_agents_sequence_path_in_float32():
    # RNNAgent.step without gradient is the native step; with gradient, a sequence of one through
    # gru_sequence: the same function to float32 rounding
    torch.manual_seed(4)
    B, n, obs_dim, K = 8, 3, 16, 5
    agent = RNNAgent(obs_dim, n, K)
    inputs = agent.build_inputs(torch.randn(B, n, obs_dim), torch.randint(-1, K, (B, n)))  # (B, n, in)
    hidden = torch.randn(B, n, 64) * 0.5
    with torch.no_grad():
        q_act, h_act = agent.step(inputs, hidden)
    q_seq, h_seq = agent.step(inputs, hidden)  # gradient enabled: the training path
    assert q_seq.requires_grad and not q_act.requires_grad
    assert q_act.shape == (B, n, K) and h_act.shape == (B, n, 64)
    torch.testing.assert_close(q_act, q_seq.detach(), rtol=0, atol=2e-6)
    torch.testing.assert_close(h_act, h_seq.detach(), rtol=0, atol=2e-6)


def test_no_rows_and_no_gradient():
    params = [p.requires_grad_() for p in random_params(3, 4, 2, dtype=torch.float32)]
    q, h = res_core.drqn_step(torch.zeros(0, 3), torch.zeros(0, 4), *params)
    assert q.shape == (0, 2) and h.shape == (0, 4)
    q, h = res_core.drqn_step(torch.ones(2, 3), torch.zeros(2, 4), *params)  # grad enabled, params need it
    assert q.grad_fn is None and not q.requires_grad and not h.requires_grad


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_bad_input_names_the_argument(backend):
    params = random_params(3, 4, 2, dtype=torch.float32)
    x, h = torch.zeros(5, 3), torch.zeros(5, 4)
    for j, name in enumerate(NAMES):
        bad = list(params)
        bad[j] = bad[j][..., :-1]  # one element short on the last axis
        with pytest.raises(ValueError, match=name):
            res_core.drqn_step(x, h, *bad, backend=backend)
    with pytest.raises(ValueError, match="hidden"):
        res_core.drqn_step(x, torch.zeros(4, 4), *params, backend=backend)
    with pytest.raises(ValueError, match="inputs"):
        res_core.drqn_step(torch.zeros(5, 1, 3), h, *params, backend=backend)
    with pytest.raises(TypeError, match="fc2_bias"):
        res_core.drqn_step(x, h, *params[:7], params[7].double(), backend=backend)
    with pytest.raises(TypeError, match="inputs"):
        res_core.drqn_step(x.long(), h, *params, backend=backend)
    with pytest.raises(TypeError, match="hidden"):
        res_core.drqn_step(x, h.numpy(), *params, backend=backend)


def test_the_native_function_checks_its_arrays():
    params = [p.numpy() for p in random_params(3, 4, 2, dtype=torch.float32)]
    x, h = np.zeros((5, 3), np.float32), np.zeros((5, 4), np.float32)
    q, h_next = _core.drqn_step(x, h, *params)
    assert q.shape == (5, 2) and h_next.shape == (5, 4)
    with pytest.raises(ValueError, match="weight_ih: the array must be C-contiguous"):
        _core.drqn_step(x, h, params[0], params[1], np.asfortranarray(params[2]), *params[3:])
    with pytest.raises(ValueError, match="bias_hh: expected 1 dimensions"):
        _core.drqn_step(x, h, *params[:5], params[5][None], *params[6:])
    with pytest.raises(TypeError, match="weight_hh: expected dtype float32"):
        _core.drqn_step(x, h, *params[:4], params[4].astype(np.float64), *params[5:])
    with pytest.raises(ValueError, match="fc1_weight: expected shape"):
        _core.drqn_step(np.zeros((5, 2), np.float32), h, *params)
    with pytest.raises(ValueError, match="overflow the address space"):  # no rows, but W_hh (3H, H) cannot exist
        _core.drqn_step(np.zeros((0, 3), np.float32), np.zeros((0, 2**60), np.float32), *params)


def test_numpy_arrays_in_numpy_arrays_out():
    # all-numpy arguments go straight to the native module: the same bits as the tensor call, and
    # the float64 per-element network
    torch.manual_seed(7)
    x, h = 3 * torch.randn(6, 4, dtype=torch.float64), torch.randn(6, 5, dtype=torch.float64)
    params = random_params(4, 5, 3, seed=7)
    q, h_next = res_core.drqn_step(x.numpy(), h.numpy(), *(p.numpy() for p in params))
    assert isinstance(q, np.ndarray) and q.shape == (6, 3) and h_next.shape == (6, 5)
    q_t, h_t = res_core.drqn_step(x, h, *params)
    np.testing.assert_array_equal(q, q_t.numpy())
    np.testing.assert_array_equal(h_next, h_t.numpy())
    q_ref, h_ref = network_loop(x, h, params)
    np.testing.assert_allclose(q, q_ref.numpy(), rtol=1e-12, atol=1e-12)


def strided(a: np.ndarray) -> np.ndarray:
    """The values of `a` in a non-contiguous array: every other element of a buffer twice as long."""
    out = np.zeros(a.shape[:-1] + (2 * a.shape[-1],), a.dtype)[..., ::2] if a.ndim else a.copy()
    out[...] = a
    assert a.ndim == 0 or not out.flags.c_contiguous
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_non_contiguous_numpy_arrays_are_copied_as_tensors_are(dtype):
    # a slice, a Fortran-ordered copy, a transposed view: the same bits as the contiguous arrays,
    # on the numpy path as on the tensor path (which copies with np.ascontiguousarray)
    torch.manual_seed(8)
    x, h = (3 * torch.randn(6, 4, dtype=torch.float64)).numpy().astype(dtype), torch.randn(6, 5).numpy().astype(dtype)
    params = [p.numpy().astype(dtype) for p in random_params(4, 5, 3, seed=8)]
    q, h_next = res_core.drqn_step(x, h, *params)
    layouts = [strided(x), np.asfortranarray(h), *(np.asfortranarray(p) for p in params[:4]),
               np.ascontiguousarray(params[4].T).T, *(strided(p) for p in params[5:])]
    assert not any(a.flags.c_contiguous for a in (layouts[0], layouts[1], layouts[2], layouts[6]))
    q_nc, h_nc = res_core.drqn_step(*layouts)
    assert isinstance(q_nc, np.ndarray) and q_nc.dtype == dtype and q_nc.shape == (6, 3) and h_nc.shape == (6, 5)
    assert q_nc.tobytes() == q.tobytes() and h_nc.tobytes() == h_next.tobytes()
    q_t, h_t = res_core.drqn_step(*(torch.from_numpy(a) for a in layouts))
    assert q_t.numpy().tobytes() == q.tobytes() and h_t.numpy().tobytes() == h_next.tobytes()
    # the copies change nothing else: a wrong shape or dtype is still named
    with pytest.raises(ValueError, match="weight_hh: expected shape"):
        res_core.drqn_step(*layouts[:6], np.asfortranarray(params[4][:, :4]), *layouts[7:])
    with pytest.raises(TypeError, match="weight_hh: expected dtype"):
        res_core.drqn_step(*layouts[:6], layouts[6].astype(np.float16), *layouts[7:])


def rollout_inputs(seed: int, steps: int, N: int, n: int, obs_dim: int, K: int):
    r = np.random.default_rng(seed)
    obs = r.standard_normal((steps, N, n, obs_dim)).astype(np.float32)  # (T, N, n, d)
    last = r.integers(-1, K, (steps, N, n))  # (T, N, n), -1 = no action yet
    last[0] = -1
    return obs, last


def test_the_actor_is_build_inputs_and_step_bit_for_bit():
    torch.manual_seed(5)
    N, n, obs_dim, K = 4, 3, 16, 5
    agent = RNNAgent(obs_dim, n, K)
    actor = agent.actor(N)
    obs, last = rollout_inputs(5, 6, N, n, obs_dim, K)
    h, h_ref = actor.initial_hidden(), agent.init_hidden(N)
    assert h.shape == (N, n, 64) and h.dtype == np.float32 and not h.any()
    with torch.no_grad():
        for t in range(len(obs)):
            q, h = actor.step(obs[t], last[t], h)
            q_ref, h_ref = agent.step(agent.build_inputs(torch.from_numpy(obs[t]), torch.from_numpy(last[t])), h_ref)
            assert q.shape == (N, n, K) and isinstance(q, np.ndarray)
            np.testing.assert_array_equal(q, q_ref.numpy())
            np.testing.assert_array_equal(h, h_ref.numpy())


def test_the_actor_in_float64_and_on_the_torch_backend_is_the_network():
    # the actor's own input layout against the per-element float64 network on hand-built inputs
    torch.manual_seed(6)
    N, n, obs_dim, K = 2, 2, 3, 4
    agent = RNNAgent(obs_dim, n, K, rnn_hidden_dim=5).double()
    obs, last = rollout_inputs(6, 3, N, n, obs_dim, K)
    for backend in ("auto", "torch"):
        actor = agent.actor(N, backend=backend)
        h = actor.initial_hidden()
        assert h.dtype == np.float64
        for t in range(len(obs)):
            x = np.zeros((N, n, obs_dim + K + n))  # [observation | one-hot last action | one-hot id]
            for e in range(N):
                for a in range(n):
                    x[e, a, :obs_dim] = obs[t, e, a]
                    if last[t, e, a] >= 0:
                        x[e, a, obs_dim + last[t, e, a]] = 1.0
                    x[e, a, obs_dim + K + a] = 1.0
            q_ref, h_ref = network_loop(torch.from_numpy(x.reshape(N * n, -1)), torch.from_numpy(h.reshape(N * n, -1)),
                                        agent_params_of(agent))
            q, h = actor.step(obs[t], last[t], h)
            np.testing.assert_allclose(q.reshape(N * n, K), q_ref.numpy(), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(h.reshape(N * n, -1), h_ref.numpy(), rtol=1e-12, atol=1e-12)


def agent_params_of(agent: RNNAgent) -> list[torch.Tensor]:
    return [p.detach() for p in agent_params(agent)]


def test_the_actor_sees_in_place_parameter_updates():
    # its parameters are views of the agent's: an optimiser step (in place) is seen by the next step
    torch.manual_seed(8)
    agent = RNNAgent(4, 2, 3)
    actor = agent.actor(1)
    obs, last = np.ones((1, 2, 4), np.float32), np.zeros((1, 2), np.int64)
    q_before, _ = actor.step(obs, last, actor.initial_hidden())
    with torch.no_grad():
        agent.fc2.bias.add_(1.0)
        q_ref, _ = agent.step(agent.build_inputs(torch.from_numpy(obs), torch.from_numpy(last)), agent.init_hidden(1))
    q_after, _ = actor.step(obs, last, actor.initial_hidden())
    np.testing.assert_array_equal(q_after, q_ref.numpy())
    np.testing.assert_allclose(q_after - q_before, 1.0, rtol=0, atol=1e-6)


def test_the_actor_rejects_bad_input():
    agent = RNNAgent(4, 2, 3)
    actor = agent.actor(2)
    obs, last, h = np.zeros((2, 2, 4), np.float32), np.zeros((2, 2), np.int64), actor.initial_hidden()
    with pytest.raises(ValueError, match="expected obs"):
        actor.step(obs[:1], last, h)
    with pytest.raises(ValueError, match="expected obs"):
        actor.step(obs, last, h[..., :-1])
    with pytest.raises(ValueError, match=r"last_actions must be in \[-1, 3\)"):
        actor.step(obs, last + 3, h)
    with pytest.raises(ValueError, match=r"last_actions must be in \[-1, 3\)"):
        actor.step(obs, last - 2, h)
    with pytest.raises(ValueError, match="n_teams"):
        agent.actor(-1)
