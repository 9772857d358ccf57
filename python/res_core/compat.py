"""Adapters for PyMARL-family code (PyMARL, EPyMARL, pymarl2, the RES authors' learner).

The RES authors' learner computes the softmax target with a Python loop over agents and
actions, calling the whole mixer (hypernetworks included) for every joint action of the greedy
subspace. `res_qmix_target` (and `res_vdn_target` for VDN) replaces that loop in one line: it
takes what the learner holds, unsliced, and returns `target_max_qvals` shaped as PyMARL's
rewards, (B, T-1, 1).

Inside the authors' `if self.args.res:` (PyMARL layout, `target_mac_out` already [:, 1:]):

    target_max_qvals = res_qmix_target(
        mac_out, target_mac_out, self.mixer, self.target_mixer, batch["state"],
        batch["avail_actions"], self.args.res_beta, mask=mask, unavailable="authors")

In pymarl2's `nq_learner` (`target_mac_out` keeps all T steps) pass `layout="pymarl2_full"`: the
result is then (B, T, 1), what `self.target_mixer(target_max_qvals, batch["state"])` gives there,
ready for `build_td_lambda_targets`; `layout="pymarl2"` returns the (B, T-1, 1) next-state values.

The function computed is always the user's mixer's. Two paths compute it (`fused=`):
  * fused: the mixers' hypernetworks run once per state and the Rust kernel evaluates
    Q_tot = elu(q·w1(s) + b1(s))·w2(s) + b2(s) on the n·K joint actions (or the sum, for VDN).
    It runs only for mixers whose class's forward is code it reproduces: PyMARL's / EPyMARL's /
    the RES authors' QMixer (any hypernetworks), pymarl2's qmix.QMixer and nmix.Mixer (their
    `abs` flag and `pos_func` read as their forward reads them), PyMARL's VDNMixer, TorchRL's
    QMixer and VDNMixer (their `mix`, behind TorchRL's own Mixer.forward), res_core.nn's
    QMixer and VDNMixer, and classes registered with `register_fused_mixer`. "Is" means the
    same function object or the same code (its syntax tree, comments and docstring aside): a
    subclass that overrides forward is not that family. Before its result is used, the fused Q_tot
    of the greedy joint action is compared with the mixer's own forward on it at up to 64 real
    states spread over the batch (`_compat_mixers.CHECK_STATES`), on every call, or with
    `check="once"` the first time a mixer object is seen (a loss called every step).
  * generic: the mixers' own forward on all n·K joint actions of the greedy subspace, stacked
    into a few calls of shape (c·B, T-1, n), then the same softmax with the same masks. Right
    for any mixer that maps (agent_qs (B, T, n), states (B, T, S)) to one Q_tot per (batch,
    step) and treats batch rows independently; slower (see `res_qmix_target`).
`return_info=True` says which path ran and why (`TargetInfo`).

Time alignment (every layout): entry t of the (B, T-1, 1) result is the RES value of the *next*
state s_(t+1), computed from mac_out[:, t+1], target_mac_out at step t+1, states[:, t+1] and
avail_actions[:, t+1]; `mask[:, t]` (PyMARL's (B, T-1, 1) transition mask) says whether
transition t is real. The (B, T, 1) result of "pymarl2_full" is the same with a 0 in front:
entry t is the value of s_t, and entry 0 (no transition leads to s_0) is 0, which
`build_td_lambda_targets` never reads.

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

Dtypes: mac_out, target_mac_out, states and both mixers' parameters must share one float dtype
(float32 or float64), as the mixers' own forward needs; a mismatch is a `DtypeMismatchError`
(a ValueError, and a TypeError as before) naming the arguments.
"""

from __future__ import annotations

import inspect
import weakref
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import nn

from . import _compat_mixers as mx
from . import _validate as v
from . import ops
from . import reference as ref
from ._validate import QMixWeights
from .nn import mixers as _nn_mixers

__all__ = ["pymarl_qmix_weights", "res_qmix_target", "res_qmix_next_value", "res_vdn_target", "register_fused_mixer", "TargetInfo",
           "DtypeMismatchError", "LAYOUTS", "UNAVAILABLE", "FUSED", "AUTHORS_UNAVAILABLE_Q"]

