"""Independent float64 references for the TorchRL integration's tests: the RES value of next
states by brute force through a TorchRL mixer's own forward, in TorchRL's calling convention
(chosen_action_value (*B, n, 1)[, state (*B, *state_shape)]) -> (*B, 1), one state at a time."""
from __future__ import annotations

import copy
import math

import torch


def mixer_value(mixer, chosen, state):
    """A TorchRL mixer's own forward on one joint action: chosen (n,), state (*state_shape) or None."""
    inputs = (chosen.reshape(1, -1, 1),)
    if mixer.needs_state:
        inputs += (state.unsqueeze(0),)
    return float(mixer(*inputs).reshape(()))


@torch.no_grad()
def res_next_values(q, tq, mixer, target_mixer, states, avail, beta):
    """float64 brute force, q/tq (M, n, K), states (M, *state_shape) or None, avail (M, n, K) or
    None: g = argmax of q over available actions (first maximum); for every agent a and available
    action k the joint action (k for a, g for the others); logits from `mixer` on q, values from
    `target_mixer` on tq; sum_j exp(beta·(l_j - max l)) v_j / sum_j exp(beta·(l_j - max l)).
    Returns (M,) float64."""
    mixer64, target64 = copy.deepcopy(mixer).double(), copy.deepcopy(target_mixer).double()
    q, tq = q.double(), tq.double()
    m, n, k = q.shape
    av = torch.ones(q.shape, dtype=torch.bool) if avail is None else avail.bool()
    out = torch.zeros(m, dtype=torch.float64)
    for i in range(m):
        state = None if states is None else states[i].double()
        greedy = q[i].masked_fill(~av[i], -math.inf).argmax(-1)
        logits, values = [], []
        for a in range(n):
            for action in range(k):
                if not av[i, a, action]:
                    continue
                joint = greedy.clone()
                joint[a] = action
                rows = torch.arange(n)
                logits.append(beta * mixer_value(mixer64, q[i, rows, joint], state))
                values.append(mixer_value(target64, tq[i, rows, joint], state))
        top = max(logits)
        w = [math.exp(x - top) for x in logits]
        out[i] = sum(wj * vj for wj, vj in zip(w, values)) / sum(w)
    return out


@torch.no_grad()
def max_next_values(q, tq, target_mixer, states, avail):
    """float64: target_mixer(tq at argmax of q over available actions), (M,)."""
    target64 = copy.deepcopy(target_mixer).double()
    q, tq = q.double(), tq.double()
    av = torch.ones(q.shape, dtype=torch.bool) if avail is None else avail.bool()
    greedy = q.masked_fill(~av, -math.inf).argmax(-1)  # (M, n)
    chosen = tq.gather(-1, greedy.unsqueeze(-1)).squeeze(-1)  # (M, n)
    return torch.tensor([mixer_value(target64, chosen[i], None if states is None else states[i].double())
                         for i in range(q.shape[0])], dtype=torch.float64)
