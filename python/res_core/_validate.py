"""Argument checks shared by `res_core.ops` and `res_core.reference`.

Every check raises `TypeError` (wrong type or dtype) or `ValueError` (wrong shape or value) with
a message that names the argument and shows what it got. The Rust side checks again whatever its
memory safety depends on; these checks exist so that the message is clear and the same for both
backends.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple, Optional, Sequence

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)
BACKENDS = ("auto", "rust", "torch")


class QMixWeights(NamedTuple):
    """Per-state QMIX mixing weights, already non-negative where QMIX requires it.

    Q_tot(q) = elu(q·w1 + b1)·w2 + b2, for agent utilities q of shape (..., n).

    Attributes:
        w1: (..., n, E) first-layer weights (|hyper_w_1(s)| in QMIX).
        b1: (..., E) first-layer bias (hyper_b_1(s)).
        w2: (..., E) second-layer weights (|hyper_w_final(s)|).
        b2: (...) output bias (V(s)).
    """

    w1: torch.Tensor
    b1: torch.Tensor
    w2: torch.Tensor
    b2: torch.Tensor


def shape_str(t: torch.Tensor) -> str:
    return str(tuple(t.shape))


def float_tensor(t: object, name: str, dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """`t` as a detached float32/float64 tensor (of `dtype`, if given)."""
    t = check_float_tensor(t, name, dtype)
    # detach() costs a new tensor object (~0.7 µs) and is only needed when autograd tracks `t`.
    return t.detach() if t.requires_grad else t


def check_float_tensor(t: object, name: str, dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """`t`, checked to be a float32/float64 tensor (of `dtype`, if given); its autograd history kept."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name}: expected dtype float32 or float64, got {t.dtype} (shape {shape_str(t)})")
    if dtype is not None and t.dtype != dtype:
        raise TypeError(f"{name}: dtype {t.dtype} differs from the leading argument's {dtype}")
    return t


def flag_tensor(t: object, name: str, like: torch.Tensor) -> torch.Tensor:
    """A mask/terminated tensor (bool, integer or float32/64) as `like`'s float dtype, detached."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.is_floating_point() and t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name}: expected bool, integer, float32 or float64, got {t.dtype}")
    if t.is_complex():
        raise TypeError(f"{name}: expected a real tensor, got {t.dtype}")
    return t.detach().to(like.dtype)


def agent_qs_tensor(t: object, name: str, dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Agent utilities (..., n, K) with n >= 1 and K >= 1."""
    t = float_tensor(t, name, dtype)
    if t.dim() < 2:
        raise ValueError(f"{name}: expected shape (..., n, K) with at least 2 dimensions, got {shape_str(t)}")
    if t.shape[-2] == 0 or t.shape[-1] == 0:
        raise ValueError(f"{name}: n (agents) and K (actions) must be >= 1, got shape {shape_str(t)}")
    return t


def same_shape(t: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str) -> None:
    if t.shape != ref.shape:
        raise ValueError(f"{name}: shape {shape_str(t)} differs from {ref_name}'s {shape_str(ref)}")


def avail_tensor(avail: object, agent_qs: torch.Tensor, *, each_agent: bool = True) -> Optional[torch.Tensor]:
    """`avail_actions` as a bool tensor of agent_qs' shape; with `each_agent`, also checks that
    every agent has an available action (`check_each_agent_has_action`). The Rust kernels check
    that themselves, so the Rust path skips it (a full pass over the mask: ~1 ms at SMAC size)."""
    if avail is None:
        return None
    if not isinstance(avail, torch.Tensor):
        raise TypeError(f"avail_actions: expected a torch.Tensor, got {type(avail).__name__}")
    if avail.is_floating_point() or avail.is_complex():
        raise TypeError(f"avail_actions: expected a bool or integer tensor, got {avail.dtype}")
    same_shape(avail, "avail_actions", agent_qs, "agent_qs")
    avail = avail.detach()
    if avail.dtype != torch.bool:
        avail = avail != 0
    if each_agent:
        check_each_agent_has_action(avail)
    return avail


