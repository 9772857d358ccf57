"""res_core.gru_sequence (the DRQN recurrence and its BPTT in Rust) against independent references:
a float64 transcription of the equations, torch.nn.GRU, autograd's gradcheck, a hand-computed step."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import res_core
from res_core import _core
from res_core import reference as ref
from res_core.nn import RNNAgent


def gru_params(inputs: int, hidden: int, dtype=torch.float64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    shapes = ((3 * hidden, inputs), (3 * hidden, hidden), (3 * hidden,), (3 * hidden,))
    return [(torch.rand(s, generator=g, dtype=dtype) - 0.5).requires_grad_() for s in shapes]


def loss_and_grads(fn, x, h0, params):
    """L = sum(sin(out)) + sum(h_T²) and its gradients with respect to x, h0 and the 4 parameters."""
    leaves = [x, h0, *params]
    for t in leaves:
        t.grad = None
    out, h_last = fn(x, h0, *params)
    (out.sin().sum() + (h_last ** 2).sum()).backward()
    return out.detach(), h_last.detach(), [t.grad.clone() for t in leaves]


def equations_loop(x, h0, w_ih, w_hh, b_ih, b_hh):
    """The GRU written per element in float64 numpy, as in Cho et al. with PyTorch's gate order."""
    x, h0, w_ih, w_hh, b_ih, b_hh = (t.detach().double().numpy() for t in (x, h0, w_ih, w_hh, b_ih, b_hh))
    n, steps, _ = x.shape
    hid = h0.shape[1]
    out = np.zeros((n, steps, hid))
    sig = lambda v: 1.0 / (1.0 + math.exp(-v))  # noqa: E731
    for i in range(n):
        h = h0[i].copy()
        for t in range(steps):
            gi = w_ih @ x[i, t] + b_ih
            gh = w_hh @ h + b_hh
            new = np.empty(hid)
            for j in range(hid):
                r = sig(gi[j] + gh[j])
                z = sig(gi[hid + j] + gh[hid + j])
                cand = math.tanh(gi[2 * hid + j] + r * gh[2 * hid + j])
                new[j] = (1 - z) * cand + z * h[j]
            h = new
            out[i, t] = h
    return out


@pytest.mark.parametrize("n, steps, inputs, hidden", [(3, 5, 4, 6), (70, 4, 3, 5), (1, 1, 1, 1)])
def test_forward_matches_the_equations_in_float64(n, steps, inputs, hidden):
    torch.manual_seed(n)
    x, h0 = torch.randn(n, steps, inputs, dtype=torch.float64), torch.randn(n, hidden, dtype=torch.float64)
    params = gru_params(inputs, hidden)
    out, h_last = res_core.gru_sequence(x, h0, *params)
    expected = equations_loop(x, h0, *params)
    np.testing.assert_allclose(out.detach().numpy(), expected, rtol=0, atol=1e-13)
    np.testing.assert_allclose(h_last.detach().numpy(), expected[:, -1], rtol=0, atol=1e-13)


def test_a_hand_computed_step():
    # I = H = 1, W = 0, biases = 0 except through the inputs: gi = (0, ln 3, ln 3 / 2) for x = 1,
    # so r = 1/2, z = sigmoid(ln 3) = 3/4, n = tanh(ln 3 / 2) = 1/2; h0 = 1: h1 = 1/4·1/2 + 3/4·1 = 7/8.
    w_ih = torch.tensor([[0.0], [math.log(3)], [math.log(3) / 2]], dtype=torch.float64)
    zeros = torch.zeros(3, dtype=torch.float64)
    out, h = res_core.gru_sequence(torch.ones(1, 1, 1, dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64),
                                   w_ih, torch.zeros(3, 1, dtype=torch.float64), zeros, zeros)
    assert out.item() == pytest.approx(0.875, abs=1e-15)
    assert h.item() == pytest.approx(0.875, abs=1e-15)