LAYOUTS = ("pymarl", "pymarl2", "pymarl2_full")
"""`layout=`, the shapes the learner hands in and gets back:
  * "pymarl" (PyMARL, EPyMARL, the RES authors): target_mac_out (B, T-1, n, K), already
    [:, 1:]; result (B, T-1, 1), entry t = value of s_(t+1) (PyMARL's target_max_qvals).
  * "pymarl2": target_mac_out (B, T, n, K), all T steps; result (B, T-1, 1) as "pymarl".
  * "pymarl2_full": target_mac_out (B, T, n, K); result (B, T, 1), entry t = value of s_t and
    entry 0 = 0: pymarl2's target_max_qvals, what its build_td_lambda_targets reads ([:, 1:])."""

FUSED = ("auto", True, False)
"""`fused=`: "auto" (the fused kernel when the mixers are verified to be what it computes, else
the mixers' own forward), True (the fused kernel or ValueError), False (always the own forward)."""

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
    It reads the submodules by name and never looks at the mixer's forward: `res_qmix_target`
    uses it only for mixers whose forward is known to compute that (`register_fused_mixer`).
    Monotonicity is read from the mixer: its `abs` attribute if it has one (pymarl2's mixers; an
    instance or class attribute, or a property; PyMARL's QMixer always takes |.|), and the
    positive map is the mixer's own `pos_func` (pymarl2's `qmix_pos_func`: abs, softplus or
    quadratic) if it defines one, else |.|.

    Args:
        mixer: the mixer (current or target network).
        states: (..., state_dim) float32/float64, e.g. PyMARL's `batch["state"][:, 1:]` (B, T, S).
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
# Registration: which mixers the fused path reproduces


def register_fused_mixer(cls: type, *, kind: str = "qmix",
                         weights: Optional[Callable[[nn.Module, torch.Tensor], QMixWeights]] = None) -> None:
    """Declares that `cls.forward` computes what a fused kernel computes, so that
    `res_qmix_target` may use the kernel for mixers whose class's forward is this one (the same
    function object, e.g. a subclass that does not override it, or the same code).

    kind="qmix": forward(agent_qs (B, T, n), states (B, T, S)) is
        Q_tot = elu(q·w1(s) + b1(s))·w2(s) + b2(s)
    with `weights(mixer, states (M, S))` -> QMixWeights(w1 (M, n, E), b1 (M, E), w2 (M, E),
    b2 (M,)), computed as forward computes them (default: `pymarl_qmix_weights`, which reads the
    PyMARL/pymarl2 module names, `abs` and `pos_func`).
    kind="vdn": forward is the sum of the utilities over agents (no weights).

    Registration is a claim about the code; the run-time check (the fused Q_tot of the greedy
    joint action against the mixer's own forward) still runs before every fused result is used.
    Registering a class again replaces its entry.

    Example:
        register_fused_mixer(MyQMixer)                       # MyQMixer.forward is QMIX
        register_fused_mixer(MySum, kind="vdn")
    """
    if not isinstance(cls, type) or not issubclass(cls, nn.Module):
        raise TypeError(f"cls: expected an nn.Module subclass, got {cls!r}")
    kind = _choice(kind, "kind", mx.KINDS)
    if kind == "vdn" and weights is not None:
        raise ValueError("weights: a kind='vdn' mixer has no weights; leave weights=None")
    if weights is not None and not callable(weights):
        raise TypeError(f"weights: expected a function (mixer, states) -> QMixWeights, got {type(weights).__name__}")
    if kind == "qmix" and weights is None:
        weights = pymarl_qmix_weights
    mx.register(cls, mx.Family(f"registered {cls.__qualname__}", kind, weights))


@dataclass(frozen=True)
class TargetInfo:
    """Which path computed a `res_qmix_target` result, returned with `return_info=True`.

    path: "fused" (the Rust/PyTorch kernel on the hypernetworks' weights) or "generic" (the
        mixers' own forward on every joint action of the greedy subspace).
    family: what the mixers were recognized as, e.g. "PyMARL QMixer", or None when unrecognized
        (or not looked at: fused=False).
    reason: one line on why this path ran.
    """

    path: str
    family: Optional[str]
    reason: str


