"""Type stubs of the native module `res_core._core` (rust/bindings).

Arrays are numpy, C-contiguous, with the leading batch flattened to S states by
`res_core.ops`; every result comes back as an array of the shape given here (S, n, ... in the
module's own fixed dimensions; `res_core.ops` restores the caller's leading batch shape). Float
arrays are float32 or float64 (one dtype per call, the results keep it), masks are uint8 0/1,
actions int64. Errors raise ValueError/TypeError (MemoryError for a refused allocation).
"""

from typing import Optional

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating]
Mix = tuple[FloatArray, FloatArray, FloatArray, FloatArray]

def set_num_threads(threads: int) -> None: ...
def get_num_threads() -> int: ...
def greedy_actions(agent_qs: FloatArray, avail_actions: Optional[npt.NDArray[np.uint8]] = None) -> npt.NDArray[np.int64]:
    """agent_qs (S, n, K), avail (S, n, K) -> (S, n)."""
def subspace_mask(greedy: npt.NDArray[np.int64], n_actions: int, avail_actions: Optional[npt.NDArray[np.uint8]] = None,
                  dedup: bool = False) -> npt.NDArray[np.bool_]:
    """greedy (S, n) -> (S, n, K)."""
def subspace_utilities(agent_qs: FloatArray, greedy: npt.NDArray[np.int64]) -> FloatArray:
    """agent_qs (S, n, K), greedy (S, n) -> (S, n, K, n)."""
def softmax_value(logits: FloatArray, values: FloatArray, beta: float, mask: Optional[npt.NDArray[np.uint8]] = None) -> FloatArray:
    """logits, values, mask (R, M) -> (R,)."""
def qmix_subspace_target(agent_qs: FloatArray, target_agent_qs: FloatArray, mix: Mix, target_mix: Mix, beta: float,
                         avail_actions: Optional[npt.NDArray[np.uint8]] = None,
                         dedup: bool = False) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """agent_qs (S, n, K); mix (w1 (S, n, E), b1 (S, E), w2 (S, E), b2 (S,)) -> (values (S,), greedy (S, n))."""
def vdn_subspace_target(agent_qs: FloatArray, target_agent_qs: FloatArray, beta: float,
                        avail_actions: Optional[npt.NDArray[np.uint8]] = None,
                        dedup: bool = False) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """agent_qs (S, n, K) -> (values (S,), greedy (S, n))."""
def full_space_target(agent_qs: FloatArray, target_agent_qs: FloatArray, mix: Mix, target_mix: Mix, beta: float,
                      max_joint_actions: int = 65536) -> FloatArray:
    """agent_qs (S, n, K); mix as for qmix_subspace_target -> (S,)."""
def discounted_returns(rewards: FloatArray, mask: FloatArray, gamma: float) -> FloatArray:
    """rewards, mask (B, T) -> (B, T)."""
def td_lambda_targets(rewards: FloatArray, terminated: FloatArray, mask: FloatArray, target_qs: FloatArray,
                      gamma: float, td_lambda: float) -> FloatArray:
    """rewards, terminated, mask (B, T-1); target_qs (B, T, A) -> (B, T-1, A)."""
def lambda_returns(rewards: FloatArray, next_values: FloatArray, terminated: FloatArray, mask: FloatArray,
                   gamma: float, td_lambda: float) -> FloatArray:
    """all (B, T) -> (B, T)."""

def gru_forward(gi: FloatArray, h0: FloatArray, weight_hh: FloatArray, bias_hh: FloatArray,
                save: bool) -> tuple[FloatArray, Optional[FloatArray]]:
    """gi (N, T, 3H), h0 (N, H), weight_hh (3H, H), bias_hh (3H) -> (out (N, T, H), saved (N, T, 4H) or None)."""

def gru_backward(dout: FloatArray, dh_last: FloatArray, h0: FloatArray, out: FloatArray, saved: FloatArray,
                 weight_hh: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """dout (N, T, H), dh_last (N, H), h0 (N, H), out (N, T, H), saved (N, T, 4H), weight_hh (3H, H)
    -> (dgi (N, T, 3H), dgh (N·T, 3H): one row per (sequence, step), dh0 (N, H))."""

def drqn_step(inputs: FloatArray, hidden: FloatArray, *params: FloatArray) -> tuple[FloatArray, FloatArray]:
    """inputs (M, I), hidden (M, H), then the eight parameters fc1_weight (H, I), fc1_bias (H),
    weight_ih (3H, H), bias_ih (3H), weight_hh (3H, H), bias_hh (3H), fc2_weight (K, H), fc2_bias (K)
    -> (q (M, K), next hidden (M, H))."""

def drqn_sequence_forward(inputs: FloatArray, h0: FloatArray, *params: FloatArray,
                          save: bool) -> tuple[FloatArray, FloatArray, Optional[FloatArray], Optional[FloatArray]]:
    """inputs (N, T, I), h0 (N, H), the eight parameters as for drqn_step -> (q (N, T, K), out (N, T, H),
    activations (N, T, H) and gates (N, T, 4H) if save else None)."""

def drqn_sequence_backward(dq: FloatArray, dh_last: FloatArray, inputs: FloatArray, h0: FloatArray,
                           *params: FloatArray, activations: FloatArray, out: FloatArray, gates: FloatArray,
                           input_grad: bool) -> tuple[Optional[FloatArray], FloatArray, tuple[FloatArray, ...]]:
    """dq (N, T, K), dh_last (N, H), the forward's arguments and saved arrays (N, T, H), (N, T, H),
    (N, T, 4H) -> (dx (N, T, I) if input_grad else None, dh0 (N, H), the eight parameter gradients:
    a tuple in the parameters' order, each of its parameter's shape, views of one buffer)."""

def particle_step(pos: npt.NDArray[np.float64], vel: npt.NDArray[np.float64],
                  actions: npt.NDArray[np.int64], force_table: npt.NDArray[np.float64],
                  contact_dist: npt.NDArray[np.float64], max_speed: npt.NDArray[np.float64],
                  ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64],
                             npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """One physics step of N particle worlds, bit-identical to ``res_core.envs.paper.physics``.

    pos (N, Ne, 2), vel (N, Na, 2) float64, actions (N, Na) int64 in [0, K), force_table
    (Na, K, 2), contact_dist (Na, nC) = s_a + s_b of the collider prefix (nC = 0: no contacts),
    max_speed (Na,) float64 (+inf: no cap), all C-contiguous -> (pos (N, Ne, 2), vel (N, Na, 2),
    rel (N, Na, Ne, 2) = p_j − p_a, dist (N, Na, Ne)) after the step:
    F_a = T[a, u_a] − Σ_b C·(p_b − p_a)/r_ab·k·logaddexp(0, −(r_ab − r_min)/k),
    v_a = 0.75·v_a + F_a·dt, capped to max_speed, p_a += v_a·dt (spec §1.3-§1.5)."""
