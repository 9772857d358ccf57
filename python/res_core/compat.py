"""Adapters for PyMARL-family code (PyMARL, EPyMARL, pymarl2, the RES authors' learner).

The RES authors' learner computes the softmax target with a Python loop over agents and
actions, calling the whole mixer (hypernetworks included) for every joint action of the greedy
subspace. With res_core the hypernetworks run once per network and the subspace is handled by
the fused kernel:

    mix = pymarl_qmix_weights(self.mixer, batch["state"][:, 1:])
    target_mix = pymarl_qmix_weights(self.target_mixer, batch["state"][:, 1:])
    target_max_qvals, _ = res_core.qmix_subspace_target(
        mac_out_detach[:, 1:], target_mac_out, mix, target_mix, beta,
        avail_actions=avail_actions[:, 1:])
"""

from __future__ import annotations

import torch
from torch import nn

from ._validate import QMixWeights

__all__ = ["pymarl_qmix_weights"]

_REQUIRED = ("hyper_w_1", "hyper_b_1", "hyper_w_final", "V")


def pymarl_qmix_weights(mixer: nn.Module, states: torch.Tensor, *, abs_weights: bool = True) -> QMixWeights:
    """Per-state mixing weights of a PyMARL-style `QMixer`, for the fused res_core kernels.

    The mixer needs PyMARL's modules `hyper_w_1` (state -> n·E, one or two layers),
    `hyper_b_1` (state -> E), `hyper_w_final` (state -> E, one or two layers) and `V`
    (state -> 1). Its forward pass is Q_tot = elu(q·|W1(s)| + b1(s))·|w_final(s)| + V(s),
    which is exactly `QMixWeights(|W1(s)|, b1(s), |w_final(s)|, V(s))`.

    Args:
        mixer: the QMixer (current or target network).
        states: (..., state_dim) float32/float64, e.g. PyMARL's batch["state"][:, 1:] (B, T, S).
        abs_weights: take |.| of the hypernetwork weights (QMIX's monotonicity); pymarl2's
            `abs=False` mixers pass False.
    Returns:
        QMixWeights with w1 (..., n, E), b1 (..., E), w2 (..., E), b2 (...), computed without grad.
    """
    missing = [m for m in _REQUIRED if not isinstance(getattr(mixer, m, None), nn.Module)]
    if missing:
        raise TypeError(f"mixer: expected a PyMARL-style QMixer with modules {_REQUIRED}, missing {missing}")
    if not isinstance(states, torch.Tensor) or not states.is_floating_point():
        raise TypeError(f"states: expected a float tensor (..., state_dim), got {type(states).__name__}")
    lead = tuple(states.shape[:-1])
    flat = states.reshape(-1, states.shape[-1])  # (S, state_dim)
    with torch.no_grad():
        b1 = mixer.hyper_b_1(flat)  # (S, E)
        embed = b1.shape[-1]
        w1 = mixer.hyper_w_1(flat)  # (S, n·E)
        if w1.shape[-1] % embed:
            raise ValueError(f"mixer: hyper_w_1 gives {w1.shape[-1]} outputs, not a multiple of the embedding size {embed}")
        n = w1.shape[-1] // embed
        w2 = mixer.hyper_w_final(flat)  # (S, E)
        b2 = mixer.V(flat)  # (S, 1)
        if abs_weights:
            w1, w2 = w1.abs(), w2.abs()
    return QMixWeights(
        w1.reshape(*lead, n, embed),  # (..., n, E)
        b1.reshape(*lead, embed),  # (..., E)
        w2.reshape(*lead, embed),  # (..., E)
        b2.reshape(lead),  # (...)
    )
