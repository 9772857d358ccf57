"""Pure-PyTorch implementation of the res_core API: the GPU path, the benchmark baseline and a
test oracle for the Rust kernels.

Vectorized over batch, agents and actions (the only Python loops run over time, as PyMARL's).
Unlike the fused Rust kernel, the subspace targets here materialize the (..., n, K, n) joint
actions and their (..., n, K, E) hidden layers: simple and obviously right, at a memory cost.

Every public function validates its arguments exactly as `res_core.ops` does, and never builds
an autograd graph, except `gru_sequence`, a network layer, which is differentiable (as its
`res_core.ops` counterpart). Functions prefixed `_` take already validated tensors.
"""

from __future__ import annotations

import math
import numbers
import sys
from typing import Optional

import torch
import torch.nn.functional as F

from . import _validate as v
from ._validate import QMixWeights

__all__ = [
    "QMixWeights",
    "mix_q_tot",
    "greedy_actions",
    "subspace_utilities",
    "subspace_mask",
    "softmax_value",
    "qmix_subspace_target",
    "vdn_subspace_target",
    "full_space_target",
    "discounted_returns",
    "td_lambda_targets",
    "lambda_returns",
    "gru_sequence",
    "drqn_sequence",
    "drqn_step",
]


# --------------------------------------------------------------------------------------------
# Compute functions (validated inputs)


def mix_q_tot(utilities: torch.Tensor, mix: QMixWeights) -> torch.Tensor:
    """Q_tot of many joint actions per state: elu(u·w1 + b1)·w2 + b2.

    Args:
        utilities: (..., J, n) agent utilities of J joint actions per state.
        mix: weights with leading shape (...): w1 (..., n, E), b1 (..., E), w2 (..., E), b2 (...).
    Returns:
        (..., J) Q_tot of each joint action.
    """
    hidden = torch.einsum("...jn,...ne->...je", utilities, mix.w1) + mix.b1.unsqueeze(-2)  # (..., J, E)
    return (F.elu(hidden) * mix.w2.unsqueeze(-2)).sum(-1) + mix.b2.unsqueeze(-1)  # (..., J)


def _greedy_actions(agent_qs: torch.Tensor, avail: Optional[torch.Tensor]) -> torch.Tensor:
    # First available maximum; a NaN (available) counts as the maximum, as in torch.argmax.
    # Not argmax of a -inf-filled copy: that could return an unavailable action when the
    # available utilities are -inf too.
    if avail is None:
        avail = torch.ones_like(agent_qs, dtype=torch.bool)
    best = agent_qs.masked_fill(~avail, float("-inf")).amax(dim=-1, keepdim=True)  # (..., n, 1)
    candidates = avail & (agent_qs == best)  # (..., n, K)
    nan = avail & agent_qs.isnan()
    candidates = torch.where(nan.any(dim=-1, keepdim=True), nan, candidates)
    return candidates.to(torch.uint8).argmax(dim=-1)  # (..., n); argmax returns the first True


def _subspace_utilities(agent_qs: torch.Tensor, greedy: torch.Tensor) -> torch.Tensor:
    n, k = agent_qs.shape[-2:]
    greedy_q = agent_qs.gather(-1, greedy.unsqueeze(-1)).squeeze(-1)  # (..., n)
    others = greedy_q[..., None, None, :].expand(*agent_qs.shape[:-2], n, k, n)  # (..., a, k, b)
    own = agent_qs.unsqueeze(-1)  # (..., a, k, 1)
    diagonal = torch.eye(n, dtype=torch.bool, device=agent_qs.device)[:, None, :]  # (a, 1, b)
    return torch.where(diagonal, own, others)  # (..., n, K, n)


def _subspace_mask(greedy: torch.Tensor, k: int, avail: Optional[torch.Tensor], dedup: bool) -> torch.Tensor:
    n = greedy.shape[-1]
    actions = torch.arange(k, device=greedy.device)
    mask = torch.ones(*greedy.shape, k, dtype=torch.bool, device=greedy.device)  # (..., n, K)
    if avail is not None:
        mask &= avail
    if dedup and n > 1:
        # the greedy joint action sits at (a, g_a) for every agent a: keep agent 0's copy only
        is_greedy = actions == greedy.unsqueeze(-1)  # (..., n, K)
        later_agent = (torch.arange(n, device=greedy.device) > 0)[:, None]  # (n, 1)
        mask &= ~(is_greedy & later_agent)
    return mask


