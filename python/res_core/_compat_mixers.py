"""Which mixers res_core.compat's fused path reproduces, and the generic path for the others.

The fused kernels compute one function: Q_tot = elu(q·w1(s) + b1(s))·w2(s) + b2(s) (QMIX), or
the sum of the utilities (VDN). A mixer is handed to them only when its class's `forward` is
known to compute that function:

  * by its code: the forward's syntax tree (docstring, comments and layout ignored) is one of
    the upstream forwards fingerprinted below, and the module-level names it uses (`th`, `F`)
    are bound to torch and torch.nn.functional, or
  * by registration (`register`), which the same two tests (same function object, or the same
    code) then recognize.

A recognized family comes with a weights function written to mirror its forward line by line
(the same submodules, flags and reshapes), so the kernel is fed what the forward would compute.
`compat` then checks the result at run time (`check_at_greedy`) before trusting it.

Two calling conventions are known (`call_mixer`):
  * PyMARL's: forward(agent_qs (R, T, n), states (R, T, S)) -> (R, T, 1) or (R, T);
  * TorchRL's (any subclass of torchrl.modules.models.multiagent.Mixer, found by name without
    importing torchrl): forward(chosen_action_value (*B, n, 1)[, state (*B, *state_shape)]) ->
    (*B, 1), the state passed only when the mixer's `needs_state`. Every TorchRL mixer shares
    Mixer.forward, which checks shapes and calls `self.mix`, so what a TorchRL mixer computes is
    its class's `mix`: that is the code fingerprinted and registered for it.
"""

from __future__ import annotations

import ast
import builtins
import hashlib
import inspect
import sys
import textwrap
import weakref
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import nn

from ._validate import QMixWeights

KINDS = ("qmix", "vdn")


@dataclass(frozen=True)
class Family:
    """A mixer forward the fused path reproduces.

    name: shown in messages and in `compat.TargetInfo.family`.
    kind: "qmix" (the QMIX kernel, fed `weights`) or "vdn" (the VDN kernel, no weights).
    weights: (mixer, states (M, S)) -> QMixWeights with leading shape (M,); None for "vdn".
    """

    name: str
    kind: str
    weights: Optional[Callable[[nn.Module, torch.Tensor], QMixWeights]] = None


class NotReproduced(Exception):
    """The fused path cannot stand in for this mixer; the message says why."""


# --------------------------------------------------------------------------------------------
# Fingerprints of forward code


def _canon(node: object) -> str:
    """A version-stable text of an AST: node types and fields, without positions; None and
    empty-list fields are left out (newer Pythons add such fields, e.g. type_params)."""
    if isinstance(node, ast.AST):
        fields = []
        for name in node._fields:
            value = getattr(node, name, None)
            if value is None or (isinstance(value, list) and not value):
                continue
            fields.append(f"{name}={_canon(value)}")
        return f"{type(node).__name__}({','.join(fields)})"
    if isinstance(node, list):
        return "[" + ",".join(_canon(x) for x in node) + "]"
    return repr(node)


def _function_def(fn: object) -> Optional[ast.FunctionDef]:
    """The parsed `def` of a plain Python function, or None (no source: a builtin, a C
    extension, code made by exec, a lambda)."""
    if not inspect.isfunction(fn):
        return None
    try:
        source = textwrap.dedent(inspect.getsource(fn))
        tree = ast.parse(source)
    except (OSError, TypeError, SyntaxError, IndentationError):
        return None
    node = tree.body[0] if tree.body else None
    return node if isinstance(node, ast.FunctionDef) else None


def _fingerprint_def(node: ast.FunctionDef) -> str:
    body = node.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
        body = body[1:]  # the docstring says nothing about what the code computes
    text = "|".join((_canon(node.args), _canon(body), _canon(node.decorator_list), _canon(node.returns)))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _free_names_of(node: ast.FunctionDef) -> frozenset:
    """Names the function loads that are neither its arguments nor assigned in it: its globals."""
    local = {a.arg for a in ast.walk(node.args) if isinstance(a, ast.arg)}
    local |= {n.id for n in ast.walk(node) if isinstance(n, ast.Name) and not isinstance(n.ctx, ast.Load)}
    return frozenset(n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)) - local


_FACTS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_NO_SOURCE = (None, frozenset())


def _facts(fn: object) -> tuple:
    """(fingerprint, free names) of a function, cached per function object: reading and
    parsing the source costs about a millisecond, a learner calls this every update."""
    try:
        return _FACTS[fn]
    except (KeyError, TypeError):
        pass
    node = _function_def(fn)
    facts = _NO_SOURCE if node is None else (_fingerprint_def(node), _free_names_of(node))
    try:
        _FACTS[fn] = facts
    except TypeError:  # not weak-referenceable: just not cached
        pass
    return facts