class DtypeMismatchError(TypeError, ValueError):
    """The learner's tensors and mixers do not share one float dtype (a ValueError; a TypeError
    too, as dtype errors of res_core always were)."""


# --------------------------------------------------------------------------------------------
# Argument checks


@dataclass(frozen=True)
class _NextStep:
    """The learner's tensors at the next states s_(t+1), t = 0..T-2, ready for the kernels."""

    agent_qs: torch.Tensor  # (B, T-1, n, K) current network
    target_agent_qs: torch.Tensor  # (B, T-1, n, K) target network
    avail: Optional[torch.Tensor]  # (B, T-1, n, K) bool, None when the caller passed None
    real: Optional[torch.Tensor]  # (B, T-1) bool, None when every step is real
    unavailable: str


def _choice(value: object, name: str, allowed: tuple) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
    return value


def _fused_choice(fused: object):
    if fused is True or fused is False or (isinstance(fused, str) and fused == "auto"):
        return fused
    raise ValueError(f"fused: expected 'auto', True or False, got {fused!r}")


def _target_mac_out_error(tq, q, layout: str, want: tuple, sliced: tuple, full: tuple) -> ValueError:
    if layout == "pymarl":
        what = "(B, T-1, n, K), PyMARL's target_mac_out already [:, 1:]"
        hint = ("; that is the layout='pymarl2' shape (or 'pymarl2_full', which returns all T steps)"
                if tuple(tq.shape) == full else "")
    else:
        what = "(B, T, n, K), all T steps"
        hint = "; that is the layout='pymarl' shape" if tuple(tq.shape) == sliced else ""
    return ValueError(f"target_mac_out: expected {what} = {want} in layout={layout!r} (mac_out {v.shape_str(q)}), "
                      f"got {v.shape_str(tq)}{hint}")


def _next_step(mac_out, target_mac_out, avail_actions, mask, layout, unavailable) -> _NextStep:
    layout = _choice(layout, "layout", LAYOUTS)
    unavailable = _choice(unavailable, "unavailable", UNAVAILABLE)
    q = v.float_tensor(mac_out, "mac_out")
    if q.dim() != 4 or q.shape[1] < 2 or q.shape[2] == 0 or q.shape[3] == 0:
        raise ValueError(f"mac_out: expected shape (B, T, n, K) with T >= 2 and n, K >= 1, got {v.shape_str(q)}")
    b, t, n, k = q.shape
    tq = v.float_tensor(target_mac_out, "target_mac_out", q.dtype)
    full, sliced = (b, t, n, k), (b, t - 1, n, k)
    want = sliced if layout == "pymarl" else full
    if tuple(tq.shape) != want:
        raise _target_mac_out_error(tq, q, layout, want, sliced, full)
    if layout != "pymarl":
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


_FORWARD_SIGNATURE_OK: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _forward_takes_two(cls: type) -> Optional[str]:
    """None if cls.forward can be called as forward(agent_qs, states), else its signature;
    cached per class (reading a signature costs ~40 µs, this runs twice an update)."""
    try:
        return _FORWARD_SIGNATURE_OK[cls]
    except KeyError:
        pass
    result = None
    try:
        sig = inspect.signature(cls.forward)
        sig.bind(None, None, None)  # self, agent_qs, states
    except TypeError:
        result = f"{cls.__name__}.forward{inspect.signature(cls.forward)}"
    except ValueError:  # no signature to read (a C function): let the call show
        pass
    _FORWARD_SIGNATURE_OK[cls] = result
    return result


def _check_mixer_module(mixer: object, name: str) -> nn.Module:
    """An nn.Module whose forward takes (agent_qs, states), as PyMARL's learners call it."""
    if not isinstance(mixer, nn.Module):
        raise TypeError(f"{name}: expected a PyMARL-style QMixer (nn.Module), got {type(mixer).__name__}")
    wrong = _forward_takes_two(type(mixer))
    if wrong is not None:
        raise TypeError(f"{name}: expected a PyMARL-style QMixer or other mixer whose forward takes (agent_qs, states); "
                        f"{wrong.replace('(self, ', '(', 1)} does not")
    return mixer