def _softmax_value(logits: torch.Tensor, values: torch.Tensor, beta: float, mask: Optional[torch.Tensor]) -> torch.Tensor:
    counted = logits if mask is None else logits.masked_fill(~mask, float("-inf"))  # (..., M)
    shift = counted.amax(dim=-1, keepdim=True)  # (..., 1), the largest counted logit
    # shifted on the logits, then scaled: beta·(l - max l) <= 0 for any finite beta, where
    # beta·l itself may overflow (1e38·4 in float32); masked entries are dropped below
    weights = torch.exp(beta * (logits - shift))  # (..., M)
    weighted = weights * values
    if mask is not None:
        weights = weights.masked_fill(~mask, 0.0)
        weighted = weighted.masked_fill(~mask, 0.0)  # keeps NaN in masked values out
    return weighted.sum(-1) / weights.sum(-1)


def _subspace_target(logits: torch.Tensor, values: torch.Tensor, greedy: torch.Tensor, beta: float,
                     avail: Optional[torch.Tensor], dedup: bool) -> torch.Tensor:
    n, k = logits.shape[-2:]
    mask = _subspace_mask(greedy, k, avail, dedup)  # (..., n, K)
    flat = (*logits.shape[:-2], n * k)  # explicit size: -1 is ambiguous for an empty batch
    return _softmax_value(logits.reshape(flat), values.reshape(flat), beta, mask.reshape(flat))  # (...)


def _qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, beta, avail, dedup):
    greedy = _greedy_actions(agent_qs, avail)  # (..., n)
    n, k = agent_qs.shape[-2:]
    joint = (*agent_qs.shape[:-2], n * k, n)
    logits = mix_q_tot(_subspace_utilities(agent_qs, greedy).reshape(joint), mix)  # (..., n·K)
    values = mix_q_tot(_subspace_utilities(target_agent_qs, greedy).reshape(joint), target_mix)  # (..., n·K)
    shape = agent_qs.shape  # (..., n, K)
    return _subspace_target(logits.reshape(shape), values.reshape(shape), greedy, beta, avail, dedup), greedy


def _vdn_subspace_target(agent_qs, target_agent_qs, beta, avail, dedup):
    greedy = _greedy_actions(agent_qs, avail)  # (..., n)
    logits = _subspace_utilities(agent_qs, greedy).sum(-1)  # (..., n, K)
    values = _subspace_utilities(target_agent_qs, greedy).sum(-1)  # (..., n, K)
    return _subspace_target(logits, values, greedy, beta, avail, dedup), greedy


def _joint_actions(n: int, k: int, device: torch.device) -> torch.Tensor:
    """All K**n joint actions, (K**n, n), row-major (agent n-1 varies fastest)."""
    grids = torch.meshgrid(*[torch.arange(k, device=device)] * n, indexing="ij")
    return torch.stack(grids, dim=-1).reshape(-1, n)


FULL_SPACE_CHUNK_ELEMENTS = 2**24
"""Elements of intermediate tensors `_full_space_target` holds at a time (about 64 MB in
float32): it evaluates the states in chunks, so that the batch adds time, not memory."""


