"""The authors' particle physics (spec §1), vectorised over N environments in float64.

Every function follows the floating-point operation order of the fork's ``core.py`` as the spec
writes it, so that replays are bit-exact:

* action force ``F = (m·accel)·(accel·δ(a))``, or ``m·(5·δ(a))`` without ``accel`` (§1.3);
* soft contact ``f = C·Δ/r·pen`` with ``pen = k·logaddexp(0, −(r − r_min)/k)``, accumulated onto the
  action force pair by pair in lexicographic entity order (§1.4);
* integration ``v ← 0.75·v; v ← v + F·dt; clip speed (divide, then multiply); p ← p + v·dt``,
  velocity first (§1.5).

This numpy version is the readable reference (``PaperVecEnv(..., physics="numpy")``). The default
step is its Rust transcription, ``_core.particle_step`` (rust/kernels/src/particle.rs), with the
same constants and operation order; tests/test_particle_native.py checks the two bit for bit.

Shape symbols: N environments, Na agents, Ne entities (agents first, then landmarks), K actions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DT",
    "DAMPING",
    "CONTACT_FORCE",
    "CONTACT_MARGIN",
    "MASS",
    "DEFAULT_GAIN",
    "DIRECTIONS",
    "action_force_table",
    "pairwise_geometry",
    "add_contact_forces",
    "integrate",
    "ordered_sum",
    "SOFTPLUS_ZERO_BELOW",
]

DT: float = 0.1  #: s per env step
DAMPING: float = 0.25  #: velocity is multiplied by (1 − DAMPING) each step
CONTACT_FORCE: float = 100.0  #: C, m·u/s² per u of penetration
CONTACT_MARGIN: float = 0.001  #: k, u
MASS: float = 1.0  #: every entity's mass (so F/m = F exactly and the contact mass ratios are 1)
DEFAULT_GAIN: float = 5.0  #: action gain of agents without ``accel``

#: (5, 2) float64, the movement direction δ(a) of the fork encoding (spec §1.3 / §2):
#: 0 no-op, 1 +x, 2 −x, 3 +y, 4 −y.
DIRECTIONS: np.ndarray = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)
DIRECTIONS.setflags(write=False)


def action_force_table(accel: np.ndarray, movable: np.ndarray, n_actions: int) -> np.ndarray:
    """Force of every (agent, action) pair, spec §1.3.

    Args:
        accel: (Na,) float64, each agent's ``accel``; NaN = unset (gain 5, no second factor).
        movable: (Na,) bool; immovable agents get a zero force row (it is never used).
        n_actions: K. For movable agents K must be 5 (the movement codes).

    Returns:
        (Na, K, 2) float64: ``(m·accel)·(accel·δ(a))`` if accel is set, else ``m·(5·δ(a))``.
        The factors are small integers, so every entry is an exact integer (9δ, 16δ, 5δ).
    """
    table = np.zeros((accel.shape[0], n_actions, 2), dtype=np.float64)  # (Na, K, 2)
    for i, (acc, mov) in enumerate(zip(accel.tolist(), movable.tolist())):
        if not mov:
            continue
        if n_actions != DIRECTIONS.shape[0]:
            raise ValueError(f"movable agents need {DIRECTIONS.shape[0]} actions, got {n_actions}")
        if np.isnan(acc):
            table[i] = MASS * (DEFAULT_GAIN * DIRECTIONS)
        else:
            table[i] = (MASS * acc) * (acc * DIRECTIONS)
    table.setflags(write=False)
    return table


def pairwise_geometry(pos: np.ndarray, n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's offsets to every entity, and their distances (spec §0).

    Args:
        pos: (N, Ne, 2) float64 positions; entities 0..n_agents−1 are the agents.
        n_agents: Na.

    Returns:
        ``(rel, dist)``: rel (N, Na, Ne, 2) with ``rel[:, i, j] = p_j − p_i`` (what agent i
        observes of entity j), and dist (N, Na, Ne) with ``dist = sqrt(Δx² + Δy²)`` (exact zeros
        at j = i). Because IEEE subtraction is sign-symmetric, ``rel[:, i, j] = −(p_i − p_j)``
        exactly and ``dist[:, i, j]`` is bitwise the fork's ``d(i, j)`` and ``d(j, i)``.
    """
    rel = pos[:, None, :, :] - pos[:, :n_agents, None, :]  # (N, Na, Ne, 2)
    dx = rel[..., 0]  # (N, Na, Ne)
    dy = rel[..., 1]
    dist = np.sqrt(dx * dx + dy * dy)  # (N, Na, Ne)
    return rel, dist


