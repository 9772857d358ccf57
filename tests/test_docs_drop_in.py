"""The code blocks of docs/drop-in.md, run as they are printed, inside the locals of learner code
shaped like the authors' PyMARL, pymarl2 and EPyMARL (tests/_pymarl_family.py), against a float64
transcription of the authors' per-joint-action loop and the batch's float64 discounted returns.

Each block marked `<!-- drop-in: NAME -->` is exec'd with the names the learner holds at that
line (`self`, `mac_out`, `target_mac_out`, `batch`, `mask`, `rewards`, ...); the test reads the
names the block assigns.
"""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from conftest import assert_close

from _pymarl_family import (UNAVAILABLE_Q, LearnerArgs, QLearner, authors_res_target, make_batch,
                            pymarl_slices)
from res_core.reference import td_lambda_targets

PAGE = Path(__file__).resolve().parents[1] / "docs" / "drop-in.md"
BLOCK = re.compile(r"<!-- drop-in: (\w+) -->\s*```python\n(.*?)```", re.S)
DTYPE = torch.float64


def _blocks() -> dict[str, str]:
    return dict(BLOCK.findall(PAGE.read_text()))


def test_the_page_has_every_block():
    assert set(_blocks()) == {"authors", "pymarl2", "epymarl", "regularizer", "single"}


def _learner_state(mixer_family: str, seed: int):
    """A learner, a padded batch and the tensors every PyMARL-family train() holds before its target."""
    args = LearnerArgs(n_agents=3, n_actions=4, state_dim=5, obs_dim=6, mixer_family=mixer_family)
    learner = QLearner(args, "loop", "exclude", "auto", DTYPE, seed=seed)
    batch = make_batch(args, 5, 8, seed=seed)
    rewards, actions, terminated, mask, avail = pymarl_slices(batch)
    t = batch.max_seq_length
    mac_out = torch.stack(learner._unroll(learner.mac, batch, range(t)), dim=1)  # (B, T, n, K)
    target_full = torch.stack(learner._unroll(learner.target_mac, batch, range(t)), dim=1).detach()  # (B, T, n, K)
    this = SimpleNamespace(mixer=learner.mixer, target_mixer=learner.target_mixer,
                           args=SimpleNamespace(res=True, res_beta=args.res_beta, res_lambda=args.res_lambda,
                                                gamma=args.gamma))
    return SimpleNamespace(self=this, batch=batch, rewards=rewards, actions=actions, terminated=terminated,
                           mask=mask, avail=avail, mac_out=mac_out, target_full=target_full, args=args)


def _loop_target(s, utilities, mixer, target_utilities, target_mixer, exclude: bool):
    """The authors' loop on s_(t+1): (B, T-1, 1); `utilities` (B, T, n, K) picks the greedy actions."""
    avail = s.avail
    detached = utilities.detach().clone()
    detached[avail == 0] = UNAVAILABLE_Q
    greedy = detached[:, 1:].max(dim=3, keepdim=True)[1]  # (B, T-1, n, 1)
    target = target_utilities[:, 1:].clone()
    target[avail[:, 1:] == 0] = UNAVAILABLE_Q
    with torch.no_grad():
        return authors_res_target(detached[:, 1:], target, greedy, mixer, target_mixer, s.batch["state"][:, 1:],
                                  s.args.res_beta, (avail[:, 1:] != 0) if exclude else None)


def _run(name: str, **names) -> dict:
    """Exec block ``name`` with the learner's own ``names``; res_core's names the block must import."""
    import res_core
    import res_core.compat
    given = set(names) & (set(res_core.__all__) | set(res_core.compat.__all__))
    assert not given, f"block {name}: {given} must come from the block's own import, as a reader copies it"
    scope = dict(names)
    exec(compile(_blocks()[name], f"docs/drop-in.md:{name}", "exec"), scope)
    return scope


def _real(s) -> torch.Tensor:
    return s.mask.squeeze(-1) != 0  # (B, T-1)


@pytest.mark.parametrize("family", ["pymarl", "nmix"])
def test_authors_block_reproduces_their_loop(family):
    s = _learner_state(family, seed=31)
    target_mac_out = s.target_full[:, 1:].clone()
    target_mac_out[s.avail[:, 1:] == 0] = UNAVAILABLE_Q  # their learner writes it before the RES branch
    scope = _run("authors", self=s.self, mac_out=s.mac_out, target_mac_out=target_mac_out, batch=s.batch, mask=s.mask)
    got = scope["target_max_qvals"]
    want = _loop_target(s, s.mac_out, s.self.mixer, s.target_full, s.self.target_mixer, exclude=False)
    assert got.shape == s.rewards.shape
    assert_close(got.squeeze(-1)[_real(s)], want.squeeze(-1)[_real(s)], DTYPE, what="authors' block")