def _module_dtype(module: nn.Module) -> Optional[torch.dtype]:
    """The dtype of a module's first float parameter (or buffer); None: it has none. The first
    is enough: a module of mixed dtypes fails in its own forward already, with torch's message."""
    for tensors in (module.parameters(), module.buffers()):
        for t in tensors:
            if t.is_floating_point():
                return t.dtype
    return None


def _check_dtypes(mac_out, target_mac_out, states, mixers: tuple) -> None:
    """Before anything runs: one float dtype for the utilities, the states and the mixers'
    parameters, or a DtypeMismatchError naming the two arguments that disagree."""
    q = v.check_float_tensor(mac_out, "mac_out")
    tq = v.check_float_tensor(target_mac_out, "target_mac_out")
    dtype = q.dtype
    if tq.dtype != dtype:
        raise DtypeMismatchError(f"target_mac_out: dtype {tq.dtype} differs from mac_out's {dtype}; both networks' "
                                 "utilities (and the mixers) need one dtype")
    if states is not None and isinstance(states, torch.Tensor) and states.dtype != dtype:
        raise DtypeMismatchError(f"states: batch['state'] is {states.dtype} but mac_out is {dtype}; the mixers read both, "
                                 f"so they need one dtype (e.g. batch['state'].to({dtype}))")
    for (name, module), data in zip(mixers, ("mac_out", "target_mac_out")):
        own = _module_dtype(module)
        if own is not None and own != dtype:
            raise DtypeMismatchError(f"{name}: its parameters are {own} but {data} is {dtype}; convert one of them "
                                     f"({name}.to({dtype}) or {data}.to({own}))")


def _next_states(states: object, step: _NextStep, mixers: tuple) -> torch.Tensor:
    """The states of s_(t+1), (B, T-1, state_dim). TorchRL mixers may take states (B, T,
    *state_shape), flattened here, or None when neither mixer `needs_state`."""
    b, t1 = step.agent_qs.shape[:2]
    torchrl = all(mx.is_torchrl_mixer(m) for m in mixers)
    if torchrl and states is None and not any(m.needs_state for m in mixers):
        return step.agent_qs.new_zeros(b, t1, 0)  # (B, T-1, 0): nothing to read
    if torchrl and isinstance(states, torch.Tensor) and states.dim() > 3:
        states = states.flatten(2)  # (B, T, *state_shape) -> (B, T, state_dim)
    if not isinstance(states, torch.Tensor) or states.dim() != 3 or tuple(states.shape[:2]) != (b, t1 + 1):
        got = v.shape_str(states) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"states: expected batch['state'] of shape (B, T, state_dim) = ({b}, {t1 + 1}, state_dim), got {got}")
    if not states.is_floating_point():
        raise TypeError(f"states: expected a float tensor (B, T, state_dim), got {states.dtype}")
    return states.detach()[:, 1:]  # (B, T-1, state_dim)


def _to_layout(values: torch.Tensor, layout: str) -> torch.Tensor:
    """(B, T-1, 1) next-state values as the layout returns them: "pymarl2_full" puts the
    placeholder 0 of s_0 in front, (B, T, 1)."""
    if layout != "pymarl2_full":
        return values
    return torch.cat([values.new_zeros(values.shape[0], 1, 1), values], dim=1)


# --------------------------------------------------------------------------------------------
# Masks and padding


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


def _run(step: _NextStep, target) -> tuple:
    """`target(agent_qs, target_agent_qs, avail_actions, mask)` under `step.unavailable`: its
    (values, extra) pair."""
    real = _real_steps(step)
    if step.unavailable == "authors":
        _raise_on_real_step_without_action(step, real)
        q, tq = _authors_utilities(step)
        return target(q, tq, None, real)
    try:
        return target(step.agent_qs, step.target_agent_qs, step.avail, real)
    except ValueError as err:
        if str(err).startswith("avail_actions:"):
            _raise_on_real_step_without_action(step, real)
        raise


# --------------------------------------------------------------------------------------------
# The two paths


@dataclass(frozen=True)
class _Plan:
    """What recognition decided before any utility is read: the fused kernel (kind "qmix" or
    "vdn", with both networks' weights) or the generic path (kind None)."""

    kind: Optional[str]
    families: tuple  # (mixer's, target_mixer's) Family, or () for the generic path
    mix: Optional[QMixWeights] = None
    target_mix: Optional[QMixWeights] = None
    reason: str = ""

    @property
    def family(self) -> Optional[str]:
        names = list(dict.fromkeys(f.name for f in self.families))
        return " / ".join(names) if names else None