def add_contact_forces(
    force: np.ndarray,
    rel: np.ndarray,
    dist: np.ndarray,
    n_colliders: int,
    contact_dist: np.ndarray,
    self_pair_one: np.ndarray,
) -> np.ndarray:
    """Action force plus the soft contact forces on every agent, spec §1.4.

    The colliding entities must be entities ``0..n_colliders-1`` and include every agent (true for
    tag and world, where all agents are movable and collide). For agent a, the fork visits its
    pairs in lexicographic order, i.e. its partners b in increasing entity index; the term of pair
    (a, b) on a is ``+f(p_a − p_b)`` when a < b and ``−f(p_b − p_a)`` when b < a, and both equal
    ``−C·rel[a, b]/r·pen`` exactly (``rel[a, b] = p_b − p_a``; every operation is sign-symmetric).
    So ``F_a − g(b=0) − g(b=1) − ...`` with ``g = C·rel/r·pen``, a sequential fold over the
    partners in index order, reproduces the fork's running sum bit for bit. The self term b = a is
    an exact 0 (``rel`` is 0 and the distance is replaced by 1). The mass ratios are 1.0 (§1.1).

    Args:
        force: (N, Na, 2) float64 action forces (:func:`action_force_table` rows).
        rel, dist: from :func:`pairwise_geometry` of the pre-step positions.
        n_colliders: number of colliding entities (a prefix of the entity order).
        contact_dist: (Na, n_colliders) float64, ``r_min = s_a + s_b``.
        self_pair_one: (Na, n_colliders) float64, 1.0 where b == a, else 0.0.

    Returns:
        (N, Na, 2) float64 total force on each agent.
    """
    d = rel[:, :, :n_colliders]  # (N, Na, nC, 2), p_b − p_a
    r = dist[:, :, :n_colliders]  # (N, Na, nC)
    x = -(r - contact_dist) / CONTACT_MARGIN  # (N, Na, nC)
    near = x > SOFTPLUS_ZERO_BELOW  # (N, Na, nC); elsewhere logaddexp(0, x) is exactly 0
    pen = np.zeros_like(x)
    pen[near] = np.logaddexp(0.0, x[near]) * CONTACT_MARGIN
    g = CONTACT_FORCE * d / (r + self_pair_one)[..., None] * pen[..., None]  # (N, Na, nC, 2)
    total = force.copy()  # (N, Na, 2)
    for b in range(n_colliders):
        # the fork's `p_force[a] = f_a + p_force[a]`, partner by partner (f_a = −g)
        np.subtract(total, g[:, :, b], out=total)
    return total


#: logaddexp(0, x) = log1p(exp(x)) is exactly +0.0 for x < −745.2 (exp underflows to 0), so the
#: contact penetration is only evaluated above this (conservative) bound.
SOFTPLUS_ZERO_BELOW: float = -750.0


def ordered_sum(terms: np.ndarray) -> np.ndarray:
    """``((t_0 + t_1) + t_2) + ...`` over the last axis: a strictly sequential left fold.

    Unlike ``np.sum`` (pairwise), this rounds exactly like the scenario code's chain of
    ``rew += ...`` statements. (``np.add.accumulate`` would too, but it loops over every other
    index in C, which is slower for these short folds.) ``terms`` (..., K) -> (...).
    """
    acc = terms[..., 0].copy()
    for k in range(1, terms.shape[-1]):
        np.add(acc, terms[..., k], out=acc)
    return acc


def integrate(
    pos: np.ndarray,
    vel: np.ndarray,
    force: np.ndarray,
    max_speed: np.ndarray,
    cap_divisor_one: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One integration step of the movable agents, spec §1.5 (velocity first).

    ``v ← v·(1 − damping)``, ``v ← v + (F/m)·dt``, then if ``|v| > max_speed``:
    ``v ← v / sqrt(vx² + vy²) · max_speed``; finally ``p ← p + v·dt`` with the new velocity.

    Args:
        pos: (N, Na, 2) float64 agent positions before the step.
        vel: (N, Na, 2) float64 agent velocities before the step.
        force: (N, Na, 2) float64 total forces.
        max_speed: (Na,) float64 speed caps, +inf for no cap.
        cap_divisor_one: (Na,) float64, the cap with +inf replaced by 1.0 (keeps the unused
            branch of the select finite).

    Returns:
        ``(new_pos, new_vel)``, both (N, Na, 2) float64.
    """
    v = vel * (1.0 - DAMPING)  # (N, Na, 2)
    v = v + (force / MASS) * DT
    vx = v[..., 0]  # (N, Na)
    vy = v[..., 1]
    speed = np.sqrt(vx * vx + vy * vy)  # (N, Na)
    over = speed > max_speed  # (N, Na); never true for an uncapped agent (cap = inf)
    if over.any():
        safe_speed = np.where(over, speed, 1.0)  # (N, Na)
        capped = v / safe_speed[..., None] * cap_divisor_one[:, None]  # (N, Na, 2)
        v = np.where(over[..., None], capped, v)
    return pos + v * DT, v