def fingerprint(fn: object) -> Optional[str]:
    """A digest of a function's code (arguments, body without docstring, decorators), the same
    for copies that differ only in comments, docstring or layout; None without source."""
    return _facts(fn)[0]


def _free_names(fn) -> frozenset:
    return _facts(fn)[1]


def _resolve(fn, name: str) -> object:
    missing = object()
    value = fn.__globals__.get(name, missing)
    return getattr(builtins, name, missing) if value is missing else value


# --------------------------------------------------------------------------------------------
# Weights mirroring each upstream forward


def _rows(states: torch.Tensor, mixer: nn.Module) -> torch.Tensor:
    return states.reshape(-1, mixer.state_dim)  # every family's forward starts so


def _qmix_weights(mixer: nn.Module, states: torch.Tensor, abs_flag: bool) -> QMixWeights:
    """PyMARL's QMixer.forward (abs_flag False: always |.|) and pymarl2's qmix.QMixer.forward
    (abs_flag True: |.| iff `self.abs`, read as that forward reads it, once per weight)."""
    s = _rows(states, mixer)
    n, e = mixer.n_agents, mixer.embed_dim
    w1 = mixer.hyper_w_1(s)
    w1 = w1.abs() if (not abs_flag or mixer.abs) else w1
    w2 = mixer.hyper_w_final(s)
    w2 = w2.abs() if (not abs_flag or mixer.abs) else w2
    return QMixWeights(w1.view(-1, n, e), mixer.hyper_b_1(s).view(-1, e), w2.view(-1, e), mixer.V(s).view(-1))


def _nmix_weights(mixer: nn.Module, states: torch.Tensor, version: str) -> QMixWeights:
    """pymarl2's nmix.Mixer.forward: "pos_func" (current: self.pos_func where self.abs),
    "feature_norm" (w.abs() where self.abs, after an optional LayerNorm of the states) and
    "abs" (the first version: w.abs() where self.abs)."""
    s = _rows(states, mixer)
    if version == "feature_norm" and getattr(mixer.args, "use_feature_norm", False):
        s = mixer.feature_norm(s)
    n, e = mixer.n_agents, mixer.embed_dim
    w1 = mixer.hyper_w1(s).view(-1, n, e)  # the shapes forward applies pos_func to
    b1 = mixer.hyper_b1(s).view(-1, 1, e)
    w2 = mixer.hyper_w2(s).view(-1, e, 1)
    b2 = mixer.hyper_b2(s).view(-1, 1, 1)
    if mixer.abs:
        w1, w2 = (mixer.pos_func(w1), mixer.pos_func(w2)) if version == "pos_func" else (w1.abs(), w2.abs())
    return QMixWeights(w1.reshape(-1, n, e), b1.reshape(-1, e), w2.reshape(-1, e), b2.reshape(-1))


PYMARL_QMIX = Family("PyMARL QMixer", "qmix", lambda m, s: _qmix_weights(m, s, abs_flag=False))
PYMARL2_QMIX = Family("pymarl2 qmix.QMixer", "qmix", lambda m, s: _qmix_weights(m, s, abs_flag=True))
NMIX = Family("pymarl2 nmix.Mixer", "qmix", lambda m, s: _nmix_weights(m, s, "pos_func"))
NMIX_FEATURE_NORM = Family("pymarl2 nmix.Mixer", "qmix", lambda m, s: _nmix_weights(m, s, "feature_norm"))
NMIX_ABS = Family("pymarl2 nmix.Mixer", "qmix", lambda m, s: _nmix_weights(m, s, "abs"))
VDN = Family("PyMARL VDNMixer", "vdn")

TORCHRL_QMIX = Family("TorchRL QMixer", "qmix", lambda m, s: _qmix_weights(m, s, abs_flag=False))
TORCHRL_VDN = Family("TorchRL VDNMixer", "vdn")

# The globals the upstream forwards use, as their modules bind them (`import torch as th`, ...).
_UPSTREAM_GLOBALS = {"th": lambda: sys.modules.get("torch"), "F": lambda: sys.modules.get("torch.nn.functional"),
                     "getattr": lambda: builtins.getattr, "torch": lambda: sys.modules.get("torch"),
                     "nn": lambda: sys.modules.get("torch.nn"), "len": lambda: builtins.len,
                     "tuple": lambda: builtins.tuple, "ValueError": lambda: builtins.ValueError}