def _refuse(reason: str) -> ValueError:
    return ValueError(f"fused=True: {reason}. Pass fused='auto' to fall back to the mixers' own forward (slower, "
                      "right for any mixer) or fused=False to always use it")


def _recognize_both(mixer: nn.Module, target_mixer: nn.Module) -> tuple:
    families = []
    for name, module in (("mixer", mixer), ("target_mixer", target_mixer)):
        try:
            families.append(mx.recognize(module))
        except mx.NotReproduced as err:
            raise mx.NotReproduced(f"{name}: {err}") from None
    if families[0].kind != families[1].kind:
        raise mx.NotReproduced(f"mixer is {families[0].name} but target_mixer is {families[1].name}: one kernel "
                               "needs both of one kind")
    return tuple(families)


def _plan(mixer: nn.Module, target_mixer: nn.Module, next_states: torch.Tensor, n: int, fused) -> _Plan:
    """Recognition and the fused weights: a fused _Plan, or a generic one (fused "auto") saying
    why, or ValueError (fused True)."""
    if fused is False:
        return _Plan(None, (), reason="fused=False: the mixers' own forward")
    try:
        families = _recognize_both(mixer, target_mixer)
        if families[0].kind == "vdn":
            return _Plan("vdn", families, reason="both mixers are VDN sums")
        mix = mx.fused_weights(families[0], mixer, next_states, n, "mixer")
        target_mix = mx.fused_weights(families[1], target_mixer, next_states, n, "target_mixer")
        if mix.w1.shape[-1] != target_mix.w1.shape[-1]:
            raise mx.NotReproduced(f"mixer's embedding size {mix.w1.shape[-1]} differs from target_mixer's "
                                   f"{target_mix.w1.shape[-1]}")
        return _Plan("qmix", families, mix, target_mix, reason="both mixers are QMIX mixers the kernel reproduces")
    except mx.NotReproduced as err:
        if fused is True:
            raise _refuse(str(err)) from None
        return _Plan(None, (), reason=str(err))


def _fused_values(plan: _Plan, q, tq, avail, real, beta, backend) -> tuple[torch.Tensor, torch.Tensor]:
    """The fused kernel: (values (B, T-1, 1), greedy (B, T-1, n))."""
    if plan.kind == "vdn":
        return ops.vdn_subspace_target(q, tq, beta, avail_actions=avail, mask=real, keepdim=True, backend=backend)
    return ops.qmix_subspace_target(q, tq, plan.mix, plan.target_mix, beta, avail_actions=avail, mask=real, keepdim=True,
                                    backend=backend)


def _generic_values(mixer, target_mixer, q, tq, greedy, avail, real, next_states, beta, backend) -> torch.Tensor:
    """Eq. 19 over the greedy subspace with the mixers' own forward: logits from `mixer` on q's
    subspace utilities, values from `target_mixer` on tq's, the softmax over the same entries as
    the fused kernel (available ones under "exclude", all under "authors")."""
    b, t1, n, k = q.shape
    logits = mx.subspace_q_tot(mixer, ops.subspace_utilities(q, greedy, backend=backend), next_states, "mixer")
    values = mx.subspace_q_tot(target_mixer, ops.subspace_utilities(tq, greedy, backend=backend), next_states, "target_mixer")
    flat = (b, t1, n * k)
    mask = None if avail is None else avail.reshape(flat)
    out = ops.softmax_value(logits.reshape(flat), values.reshape(flat), beta, mask, backend=backend)  # (B, T-1)
    return ref.finish_values(out, real, True)


def _check_plan(plan: _Plan, mixer, target_mixer, q, tq, greedy, next_states, real) -> None:
    """The run-time check of both networks (NotReproduced if either fails)."""
    for family, module, mix, utilities, name in ((plan.families[0], mixer, plan.mix, q, "mixer"),
                                                 (plan.families[1], target_mixer, plan.target_mix, tq, "target_mixer")):
        mx.check_at_greedy(family, module, mix, utilities, greedy, next_states, real, name)


