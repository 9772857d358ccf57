"""PyMARL's optimiser step (norm clipping + RMSprop) over parameters stored in one flat buffer.

PyMARL-family learners clip the gradient norm and step ``torch.optim.RMSprop`` over the agent's
and the mixer's ~20 parameter tensors. On CPU, even with ``foreach=True``, every stage of both is
one kernel per tensor (~0.6 ms per update at the paper's sizes, 4 % of a learner update). Here
the parameters, their gradients and RMSprop's running mean of squares each live in one contiguous
buffer (the module parameters become views of it), so every stage is one kernel over all of them.

The arithmetic is the same, element by element and in the same order, as
``clip_grad_norm_(params, max_norm, foreach=True)`` followed by
``torch.optim.RMSprop(params, lr, alpha, eps, foreach=True).step()``; the parameters stay bit
for bit what those give (tests/test_flat_rmsprop.py runs both side by side):

    total = ‖(‖g_1‖, ..., ‖g_P‖)‖₂,   g ← g · min(max_norm / (total + 1e-6), 1)
    v ← alpha·v + (1 − alpha)·g²,     p ← p − lr · g / (sqrt(v) + eps)

The state dict has the format of ``torch.optim.RMSprop.state_dict()``, so checkpoints written
by either load into the other.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

__all__ = ["FlatRMSprop"]


class FlatRMSprop:
    """Gradient clipping and RMSprop (no momentum, not centred, no weight decay) on flat storage.

    Args:
        params: the parameters (float32 or float64 leaf tensors of one dtype and device, each
            requiring grad, none repeated). Their ``.data`` is moved into one buffer and their
            ``.grad`` becomes a view of another: do not replace either (``module.to(...)``,
            ``p.grad = None``); :meth:`step` checks and raises RuntimeError if that happened.
        lr, alpha, eps: RMSprop's learning rate, smoothing constant and epsilon (PyMARL's ``lr``,
            ``optim_alpha``, ``optim_eps``).

    Use per update: :meth:`zero_grad`, ``loss.backward()``, :meth:`clip_grad_norm_`, :meth:`step`.
    """

    def __init__(self, params: Sequence[torch.Tensor], lr: float, alpha: float, eps: float) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("params: expected at least one parameter")
        first = self.params[0]
        seen: set[int] = set()
        for i, p in enumerate(self.params):
            if not isinstance(p, torch.Tensor) or not p.is_leaf or not p.requires_grad:
                raise ValueError(f"params[{i}]: expected a leaf tensor that requires grad")
            if p.dtype not in (torch.float32, torch.float64) or p.dtype != first.dtype or p.device != first.device:
                raise ValueError(f"params[{i}]: expected float32/float64 on one device like params[0] "
                                 f"({first.dtype}, {first.device}), got {p.dtype} on {p.device}")
            if id(p) in seen:
                raise ValueError(f"params[{i}]: the same parameter is listed twice")
            seen.add(id(p))
        if not (lr >= 0.0 and 0.0 <= alpha and eps >= 0.0):
            raise ValueError(f"lr, alpha, eps: expected lr >= 0, alpha >= 0, eps >= 0, got {lr}, {alpha}, {eps}")
        self.lr, self.alpha, self.eps = float(lr), float(alpha), float(eps)
        total = sum(p.numel() for p in self.params)
        like = dict(dtype=first.dtype, device=first.device)
        self.flat_param = torch.empty(total, **like)  # (P,) every parameter, in order
        self.flat_grad = torch.zeros(total, **like)  # (P,) their gradients
        self.square_avg = torch.zeros(total, **like)  # (P,) RMSprop's running mean of g²
        self.steps = 0
        self._slices: list[tuple[int, int]] = []
        offset = 0
        with torch.no_grad():
            for p in self.params:
                n = p.numel()
                self.flat_param[offset:offset + n].copy_(p.reshape(-1))
                p.data = self.flat_param[offset:offset + n].view_as(p)
                p.grad = self.flat_grad[offset:offset + n].view_as(p)
                self._slices.append((offset, n))
                offset += n
        self._grads = [p.grad for p in self.params]
        self._data_ptrs = [p.data_ptr() for p in self.params]
        self._grad_ptrs = [g.data_ptr() for g in self._grads]

    # ------------------------------------------------------------------ the update
    def zero_grad(self) -> None:
        """Set every gradient to zero (in place: backward then accumulates into the flat buffer)."""
        self.flat_grad.zero_()

    @torch.no_grad()
    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """Scale the gradients as ``torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=True)``.

        Returns the total 2-norm before clipping (0-dim tensor), the same value torch returns.
        """
        self._check_links()
        total = torch.nn.utils.get_total_norm(self._grads, 2.0, foreach=True)  # norm of the per-tensor norms
        coef = torch.clamp(float(max_norm) / (total + 1e-6), max=1.0)
        self.flat_grad.mul_(coef)
        return total

    @torch.no_grad()
    def step(self) -> None:
        """One RMSprop step on every parameter (the module docstring's update)."""
        self._check_links()
        g = self.flat_grad
        self.square_avg.mul_(self.alpha).addcmul_(g, g, value=1 - self.alpha)
        avg = self.square_avg.sqrt().add_(self.eps)
        self.flat_param.addcdiv_(g, avg, value=-self.lr)
        self.steps += 1

    def _check_links(self) -> None:
        for i, p in enumerate(self.params):
            if p.data_ptr() != self._data_ptrs[i] or p.grad is None or p.grad.data_ptr() != self._grad_ptrs[i]:
                raise RuntimeError(
                    f"FlatRMSprop: params[{i}] no longer lives in the optimiser's buffers (its .data or .grad "
                    f"was replaced, e.g. by module.to(), zero_grad(set_to_none=True) or p.grad = None)")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The state in ``torch.optim.RMSprop.state_dict()``'s format (per-parameter square_avg, step)."""
        state: dict[int, dict[str, torch.Tensor]] = {}
        if self.steps > 0:  # torch creates a parameter's state at its first step
            for i, (p, (o, n)) in enumerate(zip(self.params, self._slices)):
                state[i] = {"step": torch.tensor(float(self.steps)),
                            "square_avg": self.square_avg[o:o + n].view_as(p).clone()}
        group = {"lr": self.lr, "momentum": 0, "alpha": self.alpha, "eps": self.eps, "centered": False,
                 "weight_decay": 0, "capturable": False, "foreach": True, "maximize": False,
                 "differentiable": False, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Load a state written by :meth:`state_dict` or by ``torch.optim.RMSprop`` over the same params."""
        groups = sd.get("param_groups")
        if not isinstance(groups, list) or len(groups) != 1 or len(groups[0].get("params", ())) != len(self.params):
            raise ValueError(f"optimiser state: expected one parameter group of {len(self.params)} parameters")
        g = groups[0]
        if g.get("momentum", 0) or g.get("centered", False) or g.get("weight_decay", 0):
            raise ValueError("optimiser state: momentum, centered and weight_decay are not supported")
        state = sd.get("state", {})
        if not state:
            self.square_avg.zero_()
            self.steps = 0
            return
        steps = set()
        with torch.no_grad():
            for i, (p, (o, n)) in enumerate(zip(self.params, self._slices)):
                entry = state.get(i)
                if entry is None or tuple(entry["square_avg"].shape) != tuple(p.shape):
                    raise ValueError(f"optimiser state: parameter {i} is missing or has another shape than {tuple(p.shape)}")
                self.square_avg[o:o + n].copy_(entry["square_avg"].reshape(-1))
                steps.add(int(float(entry["step"])))
        if len(steps) != 1:
            raise ValueError(f"optimiser state: parameters were stepped different numbers of times {sorted(steps)}")
        self.steps = steps.pop()