@pytest.mark.parametrize("family", ["pymarl2_qmix", "nmix"])
def test_pymarl2_block_feeds_td_lambda_unchanged(family):
    s = _learner_state(family, seed=32)
    scope = _run("pymarl2", self=s.self, mac_out=s.mac_out, target_mac_out=s.target_full, batch=s.batch, mask=s.mask)
    got = scope["target_max_qvals"]
    assert got.shape == (s.batch.batch_size, s.batch.max_seq_length, 1)
    want = _loop_target(s, s.mac_out, s.self.mixer, s.target_full, s.self.target_mixer, exclude=True)
    assert_close(got[:, 1:].squeeze(-1)[_real(s)], want.squeeze(-1)[_real(s)], DTYPE, what="pymarl2's block")
    # pymarl2's next line, as it stands, on the block's result and on the loop's (step 0 unread)
    want_full = torch.cat([torch.zeros_like(want[:, :1]), want.masked_fill(s.mask == 0, 0.0)], dim=1)
    lam = dict(gamma=s.args.gamma, td_lambda=s.args.td_lambda)
    targets = td_lambda_targets(s.rewards, s.terminated, s.mask, got, **lam)
    expected = td_lambda_targets(s.rewards, s.terminated, s.mask, want_full, **lam)
    assert_close(targets.squeeze(-1)[_real(s)], expected.squeeze(-1)[_real(s)], DTYPE, what="TD(lambda) targets")


def test_epymarl_block_on_its_masked_target_mac_out():
    s = _learner_state("pymarl", seed=33)
    target_mac_out = s.target_full[:, 1:].clone()
    target_mac_out[s.avail[:, 1:] == 0] = UNAVAILABLE_Q  # EPyMARL's "Mask out unavailable actions"
    scope = _run("epymarl", self=s.self, mac_out=s.mac_out, target_mac_out=target_mac_out, batch=s.batch, mask=s.mask)
    got = scope["target_max_qvals"]
    want = _loop_target(s, s.mac_out, s.self.mixer, s.target_full, s.self.target_mixer, exclude=True)
    expanded = s.rewards.expand(-1, -1, s.args.n_agents)  # EPyMARL's common_reward
    assert (expanded + s.args.gamma * got).shape == expanded.shape
    assert_close(got.squeeze(-1)[_real(s)], want.squeeze(-1)[_real(s)], DTYPE, what="EPyMARL's block")


@pytest.mark.parametrize("expanded", [False, True], ids=["team-reward", "epymarl-expanded"])
def test_regularizer_block_is_the_masked_mean_against_the_monte_carlo_return(expanded):
    s = _learner_state("pymarl", seed=34)
    n = s.args.n_agents
    chosen = torch.gather(s.mac_out[:, :-1], dim=3, index=s.actions).squeeze(3)  # (B, T-1, n)
    chosen_action_qvals = s.self.mixer(chosen, s.batch["state"][:, :-1])  # (B, T-1, 1)
    rewards = s.rewards.expand(-1, -1, n) if expanded else s.rewards
    mask = s.mask.expand(-1, -1, n) if expanded else s.mask  # after EPyMARL's mask.expand_as(td_error)
    td_loss = torch.tensor(1.25, dtype=DTYPE)
    scope = _run("regularizer", self=s.self, rewards=rewards, mask=mask, chosen_action_qvals=chosen_action_qvals,
                 loss=td_loss)
    # the runner's float64 return, summed step by step in make_batch
    returns = s.batch["future_discounted_return"][:, :-1]  # (B, T-1, 1)
    real = s.mask != 0
    reg = ((chosen_action_qvals.detach() - returns)[real] ** 2).mean()
    assert_close(scope["returns"][real], returns[real], DTYPE, what="R_t")
    assert_close(scope["loss"].detach(), td_loss + s.args.res_lambda * reg, DTYPE, what="loss")


def test_single_estimator_block_uses_the_target_network_alone():
    s = _learner_state("pymarl", seed=35)
    scope = _run("single", self=s.self, target_mac_out_full=s.target_full, target_mac_out=s.target_full[:, 1:],
                 batch=s.batch, mask=s.mask)
    got = scope["target_max_qvals"]
    want = _loop_target(s, s.target_full, s.self.target_mixer, s.target_full, s.self.target_mixer, exclude=True)
    assert_close(got.squeeze(-1)[_real(s)], want.squeeze(-1)[_real(s)], DTYPE, what="single estimator")
    double = _run("epymarl", self=s.self, mac_out=s.mac_out, target_mac_out=s.target_full[:, 1:], batch=s.batch,
                  mask=s.mask)["target_max_qvals"]
    assert not torch.allclose(got, double), "the single and the double estimator must differ here"