CHECKS = ("always", "once")
"""`check=`: the fused path's run-time check runs on "always" (every call) or "once" (per mixer
object and family: a mixer that passed it once is trusted after, as a loss called every step
wants; recognition by code still runs every call)."""

_PASSED_CHECK: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # mixer -> names of families it passed


def _check_plan_once(plan: _Plan, mixer, target_mixer, q, tq, greedy, next_states, real, check: str) -> None:
    """`_check_plan`, skipped under check="once" for mixers that passed it before as this family."""
    pairs = ((mixer, plan.families[0].name), (target_mixer, plan.families[1].name))
    if check == "once" and all(name in _PASSED_CHECK.get(m, ()) for m, name in pairs):
        return
    _check_plan(plan, mixer, target_mixer, q, tq, greedy, next_states, real)
    for m, name in pairs:
        _PASSED_CHECK.setdefault(m, set()).add(name)


def _mixer_target(plan: _Plan, mixer, target_mixer, next_states, beta, fused, backend, check="always"):
    """The `target` of `_run` for res_qmix_target: the fused kernel, whose result is kept once
    the run-time check passes at the kernel's greedy actions, else (fused "auto") the generic
    path; returns (values, TargetInfo)."""
    def target(q, tq, avail, real):
        avail = ref.unpad_avail(avail, real)  # padded states: any greedy action will do
        reason = plan.reason
        if plan.kind is not None:
            values, greedy = _fused_values(plan, q, tq, avail, real, beta, backend)
            try:
                _check_plan_once(plan, mixer, target_mixer, q, tq, greedy, next_states, real, check)
                return values, TargetInfo("fused", plan.family, plan.reason + "; checked at the greedy joint action")
            except mx.NotReproduced as err:
                if fused is True:
                    raise _refuse(str(err)) from None
                reason = str(err)
        else:
            greedy = ops.greedy_actions(q, avail, backend=backend)  # (B, T-1, n), as the kernel's
        values = _generic_values(mixer, target_mixer, q, tq, greedy, avail, real, next_states, beta, backend)
        return values, TargetInfo("generic", None, reason)
    return target


# --------------------------------------------------------------------------------------------
# The one-line targets


