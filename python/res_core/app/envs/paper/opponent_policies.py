"""Opponent policies of the paper suite: the authors' pretrained MADDPG networks, uniform random,
and scripted policies ported to the fork's observation layouts and action encoding.

Spec: ``paper-particle-tasks.md`` section 5 (MADDPG) and section 2 (encoding). Every policy acts on
the opponents' own raw observations, stacked as ``obs (N, nO, dO) float32`` (opponent k is world
agent ``get_task(task).opponent_world_idx[k]``), and returns env action indices ``(N, nO) int64`` in the
fork encoding (0 no-op, 1 +x, 2 -x, 3 +y, 4 -y; crypto: the message symbol). One interface:

    policy.reset(stream_seeds (N,) int, n_steps)    # start N episodes (draws any randomness)
    policy.act(obs (N, nO, dO) float32, t) -> (N, nO) int64

``load_opponents(task)`` is the checkable contract of issue 10: its ``logits(obs)`` maps
(..., nO, dO) float32 to (..., nO, K) float32 and ``act(obs)`` is their argmax (first index on ties).

The weights are the authors' unmodified ``src/pretrained_models/*_maddpg_episode_10000.pt``
(Apache-2.0, see ``opponents/NOTICE`` and ``opponents/LICENSE`` next to this file).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

from res_core.app.envs.paper.tasks import SCENARIO_OF, get_task
from res_core.app.envs.opponents import ARENA_SOFT_EDGE, EVADER_DANGER_RADIUS, EVADER_SCRIPTED_PROB, PREY_FLEE_PROB

__all__ = [
    "OPPONENT_DATA_DIR", "PAPER_OPPONENT_NAMES", "PAPER_TASKS",
    "MaddpgOpponents", "RandomOpponents", "ScriptedOpponents", "draw_per_episode", "load_opponents",
    "make_paper_opponent",
]

#: The shipped opponent files (package data): four .pt files, NOTICE and LICENSE.
OPPONENT_DATA_DIR: Path = Path(__file__).resolve().parent / "opponents"

PAPER_OPPONENT_NAMES: tuple[str, ...] = ("maddpg", "scripted", "random")

#: our task name -> the authors' scenario name (the .pt file prefix); owned by envs.paper.tasks.
PAPER_TASKS: dict[str, str] = SCENARIO_OF


def _opponent_shape(task: str) -> tuple[np.ndarray, int, int]:
    """(opponent world indices (nO,) = their agent_params indices, obs length dO, action count K)."""
    spec = get_task(task)
    idx = spec.opponent_world_idx
    return idx, int(spec.obs_dims[idx[0]]), int(spec.n_actions)


BATCHNORM_EPS = 1e-5  # PyTorch's default, what the authors' BatchNorm1d used (spec 5.2)

#: (5, 2) float64 direction of each movement action in the fork's encoding (spec 2).
FORK_MOVE_DIRECTIONS: np.ndarray = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

ObsArray = Union[np.ndarray, torch.Tensor]


def _check_task(task: str) -> str:
    get_task(task)  # ValueError naming the valid tasks
    return task


def _check_obs(task: str, obs: ObsArray, *, leading: Optional[int] = None) -> None:
    """obs must be float32 of shape (..., nO, dO) (or exactly (N, nO, dO) when ``leading`` is 1)."""
    idx, d, _ = _opponent_shape(task)
    n_opp = len(idx)
    if not isinstance(obs, (np.ndarray, torch.Tensor)):
        raise TypeError(f"obs must be a numpy array or torch tensor, got {type(obs).__name__}")
    if obs.dtype not in (np.float32, torch.float32):
        raise TypeError(f"obs must be float32 (the dtype the {task} opponent network sees; cast with "
                        f".astype(np.float32)), got {obs.dtype}")
    shape = tuple(obs.shape)
    want = f"(..., {n_opp}, {d})" if leading is None else f"(N, {n_opp}, {d})"
    if len(shape) < 2 or shape[-2:] != (n_opp, d) or (leading is not None and len(shape) != 2 + leading):
        raise ValueError(f"obs must have shape {want} for {task} ({n_opp} opponent(s), observation length {d}), got {shape}")


class MaddpgOpponents:
    """The authors' pretrained MADDPG policies of one task, batched over any leading dims.

    For opponent k (parameters ``agent_params[opponent_world_idx[k]]["policy"]``), all float32:

        z      = (x - running_mean) / sqrt(running_var + 1e-5) * bn.weight + bn.bias   (eval BatchNorm)
        h1     = relu(W1 z + b1);  h2 = relu(W2 h1 + b2);  logits = W3 h2 + b3          (d -> 64 -> 64 -> K)
        action = argmax(logits), the first index on ties

    The float32 parameters and inputs are evaluated in float64 and the logits rounded to float32
    once: the closest float32 to the exact network output. Against the reference data (the
    authors' float32 forward, one sample at a time) that is within 7e-6; a float32 batched matmul,
    which sums in another order, was 1.1e-5 off on world.

    Attributes: task, n_opponents (nO), obs_dim (dO), n_actions (K), opponent_world_idx (nO,).
    """

    def __init__(self, task: str, policies: list[dict[str, torch.Tensor]]):
        self.task = _check_task(task)
        idx, self.obs_dim, self.n_actions = _opponent_shape(task)
        self.opponent_world_idx = np.asarray(idx, np.int64)  # (nO,)
        self.n_opponents = len(policies)

        def stack(key: str) -> np.ndarray:
            return np.stack([p[key].to(torch.float64).numpy() for p in policies])  # (nO, ...) float64

        self.bn_scale = stack("in_fn.weight") / np.sqrt(stack("in_fn.running_var") + BATCHNORM_EPS)  # (nO, d)
        self.bn_mean, self.bn_bias = stack("in_fn.running_mean"), stack("in_fn.bias")  # (nO, d)
        self.w1_t, self.b1 = stack("fc1.weight").transpose(0, 2, 1).copy(), stack("fc1.bias")  # (nO, d, 64), (nO, 64)
        self.w2_t, self.b2 = stack("fc2.weight").transpose(0, 2, 1).copy(), stack("fc2.bias")  # (nO, 64, 64), (nO, 64)
        self.w3_t, self.b3 = stack("fc3.weight").transpose(0, 2, 1).copy(), stack("fc3.bias")  # (nO, 64, K), (nO, K)
        if self.w1_t.shape[1] != self.obs_dim or self.w3_t.shape[2] != self.n_actions:
            raise ValueError(f"{task}: opponent network is {self.w1_t.shape[1]} -> {self.w3_t.shape[2]}, "
                             f"expected {self.obs_dim} -> {self.n_actions}")

    def logits(self, obs: ObsArray) -> ObsArray:
        """obs (..., nO, dO) float32 -> logits (..., nO, K) float32 (numpy in, numpy out; torch in, torch out)."""
        _check_obs(self.task, obs)
        x = (obs.detach().cpu().numpy() if isinstance(obs, torch.Tensor) else obs).astype(np.float64)  # (..., nO, d)
        lead = x.shape[:-2]
        x = x.reshape(-1, self.n_opponents, self.obs_dim).transpose(1, 0, 2)  # (nO, M, d)
        z = (x - self.bn_mean[:, None]) * self.bn_scale[:, None] + self.bn_bias[:, None]  # (nO, M, d)
        h1 = np.maximum(z @ self.w1_t + self.b1[:, None], 0.0)  # (nO, M, 64)
        h2 = np.maximum(h1 @ self.w2_t + self.b2[:, None], 0.0)  # (nO, M, 64)
        out = h2 @ self.w3_t + self.b3[:, None]  # (nO, M, K)
        out = out.transpose(1, 0, 2).reshape(*lead, self.n_opponents, self.n_actions).astype(np.float32)  # (..., nO, K)
        return torch.from_numpy(out) if isinstance(obs, torch.Tensor) else out

    def act(self, obs: ObsArray, t: Optional[int] = None) -> np.ndarray:
        """obs (..., nO, dO) float32 -> env actions (..., nO) int64: argmax of ``logits`` (first on ties).
        ``t`` is ignored (the policy is deterministic and memoryless)."""
        logits = self.logits(obs)
        logits = logits.numpy() if isinstance(logits, torch.Tensor) else logits
        return np.argmax(logits, axis=-1).astype(np.int64)

    def reset(self, stream_seeds: np.ndarray, n_steps: Optional[int]) -> None:
        """Nothing to draw: the MADDPG policies are deterministic (spec 5.2, no exploration noise)."""


def load_opponents(task: str) -> MaddpgOpponents:
    """The published MADDPG opponents of ``task`` (predator_prey, physical_deception, world,
    covert_communication), loaded from the package data with ``torch.load(weights_only=True)``."""
    _check_task(task)
    path = OPPONENT_DATA_DIR / f"{PAPER_TASKS[task]}_maddpg_episode_10000.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the package was installed without its opponent data")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    params = ckpt["agent_params"]
    return MaddpgOpponents(task, [params[int(j)]["policy"] for j in _opponent_shape(task)[0]])


def draw_per_episode(stream_seeds: np.ndarray, n_steps: int, shape: tuple[int, ...], kind: int, draw) -> np.ndarray:
    """(N, n_steps, *shape): env e's block from numpy.random.default_rng([stream_seeds[e], kind]).

    One generator per episode (drawn once at reset, not per step), so an episode's draws do not
    depend on which other episodes run beside it, and the first t rows do not depend on n_steps."""
    seeds = np.asarray(stream_seeds, np.int64).reshape(-1)  # (N,)
    return np.stack([draw(np.random.default_rng([int(s), kind]), (n_steps, *shape)) for s in seeds])


class RandomOpponents:
    """Every opponent takes a uniformly random action in [0, K), from one numpy Generator per episode."""

    def __init__(self, task: str):
        self.task = _check_task(task)
        idx, _, self.n_actions = _opponent_shape(task)
        self.n_opponents = len(idx)
        self._actions = np.zeros((0, 0, self.n_opponents), np.int64)  # (N, n_steps, nO)

    def reset(self, stream_seeds: np.ndarray, n_steps: int) -> None:
        self._actions = draw_per_episode(stream_seeds, n_steps, (self.n_opponents,), 0,
                                      lambda g, s: g.integers(self.n_actions, size=s))  # (N, n_steps, nO)

    def act(self, obs: ObsArray, t: int) -> np.ndarray:
        """(N, nO) int64: the actions drawn at reset for step t (obs is only checked)."""
        _check_obs(self.task, obs, leading=1)
        if obs.shape[0] != self._actions.shape[0] or not 0 <= t < self._actions.shape[1]:
            raise ValueError(f"act(obs, t={t}) on {obs.shape[0]} envs after reset of {self._actions.shape[0]} envs "
                             f"for {self._actions.shape[1]} steps")
        return self._actions[:, t].copy()


def _move_toward(direction: np.ndarray) -> np.ndarray:
    """(..., 2) desired direction -> (...,) fork action best aligned with it (0 where ~zero)."""
    best = np.argmax(direction @ FORK_MOVE_DIRECTIONS[1:].T, axis=-1) + 1  # (...,)
    return np.where(np.abs(direction).max(axis=-1) < 1e-9, 0, best).astype(np.int64)


def _edge_push(pos: np.ndarray) -> np.ndarray:
    """(..., 2) push back towards the arena beyond ARENA_SOFT_EDGE (as res_core.app.envs.opponents)."""
    return -np.sign(pos) * np.clip(np.abs(pos) - ARENA_SOFT_EDGE, 0.0, None) * 10.0


def _flee(pos: np.ndarray, threats_rel: np.ndarray) -> np.ndarray:
    """pos (M, 2), threats_rel (M, m, 2) -> (M, 2) unit direction away from the nearest threat + edge push."""
    dist = np.linalg.norm(threats_rel, axis=-1)  # (M, m)
    nearest = np.take_along_axis(threats_rel, dist.argmin(axis=1)[:, None, None], axis=1)[:, 0]  # (M, 2)
    away = -nearest / np.maximum(np.linalg.norm(nearest, axis=-1, keepdims=True), 1e-9)  # (M, 2)
    return away + _edge_push(pos)


class ScriptedOpponents:
    """The scripted opponents of ``res_core.app.envs.opponents``, on the paper observation layouts (spec 3)
    and the fork encoding, vectorised over N:

    * predator_prey prey (14): with prob PREY_FLEE_PROB flee the nearest predator ([8:14]) with the
      edge push, else a uniformly random action.
    * world prey (32): with prob EVADER_SCRIPTED_PROB flee the nearest predator ([14:22]) if closer than
      EVADER_DANGER_RADIUS, else move to the nearest food ([6:10]) with the edge push; else random.
      (Nobody is hidden in the paper's world, so every predator counts.)
    * physical_deception adversary (8): move to the landmark ([0:4]) nearest to any good agent ([4:8]);
      no-op within 0.05 of it. Deterministic.
    * covert_communication Eve (4): reads Alice's symbol j ([0:4]) as bit j mod 2; before any message a
      uniformly random bit.
    """

    STOP_RADIUS = 0.05

    def __init__(self, task: str):
        self.task = _check_task(task)
        idx, _, self.n_actions = _opponent_shape(task)
        self.n_opponents = len(idx)
        self._coin = np.zeros((0, 0, self.n_opponents))  # (N, n_steps, nO) uniforms: script vs random
        self._random = np.zeros((0, 0, self.n_opponents), np.int64)  # (N, n_steps, nO) random actions

    def reset(self, stream_seeds: np.ndarray, n_steps: int) -> None:
        self._coin = draw_per_episode(stream_seeds, n_steps, (self.n_opponents,), 1, lambda g, s: g.random(s))
        k = 2 if self.task == "covert_communication" else self.n_actions  # Eve's guess is a bit
        self._random = draw_per_episode(stream_seeds, n_steps, (self.n_opponents,), 2, lambda g, s: g.integers(k, size=s))

    def act(self, obs: ObsArray, t: int) -> np.ndarray:
        """obs (N, nO, dO) float32 -> (N, nO) int64 fork actions."""
        _check_obs(self.task, obs, leading=1)
        if obs.shape[0] != self._coin.shape[0] or not 0 <= t < self._coin.shape[1]:
            raise ValueError(f"act(obs, t={t}) on {obs.shape[0]} envs after reset of {self._coin.shape[0]} envs "
                             f"for {self._coin.shape[1]} steps")
        x = (obs.numpy() if isinstance(obs, torch.Tensor) else obs).astype(np.float64)  # (N, nO, dO)
        N, nO, _ = x.shape
        flat = x.reshape(N * nO, -1)  # (M, dO)
        coin, rand = self._coin[:, t].reshape(-1), self._random[:, t].reshape(-1)  # (M,)
        if self.task == "predator_prey":
            script = _move_toward(_flee(flat[:, 2:4], flat[:, 8:14].reshape(-1, 3, 2)))  # (M,)
            out = np.where(coin < PREY_FLEE_PROB, script, rand)
        elif self.task == "world":
            pos, preds = flat[:, 2:4], flat[:, 14:22].reshape(-1, 4, 2)  # (M, 2), (M, 4, 2)
            food = flat[:, 6:10].reshape(-1, 2, 2)  # (M, 2, 2)
            nearest_food = np.take_along_axis(food, np.linalg.norm(food, axis=-1).argmin(1)[:, None, None], 1)[:, 0]
            danger = np.linalg.norm(preds, axis=-1).min(axis=1) < EVADER_DANGER_RADIUS  # (M,)
            script = np.where(danger, _move_toward(_flee(pos, preds)), _move_toward(nearest_food + _edge_push(pos)))
            out = np.where(coin < EVADER_SCRIPTED_PROB, script, rand)
        elif self.task == "physical_deception":
            lms, goods = flat[:, 0:4].reshape(-1, 2, 1, 2), flat[:, 4:8].reshape(-1, 1, 2, 2)
            target = np.linalg.norm(lms - goods, axis=-1).min(axis=2).argmin(axis=1)  # (M,) landmark index
            rel = np.take_along_axis(flat[:, 0:4].reshape(-1, 2, 2), target[:, None, None], 1)[:, 0]  # (M, 2)
            out = np.where(np.linalg.norm(rel, axis=-1) < self.STOP_RADIUS, 0, _move_toward(rel))
        else:  # covert_communication
            comm = flat[:, 0:4]  # (M, 4)
            out = np.where(np.abs(comm).max(axis=1) == 0.0, rand, comm.argmax(axis=1) % 2)
        return out.reshape(N, nO).astype(np.int64)  # (N, nO)


def make_paper_opponent(task: str, name: str):
    """The opponent policy ``name`` (maddpg, scripted or random) for paper task ``task``."""
    _check_task(task)
    if name == "maddpg":
        return load_opponents(task)
    if name == "random":
        return RandomOpponents(task)
    if name == "scripted":
        return ScriptedOpponents(task)
    raise ValueError(f"unknown opponent {name!r} for the paper suite; valid opponents: {', '.join(PAPER_OPPONENT_NAMES)}")
