"""The torch-facing res_core operators: validate, then run the Rust kernels (CPU) or the
pure-PyTorch reference (CUDA, or `backend="torch"`).

Conventions (PyMARL's): agent utilities are (..., n, K) with any leading batch shape, e.g.
(B, T, n, K); episode tensors are batch-major (B, T) or (B, T, 1). Inputs are float32 or
float64 (results keep the dtype); tensors that require grad are read detached, no autograd graph
is built. Non-contiguous inputs are copied; contiguous CPU inputs are read without a copy.

Paper: Pan et al., "Regularized Softmax Deep Multi-Agent Q-Learning", NeurIPS 2021 (RES).
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from . import _core
from . import _validate as v
from . import reference as ref
from ._validate import QMixWeights

__all__ = [
    "QMixWeights",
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
    "set_num_threads",
    "get_num_threads",
]


MAX_THREADS = 1024
"""Upper bound on the kernels' threads (also enforced for RES_CORE_NUM_THREADS)."""


def set_num_threads(threads: int) -> None:
    """Sets the threads of the Rust kernels (default: env RES_CORE_NUM_THREADS, else all cores).

    A call runs on the calling thread (GIL released); calls over at least 1024 states (or
    131072 time steps for the returns) are shared with the other threads as they wake. Results
    are bitwise identical for every thread count.
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= MAX_THREADS:
        raise ValueError(f"threads: expected an integer in [1, {MAX_THREADS}], got {threads!r}")
    _core.set_num_threads(threads)


def get_num_threads() -> int:
    """The number of threads the Rust kernels use."""
    return int(_core.get_num_threads())


# --------------------------------------------------------------------------------------------
# Conversion to and from the native module's layouts


def _np(t: torch.Tensor, shape: tuple[int, ...]) -> np.ndarray:
    """`t` reshaped to `shape` as a C-contiguous numpy array (a view when already contiguous).

    Reshaped on the numpy side: a numpy reshape costs about a tenth of a torch one, and these
    conversions are most of the call overhead on small batches.
    """
    try:
        a = t.numpy()
    except RuntimeError:  # a lazily negated/conjugated view: materialize it first
        a = t.resolve_neg().resolve_conj().numpy()
    return np.ascontiguousarray(a.reshape(shape))


def _np_flags(t: Optional[torch.Tensor], shape: tuple[int, ...]) -> Optional[np.ndarray]:
    """A bool tensor as the kernels' uint8 0/1 bytes (a view of the bool buffer)."""
    if t is None:
        return None
    return _np(t, shape).view(np.uint8)


def _mix_np(mix: QMixWeights, states: int, n: int) -> tuple[np.ndarray, ...]:
    e = mix.w1.shape[-1]
    return (_np(mix.w1, (states, n, e)), _np(mix.b1, (states, e)), _np(mix.w2, (states, e)), _np(mix.b2, (states,)))


def _unflatten(a: np.ndarray, lead: tuple[int, ...]) -> torch.Tensor:
    """A native result (S, ...) over the S = prod(lead) states `_np` flattened, as a tensor
    (*lead, ...) sharing its memory: the native module returns arrays of its own fixed dims."""
    return torch.from_numpy(a.reshape(lead + a.shape[1:]))


def _states(lead: tuple[int, ...]) -> int:
    return math.prod(lead)


def _kernel_call(call, reword):
    """`call()` into the native module. The kernels check masks themselves (every agent has an
    available action, every softmax row keeps an entry), so the Python side need not pass over
    them; when a kernel refuses its input, `reword()` (the Python check) runs to raise the error
    with the batch index rather than the kernel's flat row index."""
    try:
        return call()
    except ValueError:
        reword()
        raise


def _agent_dims(q: torch.Tensor) -> tuple[tuple[int, ...], int, int, int]:
    """(lead, S, n, K) of agent utilities (*lead, n, K), S = prod(lead) states."""
    shape = tuple(q.shape)
    lead = shape[:-2]
    return lead, math.prod(lead), shape[-2], shape[-1]


# --------------------------------------------------------------------------------------------
# Greedy subspace