# Digests (`fingerprint`) of the upstream forwards, read from their repositories:
#   372f632e: QMixer.forward of oxwhirl/pymarl src/modules/mixers/qmix.py (every commit to
#             c971afd), uoe-agents/epymarl (every commit to cbc38c0) and the RES authors'
#             ling-pan/RES (ac760a0): one code, 1 or 2 hypernet layers
#   2d2b3736: hijkzzz/pymarl2 src/modules/mixers/qmix.py QMixer.forward (every commit to 8ccac7c)
#   aa5c706f, c4122d81, 80871569: hijkzzz/pymarl2 src/modules/mixers/nmix.py Mixer.forward at
#             c4972ef..8ccac7c (pos_func), fa50b6d..2730342 (feature_norm), 25e0be3 (abs)
#   f0e8f6ae: VDNMixer.forward of all four repositories
UPSTREAM = {
    "372f632eaca58b284b0a792a2eb29e8e": PYMARL_QMIX,
    "2d2b373697a26ee4c328fb64d9faaed3": PYMARL2_QMIX,
    "aa5c706f66bbfecd9dce637ce4d7664e": NMIX,
    "c4122d817560e181852714e3aa334092": NMIX_FEATURE_NORM,
    "808715690907971e0e4fb96ed026c1c4": NMIX_ABS,
    "f0e8f6ae822ed31578d4327865ad1dc2": VDN,
}

# TorchRL (torchrl/modules/models/multiagent.py, read from torchrl 0.11.1):
#   3dda6b00: Mixer.forward, the shape checks every TorchRL mixer shares; anything else is other code
#   3f50b85b: QMixer.mix (|W1|, ELU, |W_final|, V, PyMARL's module names); 44043a2f: VDNMixer.mix
TORCHRL_FORWARD = "3dda6b00ef0c9337e36ed744e985bc5d"
TORCHRL_MIX = {
    "3f50b85bb4cb8da032bfa8586a097379": TORCHRL_QMIX,
    "44043a2f164dca5b2ba0d7dd8d12be25": TORCHRL_VDN,
}


def is_torchrl_mixer(mixer: nn.Module) -> bool:
    """Whether the mixer is a TorchRL Mixer (its calling convention), read from its class's bases."""
    return any(c.__name__ == "Mixer" and c.__module__ == "torchrl.modules.models.multiagent" for c in type(mixer).__mro__)


def _computing_function(cls: type) -> object:
    """The method whose code decides what a mixer class computes: `mix` for TorchRL mixers (they
    share one forward), `forward` for the others."""
    torchrl = any(c.__name__ == "Mixer" and c.__module__ == "torchrl.modules.models.multiagent" for c in cls.__mro__)
    return getattr(cls, "mix" if torchrl else "forward", None)


# --------------------------------------------------------------------------------------------
# Registration and recognition


@dataclass(frozen=True)
class _Registered:
    forward: Callable
    digest: Optional[str]
    bindings: tuple  # (name, object) of the globals the forward uses, as bound at registration
    family: Family


_REGISTERED: list = []


def register(cls: type, family: Family) -> None:
    forward = _computing_function(cls)
    if not inspect.isfunction(forward):
        raise TypeError(f"cls: expected an nn.Module subclass with a Python forward (TorchRL mixers: mix) method, got {cls!r}")
    bindings = tuple(sorted((name, _resolve(forward, name)) for name in _free_names(forward)))
    _REGISTERED[:] = [r for r in _REGISTERED if r.forward is not forward]
    _REGISTERED.append(_Registered(forward, fingerprint(forward), bindings, family))


def _upstream_bindings_ok(forward) -> bool:
    """Whether the forward's globals are bound as upstream binds them: the same code with `F`
    bound to something else is other code."""
    for name in _free_names(forward):
        want = _UPSTREAM_GLOBALS.get(name)
        if want is None or _resolve(forward, name) is not want():
            return False
    return True


