"""FlatRMSprop against torch's clip_grad_norm_ + RMSprop (foreach), which it replaces in the
learner: the same parameters bit for bit, step after step, and checkpoints that load both ways."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from res_core.app.collect import collect
from res_core.app.controller import Controller
from res_core.app.envs.paper.team_env import PaperTeamEnv
from res_core.app import Learner, TrainConfig, resolve
from res_core.app.flat_rmsprop import FlatRMSprop

LR, ALPHA, EPS, CLIP = 5e-4, 0.99, 1e-5, 10.0


def odd_params(seed: int) -> list[torch.Tensor]:
    """Tensors of awkward sizes (vector tails of every length), as leaves that require grad."""
    g = torch.Generator().manual_seed(seed)
    shapes = [(7,), (3, 5), (64, 24), (1,), (13, 11), (192,), (5, 64)]
    return [torch.randn(s, generator=g).requires_grad_() for s in shapes]


def test_steps_are_bit_identical_to_torch_rmsprop_with_clipping():
    ref, flat = odd_params(0), odd_params(0)
    opt_ref = torch.optim.RMSprop(ref, lr=LR, alpha=ALPHA, eps=EPS, foreach=True)
    opt = FlatRMSprop(flat, LR, ALPHA, EPS)
    g = torch.Generator().manual_seed(1)
    clipped = 0
    for step in range(40):
        scale = 10.0 if step % 3 == 0 else 0.01  # every third step is clipped
        grads = [torch.randn(p.shape, generator=g) * scale for p in ref]
        opt_ref.zero_grad(set_to_none=True)
        for p, gr in zip(ref, grads):
            p.grad = gr.clone()
        norm_ref = torch.nn.utils.clip_grad_norm_(ref, CLIP, foreach=True)
        opt_ref.step()
        opt.zero_grad()
        for p, gr in zip(flat, grads):
            p.grad.add_(gr)  # as backward accumulates
        norm = opt.clip_grad_norm_(CLIP)
        opt.step()
        clipped += bool(norm_ref > CLIP)
        assert norm.item() == norm_ref.item()
        for i, (a, b) in enumerate(zip(ref, flat)):
            assert torch.equal(a, b), f"step {step}, param {i}"
    assert clipped >= 10
    sd_ref, sd = opt_ref.state_dict(), opt.state_dict()
    assert sd["param_groups"][0] == sd_ref["param_groups"][0]
    for i in range(len(ref)):
        assert torch.equal(sd["state"][i]["square_avg"], sd_ref["state"][i]["square_avg"])
        assert torch.equal(sd["state"][i]["step"], sd_ref["state"][i]["step"])


def test_hand_computed_step():
    """One parameter [3, −4] with gradient [3, −4]: norm 5, clipped to 1 by the coefficient
    1/(5 + 1e-6); then v = (1 − 0.99)·g² and p − 0.1·g/(sqrt(v) + eps) = p − sign(g)·|g|/(|g| + 1e-7),
    so each entry moves by almost exactly 1 against its gradient."""
    p = torch.tensor([3.0, -4.0], dtype=torch.float64, requires_grad=True)
    opt = FlatRMSprop([p], lr=0.1, alpha=0.99, eps=1e-8)
    opt.zero_grad()
    p.grad.copy_(torch.tensor([3.0, -4.0], dtype=torch.float64))
    assert opt.clip_grad_norm_(1.0).item() == pytest.approx(5.0)
    opt.step()
    g = np.array([3.0, -4.0]) * (1.0 / (5.0 + 1e-6))  # the clipped gradient
    v = 0.01 * g * g
    want = np.array([3.0, -4.0]) - 0.1 * g / (np.sqrt(v) + 1e-8)
    np.testing.assert_allclose(p.detach().numpy(), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(want, [2.0, -3.0], atol=1e-6)


def test_state_dict_loads_both_ways():
    """A torch RMSprop checkpoint continues in FlatRMSprop (and back) with the same parameters."""
    ref, flat = odd_params(2), odd_params(2)
    opt_ref = torch.optim.RMSprop(ref, lr=LR, alpha=ALPHA, eps=EPS, foreach=True)
    g = torch.Generator().manual_seed(3)
    grads = [[torch.randn(p.shape, generator=g) for p in ref] for _ in range(6)]
    for gs in grads[:3]:
        for p, gr in zip(ref, gs):
            p.grad = gr.clone()
        opt_ref.step()
    with torch.no_grad():
        for a, b in zip(flat, ref):
            a.copy_(b)
    opt = FlatRMSprop(flat, LR, ALPHA, EPS)
    opt.load_state_dict(opt_ref.state_dict())
    assert opt.steps == 3
    for gs in grads[3:]:
        for p, gr in zip(ref, gs):
            p.grad = gr.clone()
        opt_ref.step()
        opt.zero_grad()
        for p, gr in zip(flat, gs):
            p.grad.add_(gr)
        opt.step()
    assert all(torch.equal(a, b) for a, b in zip(ref, flat))
    back = torch.optim.RMSprop(odd_params(2), lr=LR, alpha=ALPHA, eps=EPS, foreach=True)
    back.load_state_dict(opt.state_dict())  # torch accepts our format
    assert torch.equal(back.state_dict()["state"][4]["square_avg"], opt_ref.state_dict()["state"][4]["square_avg"])
    fresh = FlatRMSprop(odd_params(2), LR, ALPHA, EPS)
    assert fresh.state_dict()["state"] == {}
    fresh.load_state_dict(fresh.state_dict())
    assert fresh.steps == 0


def test_bad_use_is_a_clear_error():
    with pytest.raises(ValueError, match="params"):
        FlatRMSprop([], LR, ALPHA, EPS)
    with pytest.raises(ValueError, match=r"params\[1\]"):
        FlatRMSprop([torch.zeros(2, requires_grad=True), torch.zeros(2)], LR, ALPHA, EPS)
    with pytest.raises(ValueError, match=r"params\[1\]"):
        FlatRMSprop([torch.zeros(2, requires_grad=True), torch.zeros(2, dtype=torch.float64, requires_grad=True)],
                    LR, ALPHA, EPS)
    p = torch.zeros(2, requires_grad=True)
    with pytest.raises(ValueError, match="twice"):
        FlatRMSprop([p, p], LR, ALPHA, EPS)
    with pytest.raises(ValueError, match="lr"):
        FlatRMSprop([torch.zeros(2, requires_grad=True)], -1.0, ALPHA, EPS)
    params = odd_params(4)
    opt = FlatRMSprop(params, LR, ALPHA, EPS)
    params[2].grad = None  # e.g. Optimizer.zero_grad(set_to_none=True) elsewhere
    with pytest.raises(RuntimeError, match=r"params\[2\]"):
        opt.step()
    with pytest.raises(ValueError, match="parameter group"):
        opt.load_state_dict({"state": {}, "param_groups": [{"params": [0]}]})


def paper_batches(learner: Learner, n: int) -> list:
    env = PaperTeamEnv("predator_prey", 4)
    controller = Controller(learner.agent, 4)
    return [collect(env, controller, np.arange(4) + 4 * i, explore_seeds=np.arange(4) + 4 * i, epsilon=0.8).batch
            for i in range(n)]


def test_learner_trains_bit_identically_to_the_torch_optimiser(tmp_path):
    """Learner.train (backward into the flat buffer, clip, step, target updates) against the
    same learner stepped with torch's clip_grad_norm_ + RMSprop, for 25 updates."""
    cfg = resolve(TrainConfig(env="predator_prey", out=str(tmp_path / "run"), progress=False, rnn_hidden_dim=16,
                              mixing_embed_dim=8, hypernet_embed=16, target_update_interval=10, grad_norm_clip=0.5))
    torch.manual_seed(0)
    flat = Learner(cfg, 3, 5, 16, 62)
    torch.manual_seed(0)
    ref = Learner(cfg, 3, 5, 16, 62)
    for p in ref.params:
        p.grad = None
    ref.optimiser = torch.optim.RMSprop(ref.params, lr=cfg.lr, alpha=cfg.optim_alpha, eps=cfg.optim_eps, foreach=True)
    batches = paper_batches(flat, 5)
    clipped = 0
    for update in range(25):
        batch = batches[update % len(batches)]
        stats = flat.train(batch, update)
        loss, ref_stats = ref.loss(batch)
        ref.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(ref.params, cfg.grad_norm_clip, foreach=True)
        ref.optimiser.step()
        if (update - ref.last_target_update_episode) / cfg.target_update_interval >= 1.0:
            ref.update_targets()
            ref.last_target_update_episode = update
        assert stats["grad_norm"] == float(norm) and stats["loss"] == ref_stats["loss"]
        clipped += float(norm) > cfg.grad_norm_clip
        for i, (a, b) in enumerate(zip(flat.params, ref.params)):
            assert torch.equal(a, b), f"update {update}, param {i}"
    assert clipped > 0
    for a, b in zip(flat.target_agent.parameters(), ref.target_agent.parameters()):
        assert torch.equal(a, b)
    # the checkpoint's optimiser state is torch's
    ref_sd, sd = ref.optimiser.state_dict(), flat.state_dict()["optimiser"]
    assert all(torch.equal(sd["state"][i]["square_avg"], ref_sd["state"][i]["square_avg"]) for i in ref_sd["state"])