def greedy_actions(agent_qs: torch.Tensor, avail_actions: Optional[torch.Tensor] = None, *, backend: str = "auto") -> torch.Tensor:
    """Greedy action of every agent: argmax_k {agent_qs[..., a, k] : avail_actions[..., a, k]}.

    Args:
        agent_qs: (..., n, K) float32/float64 utilities.
        avail_actions: (..., n, K) bool (or integer, nonzero = available); every agent needs one.
    Returns:
        int64 (..., n). Ties go to the lowest index; a NaN counts as the maximum (as torch.argmax).
    """
    q = v.agent_qs_tensor(agent_qs, "agent_qs")
    avail = v.avail_tensor(avail_actions, q, each_agent=False)
    if v.backend_for(backend, *[t for t in (q, avail) if t is not None]) == "torch":
        v.check_each_agent_has_action(avail)
        return ref._greedy_actions(q, avail)
    lead, s, n, k = _agent_dims(q)
    out = _kernel_call(lambda: _core.greedy_actions(_np(q, (s, n, k)), _np_flags(avail, (s, n, k))),
                       lambda: v.check_each_agent_has_action(avail))
    return _unflatten(out, lead)  # (..., n)


def subspace_utilities(agent_qs: torch.Tensor, greedy: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Agent utilities of the n·K joint actions of the greedy subspace (Algorithm 1).

    out[..., a, k, b] = agent_qs[..., a, k] if b == a else agent_qs[..., b, greedy[..., b]].

    Args:
        agent_qs: (..., n, K) float32/float64.
        greedy: int64 (..., n), entries in [0, K).
    Returns:
        (..., n, K, n), agent_qs' dtype; feed it to any mixer to get Q_tot over the subspace.
    """
    q = v.agent_qs_tensor(agent_qs, "agent_qs")
    g = ref.check_greedy(greedy, q.shape[-1], tuple(q.shape[:-1]))
    if v.backend_for(backend, q, g) == "torch":
        return ref._subspace_utilities(q, g)
    lead, s, n, k = _agent_dims(q)
    out = _core.subspace_utilities(_np(q, (s, n, k)), _np(g, (s, n)))
    return _unflatten(out, lead)  # (..., n, K, n)


def subspace_mask(greedy: torch.Tensor, avail_actions: Optional[torch.Tensor] = None, dedup: bool = False, *,
                  n_actions: Optional[int] = None, backend: str = "auto") -> torch.Tensor:
    """Which entries of the greedy subspace count in the softmax.

    Entry (a, k) counts iff action k is available to agent a, and, with `dedup=True`, it is not
    a later agent's copy of the greedy joint action (k == greedy[a] for a > 0). With
    `dedup=False` (the authors' released code) the greedy joint action counts n times, once per
    agent; with `dedup=True` once (the set union U_1 ∪ ... ∪ U_n of Algorithm 1).

    Args:
        greedy: int64 (..., n).
        avail_actions: (..., n, K) bool, or None (then give K as `n_actions`).
        dedup: count the greedy joint action once.
        n_actions: K, an integer >= 1 (a float or bool is a TypeError), when avail_actions is None.
    Returns:
        bool (..., n, K).
    """
    k = ref._mask_actions(avail_actions, n_actions)
    g = ref.check_greedy(greedy, k)
    ref.check_mask_size(g, k)
    avail = ref._mask_avail(avail_actions, g, k)
    if v.backend_for(backend, *[t for t in (g, avail) if t is not None]) == "torch":
        return ref._subspace_mask(g, k, avail, bool(dedup))
    lead, n = tuple(g.shape[:-1]), g.shape[-1]
    s = _states(lead)
    out = _core.subspace_mask(_np(g, (s, n)), k, _np_flags(avail, (s, n, k)), bool(dedup))
    return _unflatten(out, lead)  # (..., n, K)


# --------------------------------------------------------------------------------------------
# Softmax and fused targets


def softmax_value(logits: torch.Tensor, values: torch.Tensor, beta: float, mask: Optional[torch.Tensor] = None, *,
                  backend: str = "auto") -> torch.Tensor:
    """Softmax-weighted mean over the last axis (Eq. 19 with precomputed Q_tot):

        out[...] = sum_j exp(beta·l_j - m) v_j / sum_j exp(beta·l_j - m),  m = max_j beta·l_j,

    over the entries with mask[..., j] True. Logits from the current network and values from the
    target network give the double estimator of the paper.

    Args:
        logits, values: (..., M) float32/float64, same shape and dtype.
        beta: inverse temperature, finite and >= 0 (0: plain mean; large: the max). Computed as
            exp(beta·(l - max l)), so any beta finite in the dtype is safe, even where beta·l
            overflows (the result is then the mean value at the largest logits).
        mask: (..., M) bool or None; every row needs one True entry.
    Returns:
        (...), the input dtype.
    """
    lg, vs, b, mk = ref.check_softmax_args(logits, values, beta, mask, each_row=False)
    if v.backend_for(backend, *[t for t in (lg, vs, mk) if t is not None]) == "torch":
        ref.check_mask_rows(mk)
        return ref._softmax_value(lg, vs, b, mk)
    lead, m = tuple(lg.shape[:-1]), lg.shape[-1]
    r = _states(lead)
    out = _kernel_call(lambda: _core.softmax_value(_np(lg, (r, m)), _np(vs, (r, m)), b, _np_flags(mk, (r, m))),
                       lambda: ref.check_mask_rows(mk))
    return _unflatten(out, lead)  # (...)


def qmix_subspace_target(agent_qs: torch.Tensor, target_agent_qs: torch.Tensor, mix: QMixWeights, target_mix: QMixWeights,
                         beta: float, *, avail_actions: Optional[torch.Tensor] = None, dedup: bool = False,
                         mask: Optional[torch.Tensor] = None, keepdim: bool = False,
                         backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The RES target of QMIX: Eq. 19 over the greedy subspace, with double estimators.

        g = greedy_actions(agent_qs, avail_actions)
        target = sum_{(a,k) counted} softmax(beta·Q_tot(mix; u_ak))·Q_tot(target_mix; u_ak)

    where u_ak is the joint action (k for agent a, g for every other agent), the logits use
    `agent_qs` and the values `target_agent_qs`, and "counted" is `subspace_mask(g, avail_actions,
    dedup)`. Passing the target tensors twice gives the single-estimator variant. The Rust kernel
    uses the rank-one structure h(u_ak) = h(g) + (q_ak - q_a,g_a)·w1[a] and never builds the
    (n, K, n) joint actions.

    Args:
        agent_qs, target_agent_qs: (..., n, K) float32/float64 (current / target network).
        mix, target_mix: QMixWeights with leading shape (...), see `QMixWeights`.
        beta: inverse temperature, finite and >= 0 (the paper: 0.05 in MPE, 5 in SMAC).
        avail_actions: (..., n, K) bool or None.
        dedup: count the greedy joint action once instead of n times.
        mask: (...) or (..., 1) bool/integer/float (PyMARL's mask), nonzero = a real state, or
            None (every state real). A padded state (mask 0) is computed as if every action
            were available (so PyMARL's zero-padded avail_actions rows are no error), its value
            is returned as 0 and its greedy entry is the plain argmax. A real state still needs
            an available action for every agent.
        keepdim: return values (..., 1) (PyMARL's (B, T, 1)) instead of (...).
        backend: "auto" (Rust on CPU, reference on CUDA), "rust" or "torch".
    Returns:
        (values (...) or (..., 1), greedy int64 (..., n)).
    """
    q, tq, m, tm, b, avail = ref.check_subspace_args(agent_qs, target_agent_qs, mix, target_mix, beta, avail_actions,
                                                     each_agent=False)
    real = ref.check_state_mask(mask, tuple(q.shape[:-2]))  # (...) or None
    avail = ref.unpad_avail(avail, real)
    tensors = [q, tq, *m, *tm] + [t for t in (avail, real) if t is not None]
    if v.backend_for(backend, *tensors) == "torch":
        v.check_each_agent_has_action(avail)
        values, greedy = ref._qmix_subspace_target(q, tq, m, tm, b, avail, bool(dedup))
        return ref.finish_values(values, real, bool(keepdim)), greedy
    lead, s, n, k = _agent_dims(q)
    values, greedy = _kernel_call(lambda: _core.qmix_subspace_target(
        _np(q, (s, n, k)), _np(tq, (s, n, k)), _mix_np(m, s, n), _mix_np(tm, s, n), b, _np_flags(avail, (s, n, k)), bool(dedup)),
        lambda: v.check_each_agent_has_action(avail))
    return ref.finish_values(_unflatten(values, lead), real, bool(keepdim)), _unflatten(greedy, lead)


def vdn_subspace_target(agent_qs: torch.Tensor, target_agent_qs: torch.Tensor, beta: float, *,
                        avail_actions: Optional[torch.Tensor] = None, dedup: bool = False,
                        mask: Optional[torch.Tensor] = None, keepdim: bool = False,
                        backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The RES target of VDN (Q_tot = sum of utilities): Eq. 19 over the greedy subspace.

    Logit of entry (a, k) = sum_b q[b, g_b] + q[a, k] - q[a, g_a] on `agent_qs`, value the same on
    `target_agent_qs`, at the greedy actions g of `agent_qs`. Shapes, `mask` (padded states give
    0) and `keepdim` as `qmix_subspace_target`.

    Returns:
        (values (...) or (..., 1), greedy int64 (..., n)).
    """
    q, tq, _, _, b, avail = ref.check_subspace_args(agent_qs, target_agent_qs, None, None, beta, avail_actions, each_agent=False)
    real = ref.check_state_mask(mask, tuple(q.shape[:-2]))  # (...) or None
    avail = ref.unpad_avail(avail, real)
    if v.backend_for(backend, *[t for t in (q, tq, avail, real) if t is not None]) == "torch":
        v.check_each_agent_has_action(avail)
        values, greedy = ref._vdn_subspace_target(q, tq, b, avail, bool(dedup))
        return ref.finish_values(values, real, bool(keepdim)), greedy
    lead, s, n, k = _agent_dims(q)
    values, greedy = _kernel_call(lambda: _core.vdn_subspace_target(
        _np(q, (s, n, k)), _np(tq, (s, n, k)), b, _np_flags(avail, (s, n, k)), bool(dedup)),
        lambda: v.check_each_agent_has_action(avail))
    return ref.finish_values(_unflatten(values, lead), real, bool(keepdim)), _unflatten(greedy, lead)


def full_space_target(agent_qs: torch.Tensor, target_agent_qs: torch.Tensor, mix: QMixWeights, target_mix: QMixWeights,
                      beta: float, *, max_joint_actions: int = 65536, backend: str = "auto") -> torch.Tensor:
    """Softmax over the whole joint action space U (K**n joint actions), double estimators:

        target = sum_{u in U} softmax_u(beta·Q_tot(mix; agent_qs, u))·Q_tot(target_mix; target_agent_qs, u)

    For small problems, ablations, and the approximation gap of Theorem 1 (appendix B.1).

    Args:
        as `qmix_subspace_target` (no avail_actions); max_joint_actions: refuse K**n above it
        (ValueError). The limit is per state: the batch adds time, not memory (the Rust kernel
        streams 512 joint actions at a time per state; the torch backend evaluates the states
        in chunks of about `reference.FULL_SPACE_CHUNK_ELEMENTS` elements).
    Returns:
        (...), the input dtype.
    """
    q, tq, m, tm, b, _ = ref.check_subspace_args(agent_qs, target_agent_qs, mix, target_mix, beta, None)
    joint = ref.check_joint_actions(q, max_joint_actions)
    if v.backend_for(backend, q, tq, *m, *tm) == "torch":
        return ref._full_space_target(q, tq, m, tm, b)
    lead, s, n, k = _agent_dims(q)
    out = _core.full_space_target(_np(q, (s, n, k)), _np(tq, (s, n, k)), _mix_np(m, s, n), _mix_np(tm, s, n), b, joint)
    return _unflatten(out, lead)  # (...)


# --------------------------------------------------------------------------------------------
# Returns


def discounted_returns(rewards: torch.Tensor, mask: torch.Tensor, gamma: float, *, backend: str = "auto") -> torch.Tensor:
    """Discounted Monte-Carlo return R_t of the RES regularizer lambda·(Q_tot - R_t)^2:

        R_t = sum_{j >= 0} gamma^j r_(t+j), over the steps up to the first step whose mask is 0;
        R_t = 0 where mask_t = 0.

    Args:
        rewards: (B, T) or (B, T, 1) float32/float64 (batch dim 0, time dim 1, as PyMARL).
        mask: same shape, bool or float (PyMARL's filled mask).
        gamma: discount in [0, 1].
    Returns:
        rewards' shape and dtype.
    """
    r, m = v.time_major_pair(rewards, mask, ("rewards", "mask"))
    g = v.check_unit(gamma, "gamma")
    if v.backend_for(backend, r, m) == "torch":
        return ref._discounted_returns(r, m, g).reshape(rewards.shape)
    out = _core.discounted_returns(_np(r, tuple(r.shape)), _np(m, tuple(r.shape)), g)  # (B, T)
    return torch.from_numpy(out.reshape(rewards.shape))  # PyMARL's (B, T, 1) kept


def td_lambda_targets(rewards: torch.Tensor, terminated: torch.Tensor, mask: torch.Tensor, target_qs: torch.Tensor,
                      gamma: float, td_lambda: float, *, backend: str = "auto") -> torch.Tensor:
    """PyMARL's `build_td_lambda_targets`, same numbers (its last-step handling included):

        ret_(T-1) = target_qs_(T-1)·(1 - sum_t terminated_t)
        ret_t = lambda·gamma·ret_(t+1) + mask_t·(r_t + (1 - lambda)·gamma·target_qs_(t+1)·(1 - terminated_t))

    Args:
        rewards, terminated, mask: (B, T-1, 1) or (B, T-1).
        target_qs: (B, T, A) or (B, T).
        gamma, td_lambda: in [0, 1].
    Returns:
        (B, T-1, A) (or (B, T-1) for 2-D target_qs), rewards' dtype.
    """
    r, d, m, q, g, lam = ref.check_td_lambda_args(rewards, terminated, mask, target_qs, gamma, td_lambda)
    if v.backend_for(backend, r, d, m, q) == "torch":
        out = ref._td_lambda_targets(*ref.td_lambda_as_pymarl(r, d, m, q), g, lam)
        return out if q.dim() == 3 else out.squeeze(-1)
    b, steps = r.shape[:2]
    width = q.shape[2] if q.dim() == 3 else 1
    out = _core.td_lambda_targets(_np(r, (b, steps)), _np(d, (b, steps)), _np(m, (b, steps)), _np(q, (b, steps + 1, width)), g, lam)
    return torch.from_numpy(out if q.dim() == 3 else out.reshape(b, steps))  # (B, T-1, A), or A = 1 dropped


def lambda_returns(rewards: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor, mask: torch.Tensor,
                   gamma: float, td_lambda: float, *, backend: str = "auto") -> torch.Tensor:
    """Truncation-aware lambda-returns:

        G_t = r_t + gamma·(1 - d_t)·((1 - lambda)·V_(t+1) + lambda·G_(t+1)),

    with V_(t+1) = next_values_t, and G_(t+1) := V_(t+1) at the last valid step of an episode
    (mask_(t+1) = 0 or t = T-1): an episode cut by the time limit bootstraps from V instead of
    being treated as terminal. G_t = 0 where mask_t = 0.

    Args:
        rewards, next_values, terminated, mask: (B, T) or (B, T, 1), same shape.
        gamma, td_lambda: in [0, 1].
    Returns:
        rewards' shape and dtype.
    """
    r, nv, d, m, g, lam = ref.check_lambda_returns_args(rewards, next_values, terminated, mask, gamma, td_lambda)
    if v.backend_for(backend, r, nv, d, m) == "torch":
        return ref._lambda_returns(r, nv, d, m, g, lam).reshape(rewards.shape)
    shape = tuple(r.shape)
    out = _core.lambda_returns(_np(r, shape), _np(nv, shape), _np(d, shape), _np(m, shape), g, lam)
    return torch.from_numpy(out.reshape(rewards.shape))  # (B, T) or PyMARL's (B, T, 1)


# --------------------------------------------------------------------------------------------
# GRU over whole sequences (the DRQN agent's recurrence)


def gru_sequence(inputs: torch.Tensor, h0: torch.Tensor, weight_ih: torch.Tensor, weight_hh: torch.Tensor,
                 bias_ih: torch.Tensor, bias_hh: torch.Tensor, *, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """A one-layer GRU over whole sequences, differentiable: `torch.nn.GRU(batch_first=True)`'s
    function, with the step-by-step recurrence and its backward (BPTT) in Rust.

        gi_t = x_t·W_ih^T + b_ih,   gh_t = h_(t-1)·W_hh^T + b_hh      (gate order r | z | n)
        r_t = sigmoid(gi_t[r] + gh_t[r]),   z_t = sigmoid(gi_t[z] + gh_t[z])
        n_t = tanh(gi_t[n] + r_t ⊙ gh_t[n]),   h_t = (1 - z_t) ⊙ n_t + z_t ⊙ h_(t-1)

    Unlike the other operators this one builds an autograd graph: gradients reach all six
    arguments, first order only (differentiating the gradients again, create_graph=True, raises
    RuntimeError; backend="torch" has every order). The input projection and the weight
    gradients are one torch matmul over all steps; the Rust kernel runs the T sequential steps,
    blocks of rows in parallel, without torch's per-step operator and autograd overhead.

    Args:
        inputs: (N, T, I) float32/float64, N independent sequences (e.g. N = B·n agents).
        h0: (N, H) initial hidden state.
        weight_ih: (3H, I), weight_hh: (3H, H), bias_ih: (3H,), bias_hh: (3H,): as
            `nn.GRU`'s `weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`.
    Returns:
        out (N, T, H) = h_1..h_T, and h_T (N, H) (h0 when T = 0), inputs' dtype.
    """
    args = ref.check_gru_args(inputs, h0, weight_ih, weight_hh, bias_ih, bias_hh)
    if v.backend_for(backend, *args) == "torch":
        return ref._gru_sequence(*args)
    x, h, w_ih, w_hh, b_ih, b_hh = args
    gi = torch.nn.functional.linear(x, w_ih, b_ih)  # (N, T, 3H)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (gi, h, w_hh, b_hh)):
        return _GRURecurrence.apply(gi, h, w_hh, b_hh)
    # No graph to build (rollouts, target networks): the kernel without autograd.Function's
    # bookkeeping, which costs ~3x the kernel itself at rollout size (24 rows, one step).
    return _gru_recurrence(gi.detach(), h.detach(), w_hh.detach(), b_hh.detach(), save=False)[:2]


def _first_order_only(name: str) -> None:
    """Raises in the backward of `name`'s autograd.Function when autograd differentiates through
    it (create_graph=True turns grad mode on inside backward). The native backward builds no
    graph, so a second derivative would silently leave out the recurrence's terms."""
    if torch.is_grad_enabled():
        raise RuntimeError(f"{name} is first-order only: its native backward cannot be differentiated again "
                           "(create_graph=True, e.g. for a second derivative); use backend='torch' for that")


def _last_hidden(out: torch.Tensor, h0: torch.Tensor) -> torch.Tensor:
    """h_T (N, H) with its own storage: out[:, -1], or h0 when T = 0."""
    return out[:, -1].clone() if out.shape[1] else h0.detach().clone()


def _gru_recurrence(gi: torch.Tensor, h0: torch.Tensor, weight_hh: torch.Tensor, bias_hh: torch.Tensor,
                    save: bool) -> tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
    """The Rust forward of the recurrence on detached tensors: (out (N, T, H), h_T (N, H), gates
    (N, T, 4H) if ``save`` else None). h_T has its own storage."""
    n, steps, hid = gi.shape[0], gi.shape[1], h0.shape[1]
    out, saved = _core.gru_forward(_np(gi, (n, steps, 3 * hid)), _np(h0, (n, hid)), _np(weight_hh, (3 * hid, hid)),
                                   _np(bias_hh, (3 * hid,)), save)
    out = torch.from_numpy(out)  # (N, T, H)
    return out, _last_hidden(out, h0), (torch.from_numpy(saved) if save else None)  # saved (N, T, 4H)


class _GRURecurrence(torch.autograd.Function):
    """The recurrence of `gru_sequence` from gi = x·W_ih^T + b_ih: (gi, h0, W_hh, b_hh) -> (out, h_T)."""

    @staticmethod
    def forward(ctx, gi, h0, weight_hh, bias_hh):
        h0, weight_hh = h0.detach(), weight_hh.detach()
        save = any(ctx.needs_input_grad)
        out, h_last, saved = _gru_recurrence(gi.detach(), h0, weight_hh, bias_hh.detach(), save)
        if save:
            ctx.save_for_backward(h0, weight_hh, out, saved)
        return out, h_last

    @staticmethod
    def backward(ctx, dout, dh_last):
        _first_order_only("gru_sequence")
        h0, weight_hh, out, saved = ctx.saved_tensors
        n, steps, hid = out.shape
        dout = torch.zeros_like(out) if dout is None else dout
        dh_last = torch.zeros_like(h0) if dh_last is None else dh_last
        dgi, dgh, dh0 = _core.gru_backward(_np(dout, (n, steps, hid)), _np(dh_last, (n, hid)), _np(h0, (n, hid)),
                                           _np(out, (n, steps, hid)), _np(saved, (n, steps, 4 * hid)),
                                           _np(weight_hh, (3 * hid, hid)))
        dgi, dgh = torch.from_numpy(dgi), torch.from_numpy(dgh)  # (N, T, 3H), (N·T, 3H)
        h_prev = torch.cat([h0.unsqueeze(1), out[:, :-1]], dim=1)[:, :steps].reshape(n * steps, hid)  # (N·T, H): h_0..h_(T-1)
        d_weight_hh = dgh.t() @ h_prev  # (3H, H) = sum_t dgh_t^T h_(t-1)
        d_bias_hh = dgh.sum(dim=0)  # (3H,)
        return dgi, torch.from_numpy(dh0), d_weight_hh, d_bias_hh


def drqn_sequence(inputs: torch.Tensor, h0: torch.Tensor, fc1_weight: torch.Tensor, fc1_bias: torch.Tensor,
                  weight_ih: torch.Tensor, bias_ih: torch.Tensor, weight_hh: torch.Tensor, bias_hh: torch.Tensor,
                  fc2_weight: torch.Tensor, fc2_bias: torch.Tensor, *,
                  backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """PyMARL's DRQN agent (``RNNAgent``: fc -> ReLU -> GRU -> fc) over whole sequences,
    differentiable, forward and backward one native call each: the learner's pass over a batch.

        a_t = relu(x_t·W_1^T + b_1)                  (N, T, H)
        h_t = GRU cell(a_t·W_ih^T + b_ih, h_(t-1))    (N, T, H)   (the equations of `gru_sequence`)
        q_t = h_t·W_2^T + b_2                        (N, T, K)

    Gradients reach all ten arguments, first order only (create_graph=True raises RuntimeError,
    as for `gru_sequence`). Through torch the backward of this network is ~20 operators and
    autograd nodes around the recurrence, each a pass over an (N·T, 3H) array in memory; the
    kernel runs it per block of 32 sequences on buffers of the block's size, summing the weight
    gradients block by block in a fixed order (the same bits on any thread count). Its float32
    results agree with the torch layers to rounding (~1e-6).

    Args:
        inputs: (N, T, I) float32/float64, N independent sequences (e.g. B·n agents), T steps.
        h0: (N, H) initial hidden state.
        fc1_weight (H, I), fc1_bias (H,), weight_ih (3H, H), bias_ih (3H,), weight_hh (3H, H),
        bias_hh (3H,), fc2_weight (K, H), fc2_bias (K,): as ``nn.Linear`` / ``nn.GRU`` store them.
    Returns:
        q (N, T, K) and h_T (N, H) (h0 when T = 0), inputs' dtype.
    """
    args = ref.check_drqn_args(inputs, h0, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh,
                               fc2_weight, fc2_bias, sequence=True)
    if v.backend_for(backend, *args) == "torch":
        return ref._drqn_sequence(*args)
    if torch.is_grad_enabled() and any(t.requires_grad for t in args):
        return _DrqnSequence.apply(*args)
    q, out, _, _ = _drqn_sequence_forward([t.detach() for t in args], save=False)
    return q, _last_hidden(out, args[1])


def _drqn_sequence_forward(args: list[torch.Tensor], save: bool):
    """The native forward on detached tensors: (q (N, T, K), out (N, T, H), activations (N, T, H)
    and gates (N, T, 4H) if ``save`` else None)."""
    x, h0, params = args[0], args[1], args[2:]
    n, steps, width = x.shape
    hid = h0.shape[1]
    arrays = [_np(x, (n, steps, width)), _np(h0, (n, hid))] + [_np(p, tuple(p.shape)) for p in params]
    q, out, act, gates = _core.drqn_sequence_forward(*arrays, save=save)
    saved = (torch.from_numpy(act), torch.from_numpy(gates)) if save else (None, None)
    return torch.from_numpy(q), torch.from_numpy(out), *saved


class _DrqnSequence(torch.autograd.Function):
    """`drqn_sequence` with its native backward: (inputs, h0, 8 parameters) -> (q, h_T)."""

    @staticmethod
    def forward(ctx, *args):
        detached = [t.detach() for t in args]
        q, out, act, gates = _drqn_sequence_forward(detached, save=True)
        ctx.save_for_backward(*detached, act, out, gates)
        return q, _last_hidden(out, args[1])

    @staticmethod
    def backward(ctx, dq, dh_last):
        _first_order_only("drqn_sequence")
        *args, act, out, gates = ctx.saved_tensors
        x, h0, params = args[0], args[1], args[2:]
        n, steps, width = x.shape
        hid, k = h0.shape[1], params[6].shape[0]
        dq = torch.zeros(n, steps, k, dtype=x.dtype) if dq is None else dq
        dh_last = torch.zeros_like(h0) if dh_last is None else dh_last
        dx, dh0, grads = _core.drqn_sequence_backward(
            _np(dq, (n, steps, k)), _np(dh_last, (n, hid)), _np(x, (n, steps, width)), _np(h0, (n, hid)),
            *(_np(p, tuple(p.shape)) for p in params), activations=_np(act, (n, steps, hid)),
            out=_np(out, (n, steps, hid)), gates=_np(gates, (n, steps, 4 * hid)), input_grad=bool(ctx.needs_input_grad[0]))
        # grads: one array per parameter, of its shape, in the parameters' order
        return (None if dx is None else torch.from_numpy(dx), torch.from_numpy(dh0), *map(torch.from_numpy, grads))


def drqn_step(inputs: torch.Tensor | np.ndarray, hidden: torch.Tensor | np.ndarray,
              fc1_weight: torch.Tensor | np.ndarray, fc1_bias: torch.Tensor | np.ndarray,
              weight_ih: torch.Tensor | np.ndarray, bias_ih: torch.Tensor | np.ndarray,
              weight_hh: torch.Tensor | np.ndarray, bias_hh: torch.Tensor | np.ndarray,
              fc2_weight: torch.Tensor | np.ndarray, fc2_bias: torch.Tensor | np.ndarray, *,
              backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor] | tuple[np.ndarray, np.ndarray]:
    """One acting step of PyMARL's DRQN agent (``RNNAgent``: fc -> ReLU -> GRU cell -> fc) for M
    agents at once, in one native call; no gradient (rollouts; train with `gru_sequence`).

        a  = relu(x·W_1^T + b_1)               (M, H)
        h' = GRU cell(a·W_ih^T + b_ih, h)       (M, H)   (the equations of `gru_sequence`)
        q  = h'·W_2^T + b_2                     (M, K)

    A rollout step runs a few dozen rows (N environments x n agents), where the same network
    through torch costs ~10 operator calls of fixed overhead; this is one. Its float32 results
    agree with the torch path to rounding (~1e-6), not bit for bit (another matmul order).

    Args (all torch tensors, or all numpy arrays: then the results are numpy arrays too, and
    the call skips the tensor conversions, ~30 µs of a rollout step; see `nn.DrqnActor`; a
    non-contiguous array is copied, as a tensor is):
        inputs: (M, I) float32/float64, e.g. RNNAgent.build_inputs(...) reshaped to rows.
        hidden: (M, H) the recurrent state.
        fc1_weight (H, I), fc1_bias (H,), weight_ih (3H, H), bias_ih (3H,), weight_hh (3H, H),
        bias_hh (3H,), fc2_weight (K, H), fc2_bias (K,): as ``nn.Linear`` / ``nn.GRU`` store them.
    Returns:
        q (M, K) and the next hidden state h' (M, H), inputs' dtype, without autograd history.
    """
    tensors = (inputs, hidden, fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias)
    if backend != "torch" and all(isinstance(t, np.ndarray) for t in tensors):
        return _drqn_step_numpy(tensors)
    if backend == "torch" or not all(isinstance(t, torch.Tensor) and t.is_cpu for t in tensors):
        args = ref.check_drqn_args(*tensors)
        if v.backend_for(backend, *args) == "torch":
            with torch.no_grad():
                return ref._drqn_step(*args)
    # The native module checks every array itself (dtype, dimensions, shapes, naming the argument):
    # at rollout size the ten Python-side checks would cost twice the kernel.
    q, h_next = _core.drqn_step(*[_np(t.detach(), tuple(t.shape)) for t in tensors])
    return torch.from_numpy(q), torch.from_numpy(h_next)  # (M, K), (M, H)


def _drqn_step_numpy(arrays: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """numpy in, numpy out (a rollout's arrays): straight to the native module, which checks
    dtype, dimensions and shapes of each array, naming the argument. A non-contiguous array (a
    slice, a transpose) is copied, as a tensor is; the native module refuses one, so the copy
    is made only then and costs a rollout's contiguous arrays nothing."""
    try:
        return _core.drqn_step(*arrays)  # (M, K), (M, H)
    except ValueError:
        if all(a.flags.c_contiguous for a in arrays):
            raise
    return _core.drqn_step(*(a if a.flags.c_contiguous else a.copy(order="C") for a in arrays))