def full_space_chunk_states(n: int, k: int, e: int) -> int:
    """States per chunk of `_full_space_target`: the joint-action utilities (J, n), hidden layer
    (J, E) and its elu, and a few (J) vectors of a state, J = K**n, within FULL_SPACE_CHUNK_ELEMENTS."""
    per_state = k**n * (n + 2 * e + 4)
    return max(1, FULL_SPACE_CHUNK_ELEMENTS // per_state)


def _full_space_target(agent_qs, target_agent_qs, mix, target_mix, beta):
    lead, (n, k), e = agent_qs.shape[:-2], agent_qs.shape[-2:], mix.w1.shape[-1]
    states = math.prod(lead)
    joint = _joint_actions(n, k, agent_qs.device)  # (J, n)
    agents = torch.arange(n, device=agent_qs.device)
    q, tq = agent_qs.reshape(states, n, k), target_agent_qs.reshape(states, n, k)  # (S, n, K)
    flat = [QMixWeights(w.w1.reshape(states, n, e), w.b1.reshape(states, e), w.w2.reshape(states, e), w.b2.reshape(states))
            for w in (mix, target_mix)]  # w1 (S, n, E), b1 (S, E), w2 (S, E), b2 (S)
    chunk = full_space_chunk_states(n, k, e)
    out = []
    for first in range(0, states, chunk):
        part = slice(first, first + chunk)
        m, tm = (QMixWeights(*(x[part] for x in w)) for w in flat)
        logits = mix_q_tot(q[part][:, agents, joint], m)  # (chunk, J)
        values = mix_q_tot(tq[part][:, agents, joint], tm)  # (chunk, J)
        out.append(_softmax_value(logits, values, beta, None))  # (chunk,)
    return (torch.cat(out) if out else agent_qs.new_zeros(0)).reshape(lead)  # (...)


def _discounted_returns(rewards: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    out = torch.zeros_like(rewards)  # (B, T); T = 0 gives the empty (B, 0)
    running = rewards.new_zeros(rewards.shape[0])  # (B,)
    valid = mask != 0
    for t in range(rewards.shape[1] - 1, -1, -1):
        running = torch.where(valid[:, t], rewards[:, t] + gamma * running, torch.zeros_like(running))
        out[:, t] = running
    return out


def _td_lambda_targets(rewards, terminated, mask, target_qs, gamma, td_lambda):
    # PyMARL's build_td_lambda_targets, line for line; rewards/terminated/mask (B, T-1, 1).
    ret = target_qs.new_zeros(*target_qs.shape)  # (B, T, A)
    ret[:, -1] = target_qs[:, -1] * (1 - torch.sum(terminated, dim=1))
    for t in range(ret.shape[1] - 2, -1, -1):
        ret[:, t] = td_lambda * gamma * ret[:, t + 1] + mask[:, t] * (
            rewards[:, t] + (1 - td_lambda) * gamma * target_qs[:, t + 1] * (1 - terminated[:, t])
        )
    return ret[:, 0:-1]  # (B, T-1, A)


def _lambda_returns(rewards, next_values, terminated, mask, gamma, td_lambda):
    out = torch.zeros_like(rewards)  # (B, T)
    valid = mask != 0
    next_return = rewards.new_zeros(rewards.shape[0])  # (B,); T = 0 gives the empty (B, 0)
    next_valid = valid.new_zeros(valid.shape[0])  # (B,)
    for t in range(rewards.shape[1] - 1, -1, -1):
        tail = torch.where(next_valid, next_return, next_values[:, t])  # bootstrap at the cut
        g = rewards[:, t] + gamma * (1 - terminated[:, t]) * ((1 - td_lambda) * next_values[:, t] + td_lambda * tail)
        g = torch.where(valid[:, t], g, torch.zeros_like(g))
        out[:, t] = g
        next_return, next_valid = g, valid[:, t]
    return out


def _gru_sequence(inputs, h0, weight_ih, weight_hh, bias_ih, bias_hh):
    """torch.nn.GRU's equations step by step; differentiable. (N, T, I), (N, H) -> (N, T, H), (N, H)."""
    gi = F.linear(inputs, weight_ih, bias_ih)  # (N, T, 3H), gate order r | z | n
    h, outs = h0, []
    for t in range(inputs.shape[1]):
        gh = F.linear(h, weight_hh, bias_hh)  # (N, 3H)
        i_r, i_z, i_n = gi[:, t].chunk(3, dim=-1)  # (N, H) each
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        h = n + z * (h - n)  # (1 - z)·n + z·h, as aten's gru_cell writes it
        outs.append(h)
    out = torch.stack(outs, dim=1) if outs else h0.new_zeros(h0.shape[0], 0, h0.shape[1])  # (N, T, H)
    return out, h


def _drqn_step(inputs, hidden, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias):
    """PyMARL's RNNAgent for one step: (M, I), (M, H) -> q (M, K), h' (M, H)."""
    a = torch.relu(F.linear(inputs, fc1_weight, fc1_bias))  # (M, H)
    _, h = _gru_sequence(a.unsqueeze(1), hidden, weight_ih, weight_hh, bias_ih, bias_hh)  # (M, H)
    return F.linear(h, fc2_weight, fc2_bias), h  # (M, K), (M, H)


def _drqn_sequence(inputs, h0, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias):
    """PyMARL's RNNAgent over whole sequences; differentiable. (N, T, I), (N, H) -> q (N, T, K), h_T (N, H)."""
    a = torch.relu(F.linear(inputs, fc1_weight, fc1_bias))  # (N, T, H)
    out, h = _gru_sequence(a, h0, weight_ih, weight_hh, bias_ih, bias_hh)  # (N, T, H), (N, H)
    return F.linear(out, fc2_weight, fc2_bias), h  # (N, T, K), (N, H)


# --------------------------------------------------------------------------------------------
# Validation shared with res_core.ops


def check_subspace_args(agent_qs, target_agent_qs, mix, target_mix, beta, avail_actions, *, each_agent=True):
    q = v.agent_qs_tensor(agent_qs, "agent_qs")
    tq = v.agent_qs_tensor(target_agent_qs, "target_agent_qs", q.dtype)
    v.same_shape(tq, "target_agent_qs", q, "agent_qs")
    m = v.mix_weights(mix, "mix", q) if mix is not None else None
    tm = v.mix_weights(target_mix, "target_mix", q) if target_mix is not None else None
    if m is not None and tm is not None and m.w1.shape[-1] != tm.w1.shape[-1]:
        raise ValueError(f"target_mix.w1: embedding size {tm.w1.shape[-1]} differs from mix.w1's {m.w1.shape[-1]}")
    return q, tq, m, tm, v.check_beta(beta, q.dtype), v.avail_tensor(avail_actions, q, each_agent=each_agent)


def check_state_mask(mask: object, lead: tuple) -> Optional[torch.Tensor]:
    """A per-state padding mask as bool `lead` (True = a real state), or None.

    Accepts PyMARL's float mask (nonzero = real) shaped `lead` or `lead + (1,)`, e.g. (B, T) or
    (B, T, 1) for utilities (B, T, n, K); bool and integer masks too."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
    if mask.is_complex():
        raise TypeError(f"mask: expected a real tensor, got {mask.dtype}")
    shape = tuple(mask.shape)
    if shape != lead and shape != lead + (1,):
        raise ValueError(f"mask: expected shape {lead} or {lead + (1,)} (one entry per state), got {shape}")
    real = mask.detach().reshape(lead)  # (...)
    return real if real.dtype == torch.bool else real != 0


def unpad_avail(avail: Optional[torch.Tensor], real: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    """`avail` (..., n, K) with the rows of padded states (real (...) False) made all-available:
    PyMARL zero-pads avail_actions after an episode ends, and a padded state's target is
    discarded (returned as 0), so its greedy action only has to exist."""
    if avail is None or real is None:
        return avail
    return avail | ~real[..., None, None]  # (..., n, K)


def finish_values(values: torch.Tensor, real: Optional[torch.Tensor], keepdim: bool) -> torch.Tensor:
    """Targets (...) with padded states (real False) set to 0, and a trailing 1 if `keepdim`."""
    if real is not None:
        values = values.masked_fill(~real, 0.0)
    return values.unsqueeze(-1) if keepdim else values  # (..., 1) or (...)


def check_greedy(greedy: object, k: Optional[int] = None, lead: Optional[tuple] = None) -> torch.Tensor:
    if not isinstance(greedy, torch.Tensor):
        raise TypeError(f"greedy: expected a torch.Tensor, got {type(greedy).__name__}")
    if greedy.dtype != torch.int64:
        raise TypeError(f"greedy: expected dtype int64, got {greedy.dtype}")
    if greedy.dim() < 1 or greedy.shape[-1] == 0:
        raise ValueError(f"greedy: expected shape (..., n) with n >= 1, got {v.shape_str(greedy)}")
    if lead is not None and tuple(greedy.shape) != lead:
        raise ValueError(f"greedy: expected shape {lead} to match agent_qs, got {v.shape_str(greedy)}")
    if k is not None and greedy.numel() and (int(greedy.min()) < 0 or int(greedy.max()) >= k):
        raise ValueError(f"greedy: action indices must lie in [0, {k}), got values in [{int(greedy.min())}, {int(greedy.max())}]")
    return greedy.detach()


def check_softmax_args(logits, values, beta, mask, *, each_row=True):
    """Checked (logits, values, beta, mask as bool); with `each_row`, also that every row of the
    mask keeps an entry (`check_mask_rows`; the Rust kernel checks that itself)."""
    lg = v.float_tensor(logits, "logits")
    vs = v.float_tensor(values, "values", lg.dtype)
    v.same_shape(vs, "values", lg, "logits")
    if lg.dim() < 1 or lg.shape[-1] == 0:
        raise ValueError(f"logits: expected shape (..., M) with M >= 1, got {v.shape_str(lg)}")
    mk = None
    if mask is not None:
        if not isinstance(mask, torch.Tensor):
            raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        v.same_shape(mask, "mask", lg, "logits")
        mk = mask.detach()
        if mk.dtype != torch.bool:
            mk = mk != 0
        if each_row:
            check_mask_rows(mk)
    return lg, vs, v.check_beta(beta, lg.dtype), mk


def check_mask_rows(mask: Optional[torch.Tensor]) -> None:
    """Raises ValueError naming the first batch index of bool `mask` (..., M) whose row keeps
    nothing (nothing to check for None)."""
    if mask is None:
        return
    empty = ~mask.any(dim=-1)
    if empty.any():
        raise ValueError(f"mask: row at batch index {tuple(torch.nonzero(empty)[0].tolist())} excludes every entry, its softmax is undefined")


def check_td_lambda_args(rewards, terminated, mask, target_qs, gamma, td_lambda):
    r = v.float_tensor(rewards, "rewards")
    if r.dim() not in (2, 3) or (r.dim() == 3 and r.shape[2] != 1):
        raise ValueError(f"rewards: expected shape (B, T-1, 1) or (B, T-1), got {v.shape_str(r)}")
    d = v.flag_tensor(terminated, "terminated", r)
    m = v.flag_tensor(mask, "mask", r)
    v.same_shape(d, "terminated", r, "rewards")
    v.same_shape(m, "mask", r, "rewards")
    q = v.float_tensor(target_qs, "target_qs", r.dtype)
    b, steps = r.shape[:2]
    if q.dim() not in (2, 3) or q.shape[0] != b or q.shape[1] != steps + 1:
        hint = ""
        if q.dim() in (2, 3) and tuple(q.shape[:2]) == (b, steps):
            # the usual slip: next-state values (B, T-1, 1) where PyMARL's target_max_qvals keep all T steps
            hint = ("; it has T-1 steps, as many as rewards, but entry t must be the value of s_t for all T steps (entry 0 "
                    "is never read): take res_core.compat.res_qmix_target(..., layout='pymarl2_full'), or prepend a zero "
                    "step, torch.cat([torch.zeros_like(x[:, :1]), x], dim=1)")
        raise ValueError(f"target_qs: expected shape (B, T, A) = ({b}, {steps + 1}, A) to match rewards {v.shape_str(r)}, "
                         f"got {v.shape_str(q)}{hint}")
    return r, d, m, q, v.check_unit(gamma, "gamma"), v.check_unit(td_lambda, "td_lambda")


def check_lambda_returns_args(rewards, next_values, terminated, mask, gamma, td_lambda):
    r, m = v.time_major_pair(rewards, mask, ("rewards", "mask"))
    nv = v.float_tensor(next_values, "next_values", r.dtype)
    d = v.flag_tensor(terminated, "terminated", r)
    shape = tuple(rewards.shape)
    for name, t in (("next_values", nv), ("terminated", d)):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name}: shape {v.shape_str(t)} differs from rewards' {shape}")
    return r, nv.reshape(r.shape), d.reshape(r.shape), m, v.check_unit(gamma, "gamma"), v.check_unit(td_lambda, "td_lambda")


def check_gru_args(inputs, h0, weight_ih, weight_hh, bias_ih, bias_hh):
    """The six arguments of `gru_sequence`, checked: one float dtype, one device, and the shapes
    (N, T, I), (N, H), (3H, I), (3H, H), (3H,), (3H,). Tensors keep their autograd history."""
    names = ("inputs", "h0", "weight_ih", "weight_hh", "bias_ih", "bias_hh")
    tensors = (inputs, h0, weight_ih, weight_hh, bias_ih, bias_hh)
    v.check_float_tensor(inputs, "inputs")
    for name, t in zip(names[1:], tensors[1:]):
        v.check_float_tensor(t, name, inputs.dtype)
    if inputs.dim() != 3:
        raise ValueError(f"inputs: expected shape (N, T, I), got {v.shape_str(inputs)}")
    if h0.dim() != 2 or h0.shape[0] != inputs.shape[0] or h0.shape[1] == 0:
        raise ValueError(f"h0: expected shape (N, H) = ({inputs.shape[0]}, H >= 1) (N from inputs), got {v.shape_str(h0)}")
    hid, width = h0.shape[1], inputs.shape[2]
    for name, t, shape in (("weight_ih", weight_ih, (3 * hid, width)), ("weight_hh", weight_hh, (3 * hid, hid)),
                           ("bias_ih", bias_ih, (3 * hid,)), ("bias_hh", bias_hh, (3 * hid,))):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name}: expected shape {shape} (H = {hid} from h0, I = {width} from inputs), got {v.shape_str(t)}")
    return tensors


DRQN_PARAM_NAMES = ("fc1_weight", "fc1_bias", "weight_ih", "bias_ih", "weight_hh", "bias_hh", "fc2_weight", "fc2_bias")


def check_drqn_args(inputs, hidden, *params, sequence: bool = False):
    """The ten arguments of `drqn_step`, checked and detached: one float dtype, one device, and
    the shapes (M, I), (M, H), (H, I), (H,), (3H, H), (3H,), (3H, H), (3H,), (K, H), (K,).

    sequence=True: those of `drqn_sequence`, inputs (N, T, I) and h0 (N, H), with their autograd
    history kept."""
    tensor = v.check_float_tensor if sequence else v.float_tensor
    hidden_name, rows = ("h0", "N") if sequence else ("hidden", "M")
    x = tensor(inputs, "inputs")
    h = tensor(hidden, hidden_name, x.dtype)
    ps = [tensor(p, name, x.dtype) for name, p in zip(DRQN_PARAM_NAMES, params)]
    if x.dim() != (3 if sequence else 2):
        raise ValueError(f"inputs: expected shape {'(N, T, I)' if sequence else '(M, I)'}, got {v.shape_str(x)}")
    if h.dim() != 2 or h.shape[0] != x.shape[0] or h.shape[1] == 0:
        raise ValueError(f"{hidden_name}: expected shape ({rows}, H) = ({x.shape[0]}, H >= 1) ({rows} from inputs), "
                         f"got {v.shape_str(h)}")
    if ps[6].dim() != 2 or ps[6].shape[0] == 0:
        raise ValueError(f"fc2_weight: expected shape (K, H) with K >= 1, got {v.shape_str(ps[6])}")
    width, hid, k = x.shape[-1], h.shape[1], ps[6].shape[0]
    shapes = ((hid, width), (hid,), (3 * hid, hid), (3 * hid,), (3 * hid, hid), (3 * hid,), (k, hid), (k,))
    for name, p, shape in zip(DRQN_PARAM_NAMES, ps, shapes):
        if tuple(p.shape) != shape:
            raise ValueError(f"{name}: expected shape {shape} (I = {width} from inputs, H = {hid} from {hidden_name}, "
                             f"K = {k} from fc2_weight), got {v.shape_str(p)}")
    return (x, h, *ps)


def td_lambda_as_pymarl(r, d, m, q):
    """Shapes PyMARL's loop expects: rewards/terminated/mask (B, T-1, 1), target_qs (B, T, A)."""
    col = (r.shape[0], r.shape[1], 1)
    return r.reshape(col), d.reshape(col), m.reshape(col), (q if q.dim() == 3 else q.unsqueeze(-1))


# --------------------------------------------------------------------------------------------
# Public API (same signatures as res_core.ops, without `backend`)


def greedy_actions(agent_qs: torch.Tensor, avail_actions: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Per-agent argmax over available actions, (..., n, K) -> int64 (..., n); ties -> lowest index."""
    q = v.agent_qs_tensor(agent_qs, "agent_qs")
    return _greedy_actions(q, v.avail_tensor(avail_actions, q))


def subspace_utilities(agent_qs: torch.Tensor, greedy: torch.Tensor) -> torch.Tensor:
    """(..., n, K), (..., n) -> (..., n, K, n): utilities of joint action (k for agent a, greedy else)."""
    q = v.agent_qs_tensor(agent_qs, "agent_qs")
    return _subspace_utilities(q, check_greedy(greedy, q.shape[-1], tuple(q.shape[:-1])))


def subspace_mask(greedy: torch.Tensor, avail_actions: Optional[torch.Tensor] = None, dedup: bool = False,
                  n_actions: Optional[int] = None) -> torch.Tensor:
    """Which entries (..., n, K) of the greedy subspace count; see `res_core.subspace_mask`."""
    k = _mask_actions(avail_actions, n_actions)
    g = check_greedy(greedy, k)
    check_mask_size(g, k)
    avail = _mask_avail(avail_actions, g, k)
    return _subspace_mask(g, k, avail, bool(dedup))


def _mask_actions(avail_actions, n_actions) -> int:
    """K of `subspace_mask`: avail_actions' last dimension, else `n_actions`, an integer >= 1
    (not a float, which would be truncated, nor a bool)."""
    if avail_actions is not None:
        if not isinstance(avail_actions, torch.Tensor) or avail_actions.dim() < 2:
            raise ValueError("avail_actions: expected a tensor of shape (..., n, K)")
        return int(avail_actions.shape[-1])
    if n_actions is None:
        raise ValueError("subspace_mask: pass avail_actions or n_actions to give K")
    if isinstance(n_actions, bool) or not isinstance(n_actions, numbers.Integral):
        raise TypeError(f"n_actions: expected an integer K >= 1, got {n_actions!r} ({type(n_actions).__name__})")
    if n_actions < 1:
        raise ValueError(f"n_actions: expected K >= 1, got {n_actions}")
    return int(n_actions)


def check_mask_size(greedy: torch.Tensor, k: int) -> None:
    """Refuses a mask (..., n, K) of more bytes than an address space holds (from a huge
    `n_actions`): ValueError, where an allocation that is merely too large for this machine is
    left to fail as it does (MemoryError on the Rust backend, RuntimeError from torch)."""
    elements = greedy.numel() * k
    if elements > sys.maxsize:
        raise ValueError(f"n_actions: K = {k} makes the mask {tuple(greedy.shape) + (k,)} ({elements} elements) "
                         "larger than the address space")


def _mask_avail(avail_actions, greedy, k):
    if avail_actions is None:
        return None
    return v.avail_tensor(avail_actions, torch.empty(*greedy.shape, k, device=greedy.device))


def softmax_value(logits: torch.Tensor, values: torch.Tensor, beta: float, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """sum_j softmax(beta·logits)_j·values_j over the last axis, masked, max-shifted: (..., M) -> (...)."""
    lg, vs, b, mk = check_softmax_args(logits, values, beta, mask)
    return _softmax_value(lg, vs, b, mk)


def qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, beta, *, avail_actions=None, dedup=False,
                         mask=None, keepdim=False):
    """Eq. 19 for QMIX over the greedy subspace; see `res_core.qmix_subspace_target`."""
    q, tq, m, tm, b, avail = check_subspace_args(agent_qs, target_agent_qs, mix, target_mix, beta, avail_actions, each_agent=False)
    real = check_state_mask(mask, tuple(q.shape[:-2]))
    avail = unpad_avail(avail, real)
    v.check_each_agent_has_action(avail)
    values, greedy = _qmix_subspace_target(q, tq, m, tm, b, avail, bool(dedup))
    return finish_values(values, real, bool(keepdim)), greedy


def vdn_subspace_target(agent_qs, target_agent_qs, beta, *, avail_actions=None, dedup=False, mask=None, keepdim=False):
    """Eq. 19 for VDN over the greedy subspace; see `res_core.vdn_subspace_target`."""
    q, tq, _, _, b, avail = check_subspace_args(agent_qs, target_agent_qs, None, None, beta, avail_actions, each_agent=False)
    real = check_state_mask(mask, tuple(q.shape[:-2]))
    avail = unpad_avail(avail, real)
    v.check_each_agent_has_action(avail)
    values, greedy = _vdn_subspace_target(q, tq, b, avail, bool(dedup))
    return finish_values(values, real, bool(keepdim)), greedy


def _count_str(count: int) -> str:
    """An integer for a message: exact when short, else its order of magnitude (str() of a
    huge int raises past Python's 4300-digit limit)."""
    return str(count) if count < 10**18 else f"about 10**{math.log10(count):.1f}"


def check_joint_actions(agent_qs: torch.Tensor, max_joint_actions: int) -> int:
    """The number of joint actions K**n of one state, refused above `max_joint_actions`.

    Compared as n·log2(K) against log2(max_joint_actions) first, so that K**n is computed only
    when it is close to the limit (2**20000 would be a 6000-digit integer). The limit is per
    state: the batch adds time, not memory (the Rust kernel streams blocks of 512 joint actions
    per state, the torch reference evaluates the states in chunks, `full_space_chunk_states`).
    """
    if isinstance(max_joint_actions, bool) or not isinstance(max_joint_actions, int) or max_joint_actions < 1:
        raise ValueError(f"max_joint_actions: expected an integer >= 1, got {max_joint_actions!r}")
    n, k = agent_qs.shape[-2:]
    # clearly above the limit: refused without the exact power; else K**n <= 4·max_joint_actions
    if n * math.log2(k) > math.log2(max_joint_actions) + 1 or k**n > max_joint_actions:
        raise ValueError(
            f"full_space_target: K**n = {k}**{n} ({_count_str_power(k, n)}) joint actions exceeds "
            f"max_joint_actions={_count_str(max_joint_actions)}; use qmix_subspace_target or raise max_joint_actions")
    return k**n


def _count_str_power(k: int, n: int) -> str:
    """K**n for a message, without computing it when it is huge."""
    return str(k**n) if n * math.log10(k) < 18 else f"about 10**{n * math.log10(k):.1f}"


def full_space_target(agent_qs, target_agent_qs, mix, target_mix, beta, *, max_joint_actions=65536):
    """Softmax over all K**n joint actions; see `res_core.full_space_target`."""
    q, tq, m, tm, b, _ = check_subspace_args(agent_qs, target_agent_qs, mix, target_mix, beta, None)
    check_joint_actions(q, max_joint_actions)
    return _full_space_target(q, tq, m, tm, b)


def discounted_returns(rewards: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """R_t = sum_j gamma^j r_(t+j) up to the first masked step; (B, T[, 1]) -> same shape."""
    r, m = v.time_major_pair(rewards, mask, ("rewards", "mask"))
    return _discounted_returns(r, m, v.check_unit(gamma, "gamma")).reshape(rewards.shape)


def td_lambda_targets(rewards, terminated, mask, target_qs, gamma, td_lambda):
    """PyMARL's build_td_lambda_targets: (B, T-1, 1) x3, (B, T, A) -> (B, T-1, A)."""
    r, d, m, q, g, lam = check_td_lambda_args(rewards, terminated, mask, target_qs, gamma, td_lambda)
    out = _td_lambda_targets(*td_lambda_as_pymarl(r, d, m, q), g, lam)
    return out if q.dim() == 3 else out.squeeze(-1)


def lambda_returns(rewards, next_values, terminated, mask, gamma, td_lambda):
    """Truncation-aware lambda-returns; all (B, T[, 1]) -> same shape."""
    r, nv, d, m, g, lam = check_lambda_returns_args(rewards, next_values, terminated, mask, gamma, td_lambda)
    return _lambda_returns(r, nv, d, m, g, lam).reshape(rewards.shape)


def gru_sequence(inputs, h0, weight_ih, weight_hh, bias_ih, bias_hh):
    """One-layer GRU over whole sequences, differentiable; see `res_core.gru_sequence`."""
    return _gru_sequence(*check_gru_args(inputs, h0, weight_ih, weight_hh, bias_ih, bias_hh))


def drqn_sequence(inputs, h0, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias):
    """The DRQN over whole sequences, differentiable; see `res_core.drqn_sequence`."""
    return _drqn_sequence(*check_drqn_args(inputs, h0, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh,
                                           fc2_weight, fc2_bias, sequence=True))


def drqn_step(inputs, hidden, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias):
    """One DRQN acting step, no gradient; see `res_core.drqn_step`."""
    with torch.no_grad():
        return _drqn_step(*check_drqn_args(inputs, hidden, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh,
                                           fc2_weight, fc2_bias))
