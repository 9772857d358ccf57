"""res_core.compat.pymarl_qmix_weights against a PyMARL-style QMixer written here, and the
two-line replacement of the RES authors' target loop against that loop."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import res_core
from _pymarl_family import PyMARLQMixer
from res_core.compat import pymarl_qmix_weights


def authors_loop_target(agent_qs, target_agent_qs, mixer, target_mixer, states, beta):
    """The RES authors' structure: for each agent and action a full mixer call (hypernetworks
    included) on the joint action (k for that agent, greedy for the others), then the
    softmax(beta·Q_tot) weighted mean of the target mixer's Q_tot; no dedup, float64 loops."""
    b, t, n, k = agent_qs.shape
    greedy = agent_qs.argmax(-1, keepdim=True)  # (B, T, n, 1)
    logits, values = [], []
    for a in range(n):
        for action in range(k):
            joint = greedy.clone()
            joint[:, :, a] = action
            q = agent_qs.gather(-1, joint).squeeze(-1)  # (B, T, n)
            tq = target_agent_qs.gather(-1, joint).squeeze(-1)
            logits.append(mixer(q, states).squeeze(-1))  # (B, T)
            values.append(target_mixer(tq, states).squeeze(-1))
    logits, values = torch.stack(logits, -1), torch.stack(values, -1)  # (B, T, n·K)
    weights = torch.softmax(beta * logits, dim=-1)
    return (weights * values).sum(-1)


@pytest.mark.parametrize("hypernet_layers", [1, 2])
def test_weights_reproduce_the_mixer(hypernet_layers):
    torch.manual_seed(hypernet_layers)
    mixer = PyMARLQMixer(3, 7, 8, hypernet_layers).double()
    states = torch.randn(4, 6, 7, dtype=torch.float64)
    q = torch.randn(4, 6, 3, dtype=torch.float64)
    mix = pymarl_qmix_weights(mixer, states)
    assert mix.w1.shape == (4, 6, 3, 8) and mix.b1.shape == (4, 6, 8) and mix.w2.shape == (4, 6, 8) and mix.b2.shape == (4, 6)
    ours = (F.elu(torch.einsum("btn,btne->bte", q, mix.w1) + mix.b1) * mix.w2).sum(-1) + mix.b2
    torch.testing.assert_close(ours, mixer(q, states).squeeze(-1), rtol=1e-12, atol=1e-12)
    assert not mix.w1.requires_grad


@pytest.mark.parametrize("backend", ["rust", "torch"])
@pytest.mark.parametrize("hypernet_layers", [1, 2])
def test_two_lines_replace_the_authors_loop(backend, hypernet_layers):
    torch.manual_seed(10 + hypernet_layers)
    n, k, state_dim = 3, 5, 9
    mixer = PyMARLQMixer(n, state_dim, 32, hypernet_layers, 64).double()
    target_mixer = PyMARLQMixer(n, state_dim, 32, hypernet_layers, 64).double()
    states = torch.randn(4, 5, state_dim, dtype=torch.float64)
    agent_qs = torch.randn(4, 5, n, k, dtype=torch.float64)
    target_agent_qs = torch.randn(4, 5, n, k, dtype=torch.float64)
    expected = authors_loop_target(agent_qs, target_agent_qs, mixer, target_mixer, states, beta=0.05)
    mix = pymarl_qmix_weights(mixer, states)
    target_mix = pymarl_qmix_weights(target_mixer, states)
    values, greedy = res_core.qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, 0.05, backend=backend)
    torch.testing.assert_close(values, expected, rtol=1e-10, atol=1e-10)
    assert torch.equal(greedy, agent_qs.argmax(-1))


def test_float32_mixer_gives_float32_weights():
    mixer = PyMARLQMixer(2, 4, 5, 1)
    mix = pymarl_qmix_weights(mixer, torch.randn(3, 4))
    assert all(t.dtype == torch.float32 for t in mix)
    assert (mix.w1 >= 0).all() and (mix.w2 >= 0).all()


def test_rejects_a_module_that_is_not_a_qmixer():
    with pytest.raises(TypeError, match="mixer: expected a PyMARL-style QMixer"):
        pymarl_qmix_weights(nn.Linear(3, 3), torch.randn(2, 3))