def test_gradients_match_autograd_through_the_reference_in_float64():
    torch.manual_seed(1)
    x = torch.randn(40, 7, 5, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(40, 6, dtype=torch.float64, requires_grad=True)
    params = gru_params(5, 6, seed=1)
    out_r, h_r, g_r = loss_and_grads(res_core.gru_sequence, x, h0, params)
    out_t, h_t, g_t = loss_and_grads(ref.gru_sequence, x, h0, params)
    torch.testing.assert_close(out_r, out_t, rtol=0, atol=1e-13)
    torch.testing.assert_close(h_r, h_t, rtol=0, atol=1e-13)
    for name, a, b in zip(("inputs", "h0", "weight_ih", "weight_hh", "bias_ih", "bias_hh"), g_r, g_t):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11, msg=name)


def test_gradcheck():
    torch.manual_seed(2)
    x = torch.randn(4, 3, 2, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    params = gru_params(2, 3, seed=2)
    assert torch.autograd.gradcheck(lambda *a: res_core.gru_sequence(*a), (x, h0, *params), eps=1e-6, atol=1e-8)


@pytest.mark.filterwarnings("ignore:Using backward\\(\\) with create_graph=True")  # torch's leak notice
def test_a_second_derivative_raises_first_order_only():
    # the native backward builds no graph: differentiating its gradients again would silently
    # leave out the recurrence, so asking for it (create_graph=True) is an error naming the function
    torch.manual_seed(3)
    x = torch.randn(4, 3, 2, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    params = gru_params(2, 3, seed=3)
    leaves = (x, h0, *params)
    first_order = r"gru_sequence is first-order only: .*\(create_graph=True"
    out, h_last = res_core.gru_sequence(*leaves)
    with pytest.raises(RuntimeError, match=first_order):
        grads = torch.autograd.grad(out.sin().sum() + (h_last ** 2).sum(), leaves, create_graph=True)
        torch.autograd.grad(sum(g.sum() for g in grads), leaves, allow_unused=True)
    with pytest.raises(RuntimeError, match=first_order):
        res_core.gru_sequence(*leaves)[1].square().sum().backward(create_graph=True)
    # first derivatives are unchanged, and the torch backend (the message's way out) has the second
    out, h_last = res_core.gru_sequence(*leaves)
    grads = torch.autograd.grad(out.sin().sum() + (h_last ** 2).sum(), leaves)
    out_t, h_t = res_core.gru_sequence(*leaves, backend="torch")
    grads_t = torch.autograd.grad(out_t.sin().sum() + (h_t ** 2).sum(), leaves, create_graph=True)
    for a, b in zip(grads, grads_t):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)
    assert torch.autograd.grad(grads_t[0].sum(), x)[0].abs().sum() > 0


def test_float32_matches_torch_nn_gru():
    """The DRQN's shapes (B·n = 96 rows, T = 26, H = 64) against nn.GRU(batch_first=True)."""
    torch.manual_seed(3)
    gru = torch.nn.GRU(64, 64, batch_first=True)
    x = torch.randn(96, 26, 64, requires_grad=True)
    h0 = torch.randn(96, 64, requires_grad=True)
    params = [gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0]
    out_r, h_r, g_r = loss_and_grads(res_core.gru_sequence, x, h0, params)
    out_t, h_t, g_t = loss_and_grads(lambda x, h0, *p: (lambda o, h: (o, h[0]))(*gru(x, h0.unsqueeze(0))), x, h0, params)
    torch.testing.assert_close(out_r, out_t, rtol=0, atol=2e-6)
    torch.testing.assert_close(h_r, h_t, rtol=0, atol=2e-6)
    for name, a, b in zip(("inputs", "h0", "weight_ih", "weight_hh", "bias_ih", "bias_hh"), g_r, g_t):
        scale = b.abs().max().item()
        assert (a - b).abs().max().item() <= 1e-5 * (1 + scale), name


@pytest.mark.parametrize("use", ["out", "h_last"])
def test_one_output_unused(use):
    """Autograd passes None for an output the loss does not use."""
    torch.manual_seed(4)
    x = torch.randn(5, 4, 3, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(5, 2, dtype=torch.float64)
    params = gru_params(3, 2, seed=4)
    grads = []
    for fn in (res_core.gru_sequence, ref.gru_sequence):
        out, h_last = fn(x, h0, *params)
        (out.sum() if use == "out" else h_last.sum()).backward()
        grads.append([t.grad.clone() for t in (x, *params)])
        for t in (x, *params):
            t.grad = None
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12)


def test_no_steps():
    h0 = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    params = gru_params(2, 4)
    out, h_last = res_core.gru_sequence(torch.zeros(3, 0, 2, dtype=torch.float64), h0, *params)
    assert out.shape == (3, 0, 4)
    torch.testing.assert_close(h_last, h0.detach(), rtol=0, atol=0)
    (3 * h_last).sum().backward()
    torch.testing.assert_close(h0.grad, torch.full_like(h0, 3.0), rtol=0, atol=0)
    assert all(p.grad is None or torch.all(p.grad == 0) for p in params)


def test_no_graph_without_grad_and_backends_agree():
    torch.manual_seed(5)
    x, h0 = torch.randn(10, 6, 3), torch.randn(10, 4)
    params = [p.detach().float() for p in gru_params(3, 4)]
    out, h_last = res_core.gru_sequence(x, h0, *params)
    assert not out.requires_grad and out.dtype == torch.float32
    out_t, h_t = res_core.gru_sequence(x, h0, *params, backend="torch")
    torch.testing.assert_close(out, out_t, rtol=0, atol=1e-6)
    torch.testing.assert_close(h_last, h_t, rtol=0, atol=1e-6)


def test_inference_without_a_graph_equals_the_graph_path_bit_for_bit():
    # under no_grad (or with no input needing a gradient) gru_sequence calls the kernel directly,
    # without autograd.Function: the same numbers, and no graph
    torch.manual_seed(9)
    x, h0 = torch.randn(24, 3, 5), torch.randn(24, 7)
    params = gru_params(5, 7, dtype=torch.float32)  # requires_grad
    out_graph, h_graph = res_core.gru_sequence(x, h0, *params)
    assert out_graph.grad_fn is not None
    with torch.no_grad():
        out_ng, h_ng = res_core.gru_sequence(x, h0, *params)
    out_leaf, h_leaf = res_core.gru_sequence(x, h0, *[p.detach() for p in params])
    for out, h in ((out_ng, h_ng), (out_leaf, h_leaf)):
        assert out.grad_fn is None and not out.requires_grad and not h.requires_grad
        assert torch.equal(out, out_graph.detach()) and torch.equal(h, h_graph.detach())
    h_ng.add_(1.0)  # h_T has its own storage: writing it leaves out untouched
    assert torch.equal(out_ng[:, -1], out_graph.detach()[:, -1])


def test_results_do_not_depend_on_the_thread_count():
    torch.manual_seed(6)
    x = torch.randn(200, 5, 8, requires_grad=True)
    h0 = torch.randn(200, 16, requires_grad=True)
    params = gru_params(8, 16, dtype=torch.float32)
    before = res_core.get_num_threads()
    try:
        res_core.set_num_threads(1)
        one = loss_and_grads(res_core.gru_sequence, x, h0, params)
        res_core.set_num_threads(2)
        two = loss_and_grads(res_core.gru_sequence, x, h0, params)
    finally:
        res_core.set_num_threads(before)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])
    assert all(torch.equal(a, b) for a, b in zip(one[2], two[2]))