def recognize(mixer: nn.Module) -> Family:
    """The family whose code `type(mixer).forward` (TorchRL mixers: `mix`, behind TorchRL's own
    Mixer.forward) is, or NotReproduced saying why not."""
    cls = type(mixer)
    if is_torchrl_mixer(mixer):
        if fingerprint(cls.forward) != TORCHRL_FORWARD or not _upstream_bindings_ok(cls.forward):
            raise NotReproduced(f"{cls.__qualname__}.forward is not TorchRL's Mixer.forward (a TorchRL mixer that overrides "
                                "forward is not one the fused kernel reproduces)")
        family = TORCHRL_MIX.get(fingerprint(cls.mix))
        if family is not None and _upstream_bindings_ok(cls.mix):
            return family
    forward = _computing_function(cls)
    for reg in reversed(_REGISTERED):
        if forward is reg.forward:
            return reg.family
    digest = fingerprint(forward)
    if digest is None:
        raise NotReproduced(f"{cls.__qualname__}.forward has no Python source to compare with the known QMIX forwards")
    family = UPSTREAM.get(digest)
    if family is not None and _upstream_bindings_ok(forward):
        return family
    for reg in reversed(_REGISTERED):
        if digest == reg.digest and all(_resolve(forward, n) is obj for n, obj in reg.bindings):
            return reg.family
    method = "mix" if is_torchrl_mixer(mixer) else "forward"
    raise NotReproduced(f"{cls.__qualname__}.{method} is not the code of a mixer the fused kernel reproduces (the forward "
                        "of PyMARL's, EPyMARL's or the RES authors' QMixer or VDNMixer, pymarl2's qmix.QMixer or "
                        "nmix.Mixer, TorchRL's QMixer or VDNMixer, res_core.nn's mixers, or a class registered with "
                        "res_core.compat.register_fused_mixer)")


# --------------------------------------------------------------------------------------------
# Fused weights, checked


def fused_weights(family: Family, mixer: nn.Module, states: torch.Tensor, n: int, arg: str) -> QMixWeights:
    """The family's weights at states (B, T-1, S), shaped (B, T-1, n, E) etc., or NotReproduced
    when the mixer's submodules do not give that structure for n agents (`arg`: the argument's
    name, for the message)."""
    lead = tuple(states.shape[:-1])
    rows = states.numel() // states.shape[-1]
    name = f"{arg}: {type(mixer).__qualname__}"
    try:
        with torch.no_grad():
            w = family.weights(mixer, states.reshape(rows, states.shape[-1]))  # (M, S)
    except Exception as err:  # the mixer's own forward raises it too; the generic path shows it
        raise NotReproduced(f"{name}: computing its hypernetworks as {family.name}.forward does failed: "
                            f"{type(err).__name__}: {err}") from err
    if not (isinstance(w, tuple) and len(w) == 4 and all(isinstance(t, torch.Tensor) for t in w)):
        raise NotReproduced(f"{name}: its weights function returned {type(w).__name__}, not QMixWeights")
    e = w[0].shape[-1] if w[0].dim() == 3 else 0
    got = tuple(tuple(t.shape) for t in w)
    if e < 1 or got != ((rows, n, e), (rows, e), (rows, e), (rows,)):
        raise NotReproduced(f"{name}: hypernetwork outputs {got} are not QMIX weights for {n} agents over the {rows} "
                            "states (w1 (M, n, E), b1 (M, E), w2 (M, E), b2 (M,))")
    w1, b1, w2, b2 = w
    return QMixWeights(w1.reshape(*lead, n, e), b1.reshape(*lead, e), w2.reshape(*lead, e), b2.reshape(lead))


# --------------------------------------------------------------------------------------------
# Calling the mixer itself


def call_mixer(mixer: nn.Module, agent_qs: torch.Tensor, states: torch.Tensor, name: str) -> torch.Tensor:
    """mixer(agent_qs (R, T, n), states (R, T, S)) as (R, T): PyMARL's mixers return (R, T, 1),
    res_core.nn's (R, T); anything with one value per (row, step) is accepted. A TorchRL mixer
    is called in its convention: mixer(agent_qs (R, T, n, 1)[, states (R, T, *state_shape)])."""
    lead = tuple(agent_qs.shape[:2])
    with torch.no_grad():
        if is_torchrl_mixer(mixer):
            inputs = (agent_qs.unsqueeze(-1),)  # (R, T, n, 1)
            if mixer.needs_state:
                inputs += (states.reshape(*lead, *mixer.state_shape),)  # (R, T, *state_shape)
            out = mixer(*inputs)
        else:
            out = mixer(agent_qs, states)
    if not isinstance(out, torch.Tensor) or out.numel() != lead[0] * lead[1]:
        got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ValueError(f"{name}: its forward on agent_qs {tuple(agent_qs.shape)} and states {tuple(states.shape)} returned "
                         f"{got}; res_qmix_target needs one Q_tot per (batch, step), e.g. ({lead[0]}, {lead[1]}, 1)")
    return out.reshape(lead)


