"""Hand-written and random opponents of the four particle tasks, one vectorised implementation for
both suites (the paper's fork and mpe2 share every observation slice these policies read; they
differ in the action encoding and in mpe2 world's forests).

Every policy acts on the opponents' own observations stacked as ``obs (N, nO, dO) float32`` and
returns ``(N, nO) int64`` actions in its suite's encoding. Its randomness is drawn per episode at
``reset(stream_seeds (N,), n_steps)`` (``draw_per_episode``), so an episode does not depend on the
others beside it::

    policy.reset(stream_seeds, n_steps)
    policy.act(obs, t) -> actions

Scripted policies (the constants below give the numbers):

* ``predator_prey`` prey (obs [vel 0:2, pos 2:4, landmarks 4:8, predators 8:14]): with probability
  PREY_FLEE_PROB flee the nearest predator, pushed back beyond ARENA_SOFT_EDGE; else a uniformly
  random action.
* ``world`` good agents (pos 2:4, food 6:10, predators 14:22): with probability EVADER_SCRIPTED_PROB
  flee the nearest predator closer than EVADER_DANGER_RADIUS, else move to the nearest food (with
  the edge push); else random. In mpe2 a predator hidden by a forest shows at (0, 0) and is ignored.
* ``physical_deception`` adversary (landmarks 0:4, good agents 4:8): move to the landmark nearest
  to any good agent (it cannot see the goal); no-op within STOP_RADIUS of it. Deterministic.
* ``covert_communication`` Eve (Alice's symbol 0:4): decode symbol j as bit j mod 2, as if Alice
  spoke in the clear; before any message a uniformly random bit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from res_core.app.envs.base import draw_per_episode

__all__ = [
    "ARENA_SOFT_EDGE", "EVADER_DANGER_RADIUS", "EVADER_SCRIPTED_PROB", "FORK_MOVES", "MPE2_MOVES", "PREY_FLEE_PROB",
    "STOP_RADIUS", "Encoding", "RandomOpponents", "ScriptedOpponents", "move_toward",
]

#: Probability that the prey flees (else it moves at random). A prey that always flees is faster
#: (max speed 1.3 against 1.0) than the predators and is almost never caught.
PREY_FLEE_PROB: float = 0.5
#: Probability that a world good agent follows its script (else a random move).
EVADER_SCRIPTED_PROB: float = 0.5
#: A world good agent flees only predators closer than this.
EVADER_DANGER_RADIUS: float = 0.5
#: Beyond this |x| or |y| a scripted agent is pushed back toward the centre.
ARENA_SOFT_EDGE: float = 0.8
#: The physical-deception adversary stops this close to its landmark.
STOP_RADIUS: float = 0.05

#: (5, 2) direction of each movement action, mpe2's encoding: 0 no-op, 1 -x, 2 +x, 3 -y, 4 +y.
MPE2_MOVES: np.ndarray = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
#: (5, 2) the RES authors' fork: 0 no-op, 1 +x, 2 -x, 3 +y, 4 -y.
FORK_MOVES: np.ndarray = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

_TASKS = ("predator_prey", "world", "physical_deception", "covert_communication")


@dataclass(frozen=True)
class Encoding:
    """How a suite spells the opponents' actions and what they can see."""

    moves: np.ndarray  #: (5, 2) direction of each movement action
    hidden_threats: bool  #: a predator at relative (0, 0) is hidden (mpe2 world's forests), not there


def move_toward(direction: np.ndarray, moves: np.ndarray) -> np.ndarray:
    """(..., 2) desired direction -> (...,) the movement action best aligned with it (0 where ~zero)."""
    best = np.argmax(direction @ moves[1:].T, axis=-1) + 1  # (...,)
    return np.where(np.abs(direction).max(axis=-1) < 1e-9, 0, best).astype(np.int64)


def _edge_push(pos: np.ndarray) -> np.ndarray:
    """(..., 2) push back toward the arena beyond ARENA_SOFT_EDGE."""
    return -np.sign(pos) * np.clip(np.abs(pos) - ARENA_SOFT_EDGE, 0.0, None) * 10.0