def test_the_agent_computes_what_nn_gru_computes():
    """RNNAgent's CPU path (the Rust recurrence) against its own nn.GRU used directly, and its
    one-step rollout path against the whole-sequence one."""
    torch.manual_seed(7)
    agent = RNNAgent(obs_dim=7, n_agents=3, n_actions=5, rnn_hidden_dim=16)
    B, T = 4, 9
    inputs = torch.randn(B, T, 3, agent.input_dim)
    h0 = torch.randn(B, 3, 16)
    qs, h = agent(inputs, h0)
    x = torch.relu(agent.fc1(inputs)).transpose(0, 1).reshape(T, B * 3, 16)  # (T, B*n, H)
    out, h_t = agent.rnn(x, h0.reshape(1, B * 3, 16))
    expected = agent.fc2(out).reshape(T, B, 3, 5).transpose(0, 1)  # (B, T, n, K)
    torch.testing.assert_close(qs, expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(h, h_t.reshape(B, 3, 16), rtol=0, atol=1e-6)


def raises(name, fn, *args, exc=ValueError):
    with pytest.raises(exc) as info:
        fn(*args)
    assert str(info.value).startswith(name), str(info.value)


@pytest.mark.parametrize("backend", ["rust", "torch"])
def test_bad_input(backend):
    x, h0 = torch.zeros(2, 3, 4), torch.zeros(2, 5)
    params = [p.detach().float() for p in gru_params(4, 5)]

    def call(*args):
        return res_core.gru_sequence(*args, backend=backend)

    raises("inputs", call, torch.zeros(2, 4), h0, *params)
    raises("h0", call, x, torch.zeros(3, 5), *params)
    raises("h0", call, x, torch.zeros(2, 0), *params)
    raises("weight_ih", call, x, h0, torch.zeros(15, 3), *params[1:])
    raises("weight_hh", call, x, h0, params[0], torch.zeros(15, 4), *params[2:])
    raises("bias_hh", call, x, h0, *params[:3], torch.zeros(14))
    raises("h0", call, x, h0.double(), *params, exc=TypeError)
    raises("inputs", call, x.half(), h0, *params, exc=TypeError)
    raises("bias_ih", call, x, h0, *params[:2], [0.0] * 15, params[3], exc=TypeError)


def test_the_native_functions_check_their_arrays():
    gi, h0 = np.zeros((2, 3, 15), np.float32), np.zeros((2, 5), np.float32)
    w, b = np.zeros((15, 5), np.float32), np.zeros(15, np.float32)
    out, saved = _core.gru_forward(gi, h0, w, b, True)
    assert out.shape == (2, 3, 5) and saved.shape == (2, 3, 4 * 5)
    dout = np.ones((2, 3, 5), np.float32)
    dgi, dgh, dh0 = _core.gru_backward(dout, h0, h0, out, saved, w)
    assert dgi.shape == (2, 3, 15) and dgh.shape == (2 * 3, 15) and dh0.shape == (2, 5)
    with pytest.raises(ValueError, match="gi: the array must be C-contiguous"):
        _core.gru_forward(np.asfortranarray(gi), h0, w, b, False)
    with pytest.raises(ValueError, match="weight_hh: expected shape"):
        _core.gru_forward(gi, h0, np.zeros((15, 4), np.float32), b, False)
    with pytest.raises(ValueError, match="gi: expected shape"):
        _core.gru_forward(np.zeros((2, 3, 14), np.float32), h0, w, b, False)
    with pytest.raises(TypeError, match="h0: expected dtype float32"):
        _core.gru_forward(gi, h0.astype(np.float64), w, b, False)
    with pytest.raises(ValueError, match="saved: expected shape"):
        _core.gru_backward(np.zeros((2, 3, 5), np.float32), h0, h0, np.zeros((2, 3, 5), np.float32),
                           np.zeros((2, 3, 19), np.float32), w)
    with pytest.raises(ValueError, match="overflows the address space"):  # no rows, but W_hh (3H, H) cannot exist
        _core.gru_forward(np.zeros((0, 1, 3), np.float32), np.zeros((0, 2**60), np.float32), w, b, False)
    with pytest.raises(ValueError, match="h0: the hidden size must be at least 1"):
        _core.gru_forward(np.zeros((2, 3, 0), np.float32), np.zeros((2, 0), np.float32), np.zeros((0, 0), np.float32),
                          np.zeros(0, np.float32), False)