GENERIC_CHUNK_ELEMENTS = 1 << 18
"""The generic path's mixer calls hold at most about this many state elements (at least one
joint-action group of B·T rows): 1 MB of float32. Larger calls are slower, not faster: at
n=10, K=16 all 160 groups in one call cost ~1.8x the ~5 groups a call of this bound."""


def subspace_q_tot(mixer: nn.Module, utilities: torch.Tensor, states: torch.Tensor, name: str) -> torch.Tensor:
    """The mixer's own forward on every joint action of the greedy subspace.

    utilities (B, T, n, K, n) (joint action (a, k) per state), states (B, T, S) -> (B, T, n, K).
    Each joint action (a, k) is one (B, T, n) call as in the RES authors' loop; calls are stacked
    on the batch axis, (c·B, T, n), which is the same for any mixer that treats batch rows
    independently (every PyMARL-family mixer does)."""
    b, t, n, k, _ = utilities.shape
    s = states.shape[-1]
    joint = utilities.permute(2, 3, 0, 1, 4).reshape(n * k, b, t, n)  # (n·K, B, T, n), group j = a·K + k
    per_group = max(1, b * t * s)
    chunk = max(1, min(n * k, GENERIC_CHUNK_ELEMENTS // per_group))
    out = []
    for start in range(0, n * k, chunk):
        c = min(chunk, n * k - start)
        q = joint[start:start + c].reshape(c * b, t, n)
        st = states.unsqueeze(0).expand(c, b, t, s).reshape(c * b, t, s)
        out.append(call_mixer(mixer, q, st, name).reshape(c, b, t))
    return torch.cat(out).reshape(n, k, b, t).permute(2, 3, 0, 1)  # (B, T, n, K)


CHECK_STATES = 64
"""How many states the run-time check evaluates the mixer's own forward on: about 1/10 of a
forward at B=32, T=25, where checking every state would cost as much as the hypernetworks
themselves (most of the fused path's time)."""


def _checked_states(real: Optional[torch.Tensor], lead: tuple) -> torch.Tensor:
    """Flat indices of up to CHECK_STATES real states (B, T), spread evenly over the batch:
    every episode region and time step range gets looked at, not only the first rows."""
    index = torch.arange(lead[0] * lead[1]) if real is None else torch.nonzero(real.reshape(-1).cpu()).squeeze(-1)
    if index.numel() > CHECK_STATES:
        index = index[torch.linspace(0, index.numel() - 1, CHECK_STATES).round().long()]
    return index


def check_at_greedy(family: Family, mixer: nn.Module, mix: Optional[QMixWeights], agent_qs: torch.Tensor,
                    greedy: torch.Tensor, states: torch.Tensor, real: Optional[torch.Tensor], name: str) -> None:
    """NotReproduced unless the fused Q_tot of the greedy joint action equals mixer's own forward
    on it, at up to CHECK_STATES real states of (B, T): |fused - forward| <= rtol·(1 + max
    |forward|), rtol 1e-4 in float32 and 1e-9 in float64, far below what a different function
    gives (an extra layer, another activation, weights of either sign), far above rounding."""
    lead = tuple(agent_qs.shape[:2])
    index = _checked_states(real, lead).to(agent_qs.device)
    if index.numel() == 0:
        return
    qg = agent_qs.gather(-1, greedy.unsqueeze(-1)).squeeze(-1).reshape(-1, agent_qs.shape[2])[index]  # (m, n)
    with torch.no_grad():
        if family.kind == "vdn":
            ours = qg.sum(-1)
        else:
            w1, b1, w2, b2 = (t.reshape(lead[0] * lead[1], *t.shape[2:])[index] for t in mix)
            ours = (torch.nn.functional.elu((qg.unsqueeze(-1) * w1).sum(-2) + b1) * w2).sum(-1) + b2  # (m,)
    flat_states = states.reshape(lead[0] * lead[1], states.shape[-1])  # (B·T, S); S may be 0 (a mixer without state)
    theirs = call_mixer(mixer, qg.unsqueeze(0), flat_states[index].unsqueeze(0), name)[0]
    rtol = 1e-4 if agent_qs.dtype == torch.float32 else 1e-9
    worst = float((ours - theirs).abs().max())
    tol = rtol * (1.0 + float(theirs.abs().max()))
    if not worst <= tol:  # NaN fails too
        raise NotReproduced(f"{name}: the fused {family.name} Q_tot of the greedy joint action differs from "
                            f"{type(mixer).__qualname__}'s own forward by up to {worst:.3g} (tolerance {tol:.3g}): "
                            "this mixer does not compute the function the fused kernel assumes")
