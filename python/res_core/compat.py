"""Adapters for PyMARL-family code (PyMARL, EPyMARL, pymarl2, the RES authors' learner).

The RES authors' learner computes the softmax target with a Python loop over agents and
actions, calling the whole mixer (hypernetworks included) for every joint action of the greedy
subspace. `res_qmix_target` (and `res_vdn_target` for VDN) replaces that loop in one line: it
takes what the learner holds, unsliced, runs the hypernetworks once per network and the subspace
in the fused kernel, and returns `target_max_qvals` shaped as PyMARL's rewards, (B, T-1, 1).

Inside the authors' `if self.args.res:` (PyMARL layout, `target_mac_out` already [:, 1:]):

    target_max_qvals = res_qmix_target(
        mac_out, target_mac_out, self.mixer, self.target_mixer, batch["state"],
        batch["avail_actions"], self.args.res_beta, mask=mask, unavailable="authors")

In pymarl2's `nq_learner` (`target_mac_out` keeps all T steps) pass `layout="pymarl2"`.

Time alignment (both layouts): entry t of the result is the RES value of the *next* state
s_(t+1), computed from mac_out[:, t+1], target_mac_out at step t+1, states[:, t+1] and
avail_actions[:, t+1]; `mask[:, t]` (PyMARL's (B, T-1, 1) transition mask) says whether
transition t is real.

Unavailable actions (`unavailable=`):
  * "exclude" (default, Algorithm 1 of the paper): the greedy actions are taken over available
    actions, and only the joint actions that change an agent's action to an *available* one
    enter the softmax.
  * "authors": the RES authors' released loop, exactly: unavailable utilities are set to
    -9999999 (in both networks' utilities; writing them yourself beforehand changes nothing),
    the greedy action is the argmax of those, and all n·K joint actions of the subspace enter
    the softmax, the ones with an unavailable action at their -9999999 utility passed through the
    mixers (so they get softmax weight through Q_tot).
  Both count the greedy joint action once per agent (n times), as the authors' loop does.

Padding: a step is padding where `mask` is 0, or, with `mask=None`, where some agent has no
available action (PyMARL zero-pads avail_actions after an episode ends). Padding steps return
0 and are never an error. A real step (mask 1) with an agent that has no available action raises
ValueError naming the batch index.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from . import _validate as v
from . import ops
from . import reference as ref
from ._validate import QMixWeights

__all__ = ["pymarl_qmix_weights", "res_qmix_target", "res_vdn_target", "LAYOUTS", "UNAVAILABLE", "AUTHORS_UNAVAILABLE_Q"]

LAYOUTS = ("pymarl", "pymarl2")
"""`layout=`: "pymarl" (PyMARL, the RES authors): target_mac_out is (B, T-1, n, K), already
[:, 1:]; "pymarl2" (pymarl2's nq_learner): target_mac_out is (B, T, n, K)."""

UNAVAILABLE = ("exclude", "authors")
"""`unavailable=`: "exclude" (Algorithm 1) or "authors" (the released loop, see the module doc)."""

AUTHORS_UNAVAILABLE_Q = -9999999.0
"""The utility PyMARL and the RES authors write into unavailable actions."""

# Module names of the two mixer families: Q_tot = elu(q·W1(s) + b1(s))·w2(s) + b2(s).
_QMIXER = ("hyper_w_1", "hyper_b_1", "hyper_w_final", "V")  # PyMARL QMixer, pymarl2 qmix.QMixer
_NMIX = ("hyper_w1", "hyper_b1", "hyper_w2", "hyper_b2")  # pymarl2 nmix.Mixer


def _is_family(mixer: nn.Module, names: tuple) -> bool:
    return all(isinstance(mixer._modules.get(m), nn.Module) for m in names)


def _monotone_flag(mixer: nn.Module, abs_weights: Optional[bool]) -> bool:
    """Whether the mixer makes its weights non-negative: its own `abs` attribute (pymarl2's
    mixers), else True (PyMARL's QMixer always takes |.|); an explicit `abs_weights` must agree.
    `abs` is read as the mixer's forward reads `self.abs`: instance, class attribute or property."""
    if abs_weights is not None and not isinstance(abs_weights, bool):
        raise TypeError(f"abs_weights: expected True, False or None, got {abs_weights!r}")
    missing = object()
    own = getattr(mixer, "abs", missing)
    if own is not missing:
        if not isinstance(own, bool):
            raise TypeError(f"mixer.abs: expected a bool, got {own!r}")
        if abs_weights is not None and abs_weights != own:
            raise ValueError(f"abs_weights={abs_weights} contradicts the mixer's own abs={own}; leave abs_weights=None to read it")
        return own
    return True if abs_weights is None else abs_weights


def pymarl_qmix_weights(mixer: nn.Module, states: torch.Tensor, *, abs_weights: Optional[bool] = None) -> QMixWeights:
    """Per-state mixing weights of a PyMARL-family QMIX mixer, for the fused res_core kernels.

    Two module layouts are read; both compute Q_tot = elu(q·W1(s) + b1(s))·w2(s) + b2(s):
      * PyMARL's `QMixer` and pymarl2's `qmix.QMixer`: `hyper_w_1` (state -> n·E, one or two
        layers), `hyper_b_1` (state -> E), `hyper_w_final` (state -> E), `V` (state -> 1).
      * pymarl2's `nmix.Mixer`: `hyper_w1`, `hyper_b1`, `hyper_w2`, `hyper_b2`, same roles.
    Monotonicity is read from the mixer: its `abs` attribute if it has one (pymarl2's mixers; an
    instance or class attribute, or a property; PyMARL's QMixer always takes |.|), and the
    positive map is the mixer's own `pos_func` (pymarl2's `qmix_pos_func`: abs, softplus or
    quadratic) if it defines one, else |.|.

    Args:
        mixer: the mixer (current or target network).
        states: (..., state_dim) float32/float64, e.g. PyMARL's batch["state"][:, 1:] (B, T, S).
        abs_weights: None (read from the mixer), or an explicit True/False for a mixer without an
            `abs` attribute; a value contradicting the mixer's own `abs` is refused.
    Returns:
        QMixWeights with w1 (..., n, E), b1 (..., E), w2 (..., E), b2 (...), computed without grad.
    """
    if not isinstance(mixer, nn.Module):
        raise TypeError(f"mixer: expected a PyMARL-style QMixer (nn.Module), got {type(mixer).__name__}")
    if _is_family(mixer, _QMIXER):
        names = _QMIXER
    elif _is_family(mixer, _NMIX):
        names = _NMIX
    else:
        raise TypeError(f"mixer: expected a PyMARL-style QMixer with modules {_QMIXER} or a pymarl2 nmix.Mixer with modules "
                        f"{_NMIX}, got {type(mixer).__name__} with modules {list(mixer._modules)}")
    monotone = _monotone_flag(mixer, abs_weights)
    positive = mixer.pos_func if hasattr(mixer, "pos_func") and callable(mixer.pos_func) else torch.abs
    if not isinstance(states, torch.Tensor) or not states.is_floating_point():
        raise TypeError(f"states: expected a float tensor (..., state_dim), got {type(states).__name__}")
    hyper_w1, hyper_b1, hyper_w2, hyper_b2 = (mixer._modules[m] for m in names)
    lead = tuple(states.shape[:-1])
    flat = states.reshape(-1, states.shape[-1])  # (S, state_dim)
    with torch.no_grad():
        b1 = hyper_b1(flat)  # (S, E)
        embed = b1.shape[-1]
        w1 = hyper_w1(flat)  # (S, n·E)
        if w1.shape[-1] % embed:
            raise ValueError(f"mixer: {names[0]} gives {w1.shape[-1]} outputs, not a multiple of the embedding size {embed}")
        n = w1.shape[-1] // embed
        w2 = hyper_w2(flat)  # (S, E)
        b2 = hyper_b2(flat)  # (S, 1)
        if monotone:
            w1, w2 = positive(w1), positive(w2)
    return QMixWeights(
        w1.reshape(*lead, n, embed),  # (..., n, E)
        b1.reshape(*lead, embed),  # (..., E)
        w2.reshape(*lead, embed),  # (..., E)
        b2.reshape(lead),  # (...)
    )


# --------------------------------------------------------------------------------------------
# The one-line targets


@dataclass(frozen=True)
class _NextStep:
    """The learner's tensors at the next states s_(t+1), t = 0..T-2, ready for the kernels."""

    agent_qs: torch.Tensor  # (B, T-1, n, K) current network
    target_agent_qs: torch.Tensor  # (B, T-1, n, K) target network
    avail: Optional[torch.Tensor]  # (B, T-1, n, K) bool, None when the caller passed None
    real: Optional[torch.Tensor]  # (B, T-1) bool, None when every step is real
    unavailable: str


def _choice(value: object, name: str, allowed: tuple) -> str:
    if value not in allowed:
        raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
    return str(value)


def _next_step(mac_out, target_mac_out, avail_actions, mask, layout, unavailable) -> _NextStep:
    layout = _choice(layout, "layout", LAYOUTS)
    unavailable = _choice(unavailable, "unavailable", UNAVAILABLE)
    q = v.float_tensor(mac_out, "mac_out")
    if q.dim() != 4 or q.shape[1] < 2 or q.shape[2] == 0 or q.shape[3] == 0:
        raise ValueError(f"mac_out: expected shape (B, T, n, K) with T >= 2 and n, K >= 1, got {v.shape_str(q)}")
    b, t, n, k = q.shape
    tq = v.float_tensor(target_mac_out, "target_mac_out", q.dtype)
    full, sliced = (b, t, n, k), (b, t - 1, n, k)
    want, other = (sliced, "pymarl2") if layout == "pymarl" else (full, "pymarl")
    if tuple(tq.shape) != want:
        hint = ""
        if tuple(tq.shape) == (sliced if layout == "pymarl2" else full):
            hint = f"; that is the layout={other!r} shape"
        what = "(B, T-1, n, K), PyMARL's target_mac_out already [:, 1:]" if layout == "pymarl" else "(B, T, n, K), all T steps"
        raise ValueError(f"target_mac_out: expected {what} = {want} in layout={layout!r} (mac_out {v.shape_str(q)}), "
                         f"got {v.shape_str(tq)}{hint}")
    if layout == "pymarl2":
        tq = tq[:, 1:]  # (B, T-1, n, K)
    real = ref.check_state_mask(mask, (b, t - 1))  # (B, T-1)
    avail = None
    if avail_actions is not None:
        if not isinstance(avail_actions, torch.Tensor):
            raise TypeError(f"avail_actions: expected a torch.Tensor (B, T, n, K), got {type(avail_actions).__name__}")
        if tuple(avail_actions.shape) != full:
            raise ValueError(f"avail_actions: expected batch['avail_actions'] of shape (B, T, n, K) = {full} to match mac_out, "
                             f"got {v.shape_str(avail_actions)}")
        avail = v.avail_tensor(avail_actions[:, 1:], q[:, 1:], each_agent=False)  # (B, T-1, n, K)
    return _NextStep(q[:, 1:], tq, avail, real, unavailable)


def _real_steps(step: _NextStep) -> Optional[torch.Tensor]:
    """Which next states are real: the mask if given, else those where every agent has an
    available action (the rest is padding). None: all real."""
    if step.real is not None or step.avail is None:
        return step.real
    has_action = step.avail.any(dim=-1).all(dim=-1)  # (B, T-1)
    return None if bool(has_action.all()) else has_action


def _raise_on_real_step_without_action(step: _NextStep, real: Optional[torch.Tensor]) -> None:
    """ValueError naming the first real step (mask 1) where an agent has no available action."""
    if step.avail is None:
        return
    none = ~step.avail.any(dim=-1)  # (B, T-1, n)
    if real is not None:
        none &= real.unsqueeze(-1)
    if bool(none.any()):
        b, t, agent = torch.nonzero(none)[0].tolist()
        raise ValueError(f"avail_actions: agent {agent} has no available action at batch index ({b}, {t + 1}) of "
                         f"batch['avail_actions'], the next state of a real transition (mask[{b}, {t}] = 1); "
                         "padding steps need mask 0")


def _authors_utilities(step: _NextStep) -> tuple[torch.Tensor, torch.Tensor]:
    """Both networks' next-state utilities with -9999999 at unavailable actions (idempotent)."""
    if step.avail is None:
        return step.agent_qs, step.target_agent_qs
    unavailable = ~step.avail  # (B, T-1, n, K)
    return (step.agent_qs.masked_fill(unavailable, AUTHORS_UNAVAILABLE_Q),
            step.target_agent_qs.masked_fill(unavailable, AUTHORS_UNAVAILABLE_Q))


def _run(step: _NextStep, target) -> torch.Tensor:
    """Calls `target(agent_qs, target_agent_qs, avail_actions, mask)` under `step.unavailable`."""
    real = _real_steps(step)
    if step.unavailable == "authors":
        _raise_on_real_step_without_action(step, real)
        q, tq = _authors_utilities(step)
        values, _ = target(q, tq, None, real)
        return values
    try:
        values, _ = target(step.agent_qs, step.target_agent_qs, step.avail, real)
    except ValueError as err:
        if str(err).startswith("avail_actions:"):
            _raise_on_real_step_without_action(step, real)
        raise
    return values


def res_qmix_target(mac_out: torch.Tensor, target_mac_out: torch.Tensor, mixer: nn.Module, target_mixer: nn.Module,
                    states: torch.Tensor, avail_actions: Optional[torch.Tensor], beta: float, *, layout: str = "pymarl",
                    unavailable: str = "exclude", mask: Optional[torch.Tensor] = None, backend: str = "auto") -> torch.Tensor:
    """The RES target of QMIX for a PyMARL-family learner, in place of the authors' loop.

        target[b, t] = sum_{(a,k) counted} softmax_(a,k)(beta·Q_tot(mixer; u_ak | s_(t+1)))
                                             · Q_tot(target_mixer; u_ak | s_(t+1))

    Eq. 19 over the greedy subspace with double estimators: g = greedy actions of mac_out at
    s_(t+1), u_ak = (k for agent a, g for the others), logits from `mixer` on mac_out's
    utilities, values from `target_mixer` on target_mac_out's. Which (a, k) count and how
    unavailable actions enter: see `unavailable` and the module doc.

    Args:
        mac_out: (B, T, n, K) float32/float64, the current network's utilities over the whole
            batch (detached or not; it is read without grad).
        target_mac_out: the target network's utilities, (B, T-1, n, K) for layout="pymarl"
            (PyMARL's target_mac_out, stacked from step 1), (B, T, n, K) for "pymarl2".
        mixer, target_mixer: PyMARL's QMixer (hypernet_layers 1 or 2), pymarl2's qmix.QMixer or
            nmix.Mixer; `abs`/`qmix_pos_func` are read from them (`pymarl_qmix_weights`).
        states: batch["state"], (B, T, state_dim), the mixers' dtype.
        avail_actions: batch["avail_actions"], (B, T, n, K) bool/integer (nonzero = available),
            or None (every action available).
        beta: inverse temperature (PyMARL: self.args.res_beta), finite and >= 0.
        layout: "pymarl" or "pymarl2", see `LAYOUTS`.
        unavailable: "exclude" (Algorithm 1) or "authors" (the released loop), see `UNAVAILABLE`.
        mask: PyMARL's transition mask (B, T-1, 1) or (B, T-1), or None; 0 = padding (see the
            module doc: padding gives 0, a real step needs an action for every agent).
        backend: "auto" (Rust on CPU, PyTorch on CUDA), "rust" or "torch".
    Returns:
        target_max_qvals (B, T-1, 1), mac_out's dtype: the RES value of s_(t+1) at entry t.
    """
    step = _next_step(mac_out, target_mac_out, avail_actions, mask, layout, unavailable)
    b, t1 = step.agent_qs.shape[:2]
    if not isinstance(states, torch.Tensor) or states.dim() != 3 or tuple(states.shape[:2]) != (b, t1 + 1):
        got = v.shape_str(states) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"states: expected batch['state'] of shape (B, T, state_dim) = ({b}, {t1 + 1}, state_dim), got {got}")
    next_states = states[:, 1:]  # (B, T-1, state_dim)
    mix = pymarl_qmix_weights(mixer, next_states)  # leading (B, T-1)
    target_mix = pymarl_qmix_weights(target_mixer, next_states)
    return _run(step, lambda q, tq, avail, real: ops.qmix_subspace_target(
        q, tq, mix, target_mix, beta, avail_actions=avail, mask=real, keepdim=True, backend=backend))


def res_vdn_target(mac_out: torch.Tensor, target_mac_out: torch.Tensor, avail_actions: Optional[torch.Tensor], beta: float, *,
                   layout: str = "pymarl", unavailable: str = "exclude", mask: Optional[torch.Tensor] = None,
                   backend: str = "auto") -> torch.Tensor:
    """The RES target of VDN (Q_tot = sum of utilities) for a PyMARL-family learner.

        target[b, t] = sum_{(a,k) counted} softmax_(a,k)(beta·sum_b q_b(u_ak)) · sum_b q'_b(u_ak)

    at s_(t+1), q from mac_out and q' from target_mac_out. Arguments, conventions and the result
    (B, T-1, 1) as `res_qmix_target`, without mixers and states.
    """
    step = _next_step(mac_out, target_mac_out, avail_actions, mask, layout, unavailable)
    return _run(step, lambda q, tq, avail, real: ops.vdn_subspace_target(
        q, tq, beta, avail_actions=avail, mask=real, keepdim=True, backend=backend))
