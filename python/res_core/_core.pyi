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

SMAX_MAPS: list[str]
"""The SMAX maps of JaxMARL's table without SMACv2, in its order: 3m, 2s3z, 25m, 3s5z, 8m, ..."""

class SmaxBatch:
    """N battles of one SMAX map in lockstep: JaxMARL 0.2.0's HeuristicEnemySMAX with its
    defaults, natively (rust/kernels/src/smax.rs); a seed gives jaxmarl's episode of
    jax.random.PRNGKey(seed). U = n_allies + n_enemies units, allies first; K = n_enemies + 5."""

    n_envs: int
    map_name: str
    n_allies: int
    n_enemies: int
    n_actions: int
    obs_dim: int
    state_dim: int
    episode_limit: int
    unit_types: list[int]
    unit_weapon_cooldowns: list[float]
    """each unit's weapon cooldown in seconds (its type's), allies first"""
    map_size: float
    """the square map's side, 32"""
    n_unit_types: int
    """6: marine, marauder, stalker, zealot, zergling, hydralisk"""

    def __init__(self, map_name: str, n_envs: int) -> None: ...
    def reset(self, seeds: npt.NDArray[np.int64], mask: Optional[npt.NDArray[np.bool_]] = None) -> None:
        """seeds (N,) int64 in [0, 2**32 - 1]: key = PRNGKey(seed); key, k = split(key); reset(k).
        mask (N,) bool: only the envs where it is true restart (every seed is checked)."""
    def step(self, actions: npt.NDArray[np.int64], check_avail: bool = True
             ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """actions (N, n_allies) int64 in [0, K), available unless check_avail is False (jaxmarl runs
        any) -> (reward (N,) float32, done (N,), battle_over (N,), won (N,) bool). Ended episodes
        ignore their actions (reward 0)."""
    def observe(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """-> (obs (N, n_allies, obs_dim) float32, world_state (N, 12·U) float32, avail (N, n_allies, K) bool)."""
    def units(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_],
                             npt.NDArray[np.float32], npt.NDArray[np.int64]]:
        """-> (positions (N, U, 2), health (N, U), alive (N, U) bool, weapon cooldowns (N, U), step (N,) int64)."""

def jax_prng_key(seed: int) -> npt.NDArray[np.uint32]:
    """jax.random.PRNGKey(seed), seed in [0, 2**32 - 1] -> (2,) uint32 = (0, seed)."""
def jax_split(key: npt.NDArray[np.uint32], num: int) -> npt.NDArray[np.uint32]:
    """jax.random.split(key, num) (partitionable threefry): key (2,) -> (num, 2); key i = threefry2x32(key, (hi(i), lo(i)))."""
def jax_bits(key: npt.NDArray[np.uint32], n: int) -> npt.NDArray[np.uint32]:
    """jax.random.bits(key, (n,)) -> (n,) uint32: x0 ^ x1 of threefry2x32(key, (hi(i), lo(i)))."""
def jax_uniform(key: npt.NDArray[np.uint32], n: int, minval: float, maxval: float) -> npt.NDArray[np.float32]:
    """jax.random.uniform(key, (n,), float32, minval, maxval): max(lo, fma(f, hi - lo, lo)), f = bits >> 9 | 0x3F800000 as float - 1."""
def jax_choice(key: npt.NDArray[np.uint32], p: npt.NDArray[np.float32]) -> int:
    """jax.random.choice(key, len(p), p=p): the first i with cumsum(p)[-1]·(1 - uniform(key)) <= cumsum(p)[i]."""
def jax_categorical(key: npt.NDArray[np.uint32], logits: npt.NDArray[np.float32]) -> int:
    """jax.random.categorical(key, logits): argmax(logits - log(-log(uniform(key, tiny, 1)))); equal to jax's except on near-ties."""