def _flee(pos: np.ndarray, threats_rel: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """pos (M, 2), threats_rel (M, m, 2), their distances (M, m) (inf: not a threat) -> (M, 2) unit
    direction away from the nearest threat plus the edge push."""
    nearest = np.take_along_axis(threats_rel, dist.argmin(axis=1)[:, None, None], axis=1)[:, 0]  # (M, 2)
    away = -nearest / np.maximum(np.linalg.norm(nearest, axis=-1, keepdims=True), 1e-9)  # (M, 2)
    return away + _edge_push(pos)


def _check(task: str, obs: np.ndarray, n_opponents: int, n_rows: int, t: int, n_steps: int) -> np.ndarray:
    if task not in _TASKS:
        raise ValueError(f"task: unknown particle task {task!r}; valid tasks: {', '.join(_TASKS)}")
    x = np.asarray(obs)
    if x.ndim != 3 or x.shape[1] != n_opponents:
        raise ValueError(f"obs: expected shape (N, {n_opponents}, obs_dim) for {task}, got {x.shape}")
    if x.shape[0] != n_rows or not 0 <= t < n_steps:
        raise ValueError(f"act(obs, t={t}) on {x.shape[0]} envs after reset of {n_rows} envs for {n_steps} steps")
    if not np.isfinite(x).all():
        raise ValueError(f"obs: the {task} opponents' observations hold NaN or inf")
    return x


class RandomOpponents:
    """Every opponent takes a uniformly random action in [0, n_actions), drawn per episode (kind 0)."""

    def __init__(self, task: str, n_opponents: int, n_actions: int):
        self.task, self.n_opponents, self.n_actions = task, n_opponents, n_actions
        self._actions = np.zeros((0, 0, n_opponents), np.int64)  # (N, n_steps, nO)

    def reset(self, stream_seeds: np.ndarray, n_steps: int) -> None:
        self._actions = draw_per_episode(stream_seeds, n_steps, (self.n_opponents,), 0,
                                         lambda g, s: g.integers(self.n_actions, size=s))  # (N, n_steps, nO)

    def act(self, obs: np.ndarray, t: int) -> np.ndarray:
        """(N, nO) int64: the actions drawn at reset for step t (obs is only checked)."""
        _check(self.task, obs, self.n_opponents, self._actions.shape[0], t, self._actions.shape[1])
        return self._actions[:, t].copy()


class ScriptedOpponents:
    """The scripted opponents of ``task`` (module docstring), vectorised over N, in ``encoding``.

    Randomness per episode: the script-or-random coin (kind 1) and the random action (kind 2;
    Eve's is a bit) of every step and opponent.
    """

    def __init__(self, task: str, n_opponents: int, n_actions: int, encoding: Encoding):
        if task not in _TASKS:
            raise ValueError(f"task: unknown particle task {task!r}; valid tasks: {', '.join(_TASKS)}")
        self.task, self.n_opponents, self.n_actions, self.encoding = task, n_opponents, n_actions, encoding
        self._coin = np.zeros((0, 0, n_opponents))  # (N, n_steps, nO) uniforms: script vs random
        self._random = np.zeros((0, 0, n_opponents), np.int64)  # (N, n_steps, nO)

    def reset(self, stream_seeds: np.ndarray, n_steps: int) -> None:
        self._coin = draw_per_episode(stream_seeds, n_steps, (self.n_opponents,), 1, lambda g, s: g.random(s))
        k = 2 if self.task == "covert_communication" else self.n_actions  # Eve's guess is a bit
        self._random = draw_per_episode(stream_seeds, n_steps, (self.n_opponents,), 2,
                                        lambda g, s: g.integers(k, size=s))

    def act(self, obs: np.ndarray, t: int) -> np.ndarray:
        """obs (N, nO, dO) float32 -> (N, nO) int64 actions."""
        x = _check(self.task, obs, self.n_opponents, self._coin.shape[0], t, self._coin.shape[1]).astype(np.float64)
        N, nO, _ = x.shape
        flat = x.reshape(N * nO, -1)  # (M, dO)
        coin, rand = self._coin[:, t].reshape(-1), self._random[:, t].reshape(-1)  # (M,)
        moves = self.encoding.moves
        if self.task == "predator_prey":
            threats = flat[:, 8:14].reshape(-1, 3, 2)  # (M, 3, 2)
            script = move_toward(_flee(flat[:, 2:4], threats, np.linalg.norm(threats, axis=-1)), moves)
            out = np.where(coin < PREY_FLEE_PROB, script, rand)
        elif self.task == "world":
            out = np.where(coin < EVADER_SCRIPTED_PROB, self._world_script(flat), rand)
        elif self.task == "physical_deception":
            lms, goods = flat[:, 0:4].reshape(-1, 2, 1, 2), flat[:, 4:8].reshape(-1, 1, 2, 2)
            target = np.linalg.norm(lms - goods, axis=-1).min(axis=2).argmin(axis=1)  # (M,) landmark index
            rel = np.take_along_axis(flat[:, 0:4].reshape(-1, 2, 2), target[:, None, None], 1)[:, 0]  # (M, 2)
            out = np.where(np.linalg.norm(rel, axis=-1) < STOP_RADIUS, 0, move_toward(rel, moves))
        else:  # covert_communication
            comm = flat[:, 0:4]  # (M, 4)
            out = np.where(np.abs(comm).max(axis=1) == 0.0, rand, comm.argmax(axis=1) % 2)
        return out.reshape(N, nO).astype(np.int64)  # (N, nO)

    def _world_script(self, flat: np.ndarray) -> np.ndarray:
        """(M, dO) world good-agent observations -> (M,) scripted actions (flee or forage)."""
        moves = self.encoding.moves
        pos, preds = flat[:, 2:4], flat[:, 14:22].reshape(-1, 4, 2)  # (M, 2), (M, 4, 2)
        food = flat[:, 6:10].reshape(-1, 2, 2)  # (M, 2, 2)
        nearest_food = np.take_along_axis(food, np.linalg.norm(food, axis=-1).argmin(1)[:, None, None], 1)[:, 0]
        dist = np.linalg.norm(preds, axis=-1)  # (M, 4)
        if self.encoding.hidden_threats:
            dist = np.where(np.abs(preds).sum(axis=-1) > 0.0, dist, np.inf)  # hidden in a forest: ignored
        danger = dist.min(axis=1) < EVADER_DANGER_RADIUS  # (M,)
        return np.where(danger, move_toward(_flee(pos, preds, dist), moves),
                        move_toward(nearest_food + _edge_push(pos), moves))