def res_qmix_target(mac_out: torch.Tensor, target_mac_out: torch.Tensor, mixer: nn.Module, target_mixer: nn.Module,
                    states: torch.Tensor, avail_actions: Optional[torch.Tensor], beta: float, *, layout: str = "pymarl",
                    unavailable: str = "exclude", mask: Optional[torch.Tensor] = None, backend: str = "auto",
                    fused="auto", check: str = "always", return_info: bool = False):
    """The RES target of a PyMARL-family or TorchRL mixer (QMIX or any other), in place of the authors' loop.

        target[b, t] = sum_{(a,k) counted} softmax_(a,k)(beta·Q_tot(mixer; u_ak | s_(t+1)))
                                             · Q_tot(target_mixer; u_ak | s_(t+1))

    Eq. 19 over the greedy subspace with double estimators: g = greedy actions of mac_out at
    s_(t+1), u_ak = (k for agent a, g for the others), logits from `mixer` on mac_out's
    utilities, values from `target_mixer` on target_mac_out's; Q_tot is each mixer's own
    function. Which (a, k) count and how unavailable actions enter: `unavailable`, module doc.

    Two paths compute it (module doc): the fused kernel, for mixers whose forward it reproduces
    (QMIX: Q_tot = elu(q·w1(s) + b1(s))·w2(s) + b2(s); VDN: the sum), checked at the greedy joint
    action against the mixer's own forward; and the generic path, the mixers' own forward on all
    n·K joint actions, about what the authors' loop costs. CPU time, float32, 1 thread, B=32,
    T=25, S=62, PyMARL's QMixer with 2-layer hypernetworks (bench/compat_paths.py): 5.8 ms fused
    vs 44 ms generic at n=3, K=5; 12 ms vs 0.67 s at n=10, K=16. The check costs ~2 ms of that.

    Args:
        mac_out: (B, T, n, K) float32/float64, the current network's utilities over the whole
            batch (detached or not; it is read without grad).
        target_mac_out: the target network's utilities, (B, T-1, n, K) for layout="pymarl"
            (PyMARL's target_mac_out, stacked from step 1), (B, T, n, K) for the pymarl2 layouts.
        mixer, target_mixer: the learner's mixers (nn.Module, forward(agent_qs (B, T, n),
            states (B, T, S)) -> (B, T, 1) or (B, T)), in mac_out's dtype; or TorchRL mixers
            (torchrl.modules.models.multiagent.Mixer: forward(agent_qs (B, T, n, 1)[, states
            (B, T, *state_shape)]) -> (B, T, 1)), called in their convention.
        states: batch["state"], (B, T, state_dim), mac_out's dtype; for TorchRL mixers also
            (B, T, *state_shape), or None when neither mixer `needs_state` (VDNMixer).
        avail_actions: batch["avail_actions"], (B, T, n, K) bool/integer (nonzero = available),
            or None (every action available).
        beta: inverse temperature (PyMARL: self.args.res_beta), finite and >= 0.
        layout: "pymarl", "pymarl2" or "pymarl2_full", see `LAYOUTS`.
        unavailable: "exclude" (Algorithm 1) or "authors" (the released loop), see `UNAVAILABLE`.
        mask: PyMARL's transition mask (B, T-1, 1) or (B, T-1), or None; 0 = padding (see the
            module doc: padding gives 0, a real step needs an action for every agent).
        backend: "auto" (Rust on CPU, PyTorch on CUDA), "rust" or "torch".
        fused: "auto" (default), True (ValueError unless the fused kernel reproduces both
            mixers) or False (the mixers' own forward, always), see `FUSED`.
        check: "always" (default) or "once", when the fused path's run-time check runs, see `CHECKS`.
        return_info: also return a `TargetInfo` saying which path ran and why.
    Returns:
        target_max_qvals, mac_out's dtype: (B, T-1, 1), the RES value of s_(t+1) at entry t, or
        (B, T, 1) with layout="pymarl2_full" (value of s_t at entry t, 0 at t=0); with
        return_info, the pair (target_max_qvals, TargetInfo).
    Raises:
        DtypeMismatchError (a ValueError) naming the arguments whose dtypes differ; ValueError
        or TypeError naming any other bad argument; ValueError for fused=True and a mixer the
        fused kernel does not reproduce.

    Example:
        values, info = res_qmix_target(mac_out, target_mac_out, self.mixer, self.target_mixer,
                                       batch["state"], batch["avail_actions"], 0.05, mask=mask,
                                       return_info=True)
        info.path  # "fused" for PyMARL's QMixer, "generic" for a mixer of your own
    """
    fused = _fused_choice(fused)
    mixers = (("mixer", _check_mixer_module(mixer, "mixer")), ("target_mixer", _check_mixer_module(target_mixer, "target_mixer")))
    _check_dtypes(mac_out, target_mac_out, states, mixers)
    check = _choice(check, "check", CHECKS)
    step = _next_step(mac_out, target_mac_out, avail_actions, mask, layout, unavailable)
    next_states = _next_states(states, step, (mixer, target_mixer))
    b = v.check_beta(beta, step.agent_qs.dtype)  # before any mixer runs
    plan = _plan(mixer, target_mixer, next_states, step.agent_qs.shape[2], fused)
    values, info = _run(step, _mixer_target(plan, mixer, target_mixer, next_states, b, fused, backend, check))
    values = _to_layout(values, layout)
    return (values, info) if return_info else values