def check_each_agent_has_action(avail: Optional[torch.Tensor]) -> None:
    """Raises ValueError naming the first (batch index, agent) of bool `avail` (..., n, K) with
    no available action (nothing to check for None)."""
    if avail is None:
        return
    none = ~avail.any(dim=-1)  # (..., n)
    if none.any():
        first = torch.nonzero(none)[0].tolist()
        batch, agent = tuple(first[:-1]), first[-1]
        raise ValueError(f"avail_actions: agent {agent} at batch index {batch} has no available action")


def mix_weights(mix: object, name: str, agent_qs: torch.Tensor) -> QMixWeights:
    """Checks `mix` against agent_qs (..., n, K): w1 (..., n, E), b1 (..., E), w2 (..., E), b2 (...)."""
    if not (isinstance(mix, tuple) and len(mix) == 4):
        raise TypeError(f"{name}: expected QMixWeights(w1, b1, w2, b2), got {type(mix).__name__}")
    # Shapes as plain tuples: torch.Size slicing costs ~0.4 µs a time, and this runs every call.
    q_shape = tuple(agent_qs.shape)
    w1, b1, w2, b2 = (float_tensor(t, f"{name}.{field}", agent_qs.dtype) for t, field in zip(mix, QMixWeights._fields))
    w1_shape = tuple(w1.shape)
    if len(w1_shape) != len(q_shape) or w1_shape[:-1] != q_shape[:-1] or w1_shape[-1] == 0:
        raise ValueError(f"{name}.w1: expected shape {q_shape[:-1]} + (E,) with E >= 1 to match agent_qs {q_shape}, got {w1_shape}")
    e, lead = w1_shape[-1], q_shape[:-2]
    for field, t, want in (("b1", b1, lead + (e,)), ("w2", w2, lead + (e,)), ("b2", b2, lead)):
        if tuple(t.shape) != want:
            raise ValueError(f"{name}.{field}: expected shape {want} (agent_qs {q_shape}, E={e}), got {shape_str(t)}")
    return QMixWeights(w1, b1, w2, b2)


def scalar(value: object, name: str) -> float:
    """A real number given as a Python/numpy scalar or a one-element tensor."""
    if type(value) is float:  # the common case, before the slower ABC check below
        return value
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_complex():
        return float(value.item())
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    return float(value)


def check_beta(beta: object, dtype: Optional[torch.dtype] = None) -> float:
    """beta, finite and >= 0, and finite in `dtype` if given (1e39 is infinite in float32).

    Any such beta is safe: both backends compute softmax(beta·l) as exp(beta·(l - max l)), never
    beta·l, which may overflow; a huge beta gives the limit, the mean value at the largest logits.
    """
    value = scalar(beta, "beta")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"beta: expected a finite number >= 0, got {value}")
    if dtype is not None and value > torch.finfo(dtype).max:
        raise ValueError(f"beta: {value} is not finite in {dtype} (at most {torch.finfo(dtype).max})")
    return value


def check_unit(value: object, name: str) -> float:
    x = scalar(value, name)
    if not (0.0 <= x <= 1.0):
        raise ValueError(f"{name}: expected a number in [0, 1], got {x}")
    return x


def time_major_pair(rewards: object, mask: object, names: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards (B, T) or (B, T, 1) and a same-shaped flag tensor, both as (B, T)."""
    r = float_tensor(rewards, names[0])
    if r.dim() not in (2, 3) or (r.dim() == 3 and r.shape[2] != 1):
        raise ValueError(f"{names[0]}: expected shape (B, T) or (B, T, 1), got {shape_str(r)}")
    m = flag_tensor(mask, names[1], r)
    same_shape(m, names[1], r, names[0])
    return r.reshape(r.shape[0], r.shape[1]), m.reshape(r.shape[0], r.shape[1])


def backend_for(backend: object, *tensors: torch.Tensor) -> str:
    """Resolves `backend` to "rust" or "torch" from the tensors' device."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend != "torch" and all(t.is_cpu for t in tensors):
        return "rust"
    devices = {t.device for t in tensors}
    if len(devices) > 1:
        raise ValueError(f"all tensors must be on one device, got {sorted(str(d) for d in devices)}")
    on_cpu = all(d.type == "cpu" for d in devices)
    if backend == "rust" and not on_cpu:
        raise ValueError(f"backend='rust' runs on CPU tensors only, got a tensor on {devices.pop()}; use backend='torch' or 'auto'")
    if backend == "auto":
        return "rust" if on_cpu else "torch"
    return str(backend)
