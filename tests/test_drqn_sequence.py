"""res_core.drqn_sequence (the DRQN agent over whole sequences, forward and backward in one native
call each) against independent references: the network written per element in float64, finite
differences (gradcheck), torch's own layers and nn.GRU; the thread count; and its errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import res_core
from res_core import _core
from res_core import reference as ref
from res_core.nn import RNNAgent
from test_drqn_step import NAMES, network_loop, random_params


def sequence_loop(x, h0, params):
    """The network step by step, each step the per-element float64 loop: (N, T, I), (N, H) ->
    q (N, T, K), h_T (N, H)."""
    h, qs = h0, []
    for t in range(x.shape[1]):
        q, h = network_loop(x[:, t], h, params)
        qs.append(q)
    return torch.stack(qs, dim=1), h


@pytest.mark.parametrize("backend", ["rust", "torch"])
@pytest.mark.parametrize("n, steps, inputs, hidden, actions", [(3, 4, 5, 6, 3), (1, 1, 1, 1, 1), (35, 2, 4, 3, 2)])
def test_matches_the_network_written_per_element_in_float64(backend, n, steps, inputs, hidden, actions):
    torch.manual_seed(n)
    x, h0 = 2 * torch.randn(n, steps, inputs, dtype=torch.float64), torch.randn(n, hidden, dtype=torch.float64)
    params = random_params(inputs, hidden, actions, seed=n)
    q, h = res_core.drqn_sequence(x, h0, *params, backend=backend)
    q_ref, h_ref = sequence_loop(x, h0, params)
    assert q.shape == (n, steps, actions) and h.shape == (n, hidden) and q.dtype == torch.float64
    torch.testing.assert_close(q, q_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h, h_ref, rtol=1e-12, atol=1e-12)


def leaves(n, steps, inputs, hidden, actions, seed, dtype=torch.float64):
    torch.manual_seed(seed)
    x = (2 * torch.randn(n, steps, inputs, dtype=dtype)).requires_grad_()
    h0 = torch.randn(n, hidden, dtype=dtype).requires_grad_()
    return [x, h0] + [p.to(dtype).requires_grad_() for p in random_params(inputs, hidden, actions, seed=seed)]


def test_gradcheck_of_all_ten_arguments():
    # 35 rows: two blocks of the kernel, whose weight gradients are summed block by block
    args = leaves(35, 3, 4, 3, 2, seed=1)
    assert torch.autograd.gradcheck(lambda *a: res_core.drqn_sequence(*a), args)


@pytest.mark.filterwarnings("ignore:Using backward\\(\\) with create_graph=True")  # torch's leak notice
def test_a_second_derivative_raises_first_order_only():
    # as gru_sequence: create_graph=True through the native backward is an error naming the function
    args = leaves(5, 3, 4, 3, 2, seed=4)
    first_order = r"drqn_sequence is first-order only: .*\(create_graph=True"
    q, h = res_core.drqn_sequence(*args)
    with pytest.raises(RuntimeError, match=first_order):
        grads = torch.autograd.grad(q.square().sum() + h.sum(), args, create_graph=True)
        torch.autograd.grad(sum(g.sum() for g in grads), args, allow_unused=True)
    with pytest.raises(RuntimeError, match=first_order):
        res_core.drqn_sequence(*args)[0].sum().backward(create_graph=True)
    # first derivatives unchanged; the torch backend differentiates twice
    _, _, grads = losses_and_grads(res_core.drqn_sequence, args)
    _, _, grads_ref = losses_and_grads(ref.drqn_sequence, args)
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    q_t, h_t = res_core.drqn_sequence(*args, backend="torch")
    g_x = torch.autograd.grad(q_t.square().sum() + h_t.sum(), args[0], create_graph=True)[0]
    assert torch.autograd.grad(g_x.sum(), args[0])[0].abs().sum() > 0


def losses_and_grads(fn, args, seed=2):
    """L = sum(c_q ⊙ q) + sum(c_h ⊙ h_T) and its gradients with respect to every argument."""
    q, h = fn(*args)
    g = torch.Generator().manual_seed(seed)
    loss = (q * torch.randn(q.shape, generator=g, dtype=q.dtype)).sum() + (h * torch.randn(h.shape, generator=g, dtype=h.dtype)).sum()
    return q.detach(), h.detach(), torch.autograd.grad(loss, args)


def test_gradients_equal_autograd_through_the_torch_layers_in_float64():
    args = leaves(40, 5, 7, 6, 4, seed=3)
    q, h, grads = losses_and_grads(res_core.drqn_sequence, args)
    q_ref, h_ref, grads_ref = losses_and_grads(ref.drqn_sequence, args)
    torch.testing.assert_close(q, q_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h, h_ref, rtol=1e-12, atol=1e-12)
    for name, a, b in zip(("inputs", "h0") + NAMES, grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)


def test_float32_matches_the_agents_torch_layers_and_nn_gru():
    # the agent's CPU path (this operator) against its own layers with nn.GRU, forward and backward
    torch.manual_seed(4)
    agent = RNNAgent(obs_dim=16, n_agents=3, n_actions=5)
    B, T = 8, 26
    inputs = torch.randn(B, T, 3, agent.input_dim)
    dq = torch.randn(B, T, 3, 5)
    qs, _ = agent(inputs, agent.init_hidden(B))
    grads = torch.autograd.grad((qs * dq).sum(), list(agent.parameters()))
    x = torch.relu(agent.fc1(inputs)).transpose(0, 1).reshape(T, B * 3, 64)  # (T, B*n, H)
    out, _ = agent.rnn(x, torch.zeros(1, B * 3, 64))
    expected = agent.fc2(out).reshape(T, B, 3, 5).transpose(0, 1)  # (B, T, n, K)
    grads_ref = torch.autograd.grad((expected * dq).sum(), list(agent.parameters()))
    torch.testing.assert_close(qs, expected, rtol=0, atol=2e-6)
    for (name, _), a, b in zip(agent.named_parameters(), grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()), msg=name)


def test_without_a_graph_the_same_bits_and_no_history():
    args = leaves(33, 4, 5, 8, 3, seed=5, dtype=torch.float32)
    q_graph, h_graph = res_core.drqn_sequence(*args)
    assert q_graph.requires_grad
    with torch.no_grad():
        q, h = res_core.drqn_sequence(*args)
    assert not q.requires_grad and q.grad_fn is None
    assert torch.equal(q, q_graph.detach()) and torch.equal(h, h_graph.detach())


def test_one_output_unused_and_input_gradient_only_when_needed():
    args = leaves(6, 3, 4, 5, 2, seed=6)
    q, h = res_core.drqn_sequence(*args)
    grads_q = torch.autograd.grad(q.sum(), args, retain_graph=True)  # h_T unused: its gradient is 0
    q_ref, _ = ref.drqn_sequence(*args)
    for a, b in zip(grads_q, torch.autograd.grad(q_ref.sum(), args)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    grads_h = torch.autograd.grad(h.sum(), args)  # q unused: fc2 gets zero gradients
    _, h_ref = ref.drqn_sequence(*args)
    for a, b in zip(grads_h, torch.autograd.grad(h_ref.sum(), args, allow_unused=True, materialize_grads=True)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    x = args[0].detach()  # inputs without gradient: the kernel skips dx, the rest is unchanged
    grads = torch.autograd.grad(res_core.drqn_sequence(x, *args[1:])[0].sum(), args[1:])
    for a, b in zip(grads, grads_q[1:]):
        assert torch.equal(a, b)


def test_no_steps_and_no_rows():
    args = leaves(3, 0, 4, 5, 2, seed=7)
    q, h = res_core.drqn_sequence(*args)
    assert q.shape == (3, 0, 2) and torch.equal(h, args[1].detach())
    grads = torch.autograd.grad(h.sum(), args[1:])  # dL/dh0 = 1, no parameter gradient
    assert torch.equal(grads[0], torch.ones(3, 5, dtype=torch.float64))
    assert all(not g.any() for g in grads[1:])
    q, h = res_core.drqn_sequence(*leaves(0, 4, 4, 5, 2, seed=7))
    assert q.shape == (0, 4, 2) and h.shape == (0, 5)


def test_results_do_not_depend_on_the_thread_count():
    args = leaves(130, 4, 6, 8, 3, seed=8, dtype=torch.float32)  # five blocks
    before = res_core.get_num_threads()
    try:
        res_core.set_num_threads(1)
        one = losses_and_grads(res_core.drqn_sequence, args)
        res_core.set_num_threads(2)
        two = losses_and_grads(res_core.drqn_sequence, args)
    finally:
        res_core.set_num_threads(before)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])
    assert all(torch.equal(a, b) for a, b in zip(one[2], two[2]))


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_bad_input_names_the_argument(backend):
    params = random_params(3, 4, 2, dtype=torch.float32)
    x, h0 = torch.zeros(5, 2, 3), torch.zeros(5, 4)
    for j, name in enumerate(NAMES):
        bad = list(params)
        bad[j] = bad[j][..., :-1]  # one element short on the last axis
        with pytest.raises(ValueError, match=name):
            res_core.drqn_sequence(x, h0, *bad, backend=backend)
    with pytest.raises(ValueError, match="h0"):
        res_core.drqn_sequence(x, torch.zeros(4, 4), *params, backend=backend)
    with pytest.raises(ValueError, match=r"inputs: expected shape \(N, T, I\)"):
        res_core.drqn_sequence(torch.zeros(5, 3), h0, *params, backend=backend)
    with pytest.raises(TypeError, match="fc2_bias"):
        res_core.drqn_sequence(x, h0, *params[:7], params[7].double(), backend=backend)
    with pytest.raises(TypeError, match="inputs"):
        res_core.drqn_sequence(x.long(), h0, *params, backend=backend)
    with pytest.raises(TypeError, match="h0"):
        res_core.drqn_sequence(x, h0.numpy(), *params, backend=backend)


def test_the_native_functions_check_their_arrays():
    params = [p.numpy() for p in random_params(3, 4, 2, dtype=torch.float32)]
    x, h0 = np.zeros((5, 2, 3), np.float32), np.zeros((5, 4), np.float32)
    q, out, act, gates = _core.drqn_sequence_forward(x, h0, *params, save=True)
    assert q.shape == (5, 2, 2) and out.shape == (5, 2, 4) and act.shape == (5, 2, 4) and gates.shape == (5, 2, 16)
    assert _core.drqn_sequence_forward(x, h0, *params, save=False)[2:] == (None, None)
    with pytest.raises(ValueError, match="inputs: the array must be C-contiguous"):
        _core.drqn_sequence_forward(np.asfortranarray(x), h0, *params, save=False)
    with pytest.raises(ValueError, match="inputs: expected 3 dimensions"):
        _core.drqn_sequence_forward(x[0], h0, *params, save=False)
    with pytest.raises(TypeError, match="weight_hh: expected dtype float32"):
        _core.drqn_sequence_forward(x, h0, *params[:4], params[4].astype(np.float64), *params[5:], save=False)
    with pytest.raises(ValueError, match="h0: expected shape"):
        _core.drqn_sequence_forward(x, h0[:4], *params, save=False)
    with pytest.raises(ValueError, match="overflow the address space"):  # no rows, but W_hh (3H, H) cannot exist
        _core.drqn_sequence_forward(np.zeros((0, 2, 3), np.float32), np.zeros((0, 2**60), np.float32), *params, save=False)
    saved = dict(activations=act, out=out, gates=gates)
    dq = np.zeros((5, 2, 2), np.float32)
    dx, dh0, grads = _core.drqn_sequence_backward(dq, h0, x, h0, *params, **saved, input_grad=True)
    assert dx.shape == (5, 2, 3) and dh0.shape == (5, 4) and [g.shape for g in grads] == [p.shape for p in params]
    with pytest.raises(ValueError, match="gates: expected shape"):
        _core.drqn_sequence_backward(dq, h0, x, h0, *params, **{**saved, "gates": saved["gates"][:, :, :15].copy()},
                                     input_grad=False)
    with pytest.raises(ValueError, match="dq: expected shape"):
        _core.drqn_sequence_backward(dq[:, :, :1].copy(), h0, x, h0, *params, **saved, input_grad=False)
    with pytest.raises(ValueError, match="dh_last: expected shape"):
        _core.drqn_sequence_backward(dq, h0[:4], x, h0, *params, **saved, input_grad=False)
    with pytest.raises(TypeError, match="activations: expected dtype float32"):
        _core.drqn_sequence_backward(dq, h0, x, h0, *params, **{**saved, "activations": saved["activations"].astype(np.float64)},
                                     input_grad=False)
    with pytest.raises(TypeError, match=r"expected the 8 DRQN parameters \(fc1_weight, .*\), got 7 arrays"):
        _core.drqn_sequence_backward(dq, h0, x, h0, *params[:7], **saved, input_grad=False)
    with pytest.raises(TypeError, match="got 9 arrays"):
        _core.drqn_sequence_forward(x, h0, *params, params[0], save=False)