def res_qmix_next_value(agent_qs: torch.Tensor, target_agent_qs: torch.Tensor, mixer: nn.Module, target_mixer: nn.Module,
                        states: Optional[torch.Tensor], avail_actions: Optional[torch.Tensor], beta: float, *,
                        mask: Optional[torch.Tensor] = None, unavailable: str = "exclude", backend: str = "auto",
                        fused="auto", check: str = "always", return_info: bool = False):
    """`res_qmix_target` for a flat batch of next states, as TorchRL's losses hold them.

        value[m] = sum_{(a,k) counted} softmax_(a,k)(beta·Q_tot(mixer; u_ak | s'_m))
                                        · Q_tot(target_mixer; u_ak | s'_m)

    g = greedy actions of agent_qs[m] (over available actions), u_ak = (k for agent a, g for
    the others); paths, masks and checks exactly as `res_qmix_target`, which this calls on a
    one-step view of the batch (no copy).

    Args:
        agent_qs, target_agent_qs: (M, n, K) float32/float64 utilities at the next states, from
            the network that selects (logits) and the one that evaluates (values).
        mixer, target_mixer: as `res_qmix_target` (PyMARL-family or TorchRL mixers).
        states: (M, state_dim) or, for TorchRL mixers, (M, *state_shape); None for TorchRL
            mixers that do not `needs_state`.
        avail_actions: (M, n, K) bool/integer (nonzero = available), or None.
        beta: inverse temperature, finite and >= 0.
        mask: (M,) bool/integer/float, 0 where the next state is not to be valued (a terminal
            state, padding): its value is 0; None: every state is real.
        unavailable, backend, fused, check, return_info: as `res_qmix_target`.
    Returns:
        values (M,) in agent_qs' dtype, or (values, TargetInfo) with return_info.
    """
    q = v.float_tensor(agent_qs, "agent_qs")
    if q.dim() != 3:
        raise ValueError(f"agent_qs: expected next-state utilities (M, n, K), got {v.shape_str(q)}")
    m = q.shape[0]
    tq = v.float_tensor(target_agent_qs, "target_agent_qs", q.dtype)
    if tuple(tq.shape) != tuple(q.shape):
        raise ValueError(f"target_agent_qs: expected agent_qs' shape {tuple(q.shape)}, got {v.shape_str(tq)}")
    def two_steps(t, name):  # (M, ...) -> (M, 2, ...), a view whose step 1 is t (step 0 is never read)
        if t is None:
            return None
        if not isinstance(t, torch.Tensor) or t.dim() < 1 or t.shape[0] != m:
            got = v.shape_str(t) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"{name}: expected a tensor with M = {m} rows (agent_qs' first axis), got {got}")
        return t.unsqueeze(1).expand(m, 2, *t.shape[1:])
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or tuple(mask.shape) not in ((m,), (m, 1)):
            got = v.shape_str(mask) if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise ValueError(f"mask: expected (M,) = ({m},) or (M, 1), got {got}")
        mask = mask.reshape(m, 1)  # (M, T-1 = 1)
    out = res_qmix_target(two_steps(q, "agent_qs"), tq.unsqueeze(1), mixer, target_mixer, two_steps(states, "states"),
                          two_steps(avail_actions, "avail_actions"), beta, layout="pymarl", unavailable=unavailable,
                          mask=mask, backend=backend, fused=fused, check=check, return_info=return_info)
    values, info = out if return_info else (out, None)
    values = values.reshape(m)  # (M, 1, 1) -> (M,)
    return (values, info) if return_info else values


def res_vdn_target(mac_out: torch.Tensor, target_mac_out: torch.Tensor, avail_actions: Optional[torch.Tensor], beta: float, *,
                   layout: str = "pymarl", unavailable: str = "exclude", mask: Optional[torch.Tensor] = None,
                   backend: str = "auto") -> torch.Tensor:
    """The RES target of VDN (Q_tot = sum of utilities) for a PyMARL-family learner.

        target[b, t] = sum_{(a,k) counted} softmax_(a,k)(beta·sum_b q_b(u_ak)) · sum_b q'_b(u_ak)

    at s_(t+1), q from mac_out and q' from target_mac_out. Arguments, conventions and the result
    ((B, T-1, 1), or (B, T, 1) with layout="pymarl2_full") as `res_qmix_target`, without mixers
    and states.
    """
    step = _next_step(mac_out, target_mac_out, avail_actions, mask, layout, unavailable)
    values, _ = _run(step, lambda q, tq, avail, real: ops.vdn_subspace_target(
        q, tq, beta, avail_actions=avail, mask=real, keepdim=True, backend=backend))
    return _to_layout(values, layout)


# The library's own mixers: QMixer.forward is mix(agent_qs, weights(states)), VDNMixer.forward a sum.
mx.register(_nn_mixers.QMixer, mx.Family("res_core.nn QMixer", "qmix", lambda mixer, states: mixer.weights(states)))
mx.register(_nn_mixers.VDNMixer, mx.Family("res_core.nn VDNMixer", "vdn"))
