"""Opponent policies of the paper suite: the authors' pretrained MADDPG networks, and the uniform
random and scripted policies of ``res_core.app.envs.scripted`` in the fork's action encoding.

Spec: ``paper-particle-tasks.md`` section 5 (MADDPG) and section 2 (encoding). Every policy acts on
the opponents' own raw observations, stacked as ``obs (N, nO, dO) float32`` (opponent k is world
agent ``get_task(task).opponent_world_idx[k]``), and returns env action indices ``(N, nO) int64`` in the
fork encoding (0 no-op, 1 +x, 2 -x, 3 +y, 4 -y; crypto: the message symbol). One interface:

    policy.reset(stream_seeds (N,) int, n_steps)    # start N episodes (draws any randomness)
    policy.act(obs (N, nO, dO) float32, t) -> (N, nO) int64

``load_opponents(task)`` is what the reference data checks: its ``logits(obs)`` maps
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
from res_core.app.envs.scripted import FORK_MOVES, Encoding, RandomOpponents, ScriptedOpponents

__all__ = [
    "FORK_ENCODING", "OPPONENT_DATA_DIR", "OpponentFileError", "PAPER_OPPONENT_NAMES", "PAPER_TASKS", "MaddpgOpponents", "load_opponents",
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

ObsArray = Union[np.ndarray, torch.Tensor]

#: The fork's action encoding; nothing in its worlds hides (no forests in the paper's world).
FORK_ENCODING = Encoding(moves=FORK_MOVES, hidden_threats=False)


def _check_task(task: str) -> str:
    get_task(task)  # ValueError naming the valid tasks
    return task


def _check_obs(task: str, obs: ObsArray, *, leading: Optional[int] = None) -> None:
    """obs must be finite float32 of shape (..., nO, dO) (or exactly (N, nO, dO) when ``leading`` is 1)."""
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
    finite = torch.isfinite(obs).all() if isinstance(obs, torch.Tensor) else np.isfinite(obs).all()
    if not finite:  # argmax over NaN logits would silently pick action 0
        raise ValueError(f"obs: the {task} opponents' observations hold NaN or inf")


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


class OpponentFileError(ValueError):
    """A shipped opponent file cannot be used (missing, truncated, not of the expected layout); the
    message is one line naming the file."""


def load_opponents(task: str, data_dir: Optional[Path] = None) -> MaddpgOpponents:
    """The published MADDPG opponents of ``task`` (predator_prey, physical_deception, world,
    covert_communication), loaded from the package data (``data_dir``: another directory holding the
    same files) with ``torch.load(weights_only=True)``. OpponentFileError naming the file if it is
    missing, unreadable, or not a MADDPG checkpoint with the task's agents and networks."""
    _check_task(task)
    path = Path(data_dir or OPPONENT_DATA_DIR) / f"{PAPER_TASKS[task]}_maddpg_episode_10000.pt"
    if not path.exists():
        raise OpponentFileError(f"{path} is missing: the package was installed without its opponent data")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch.load raises many types (EOFError with no message, ...)
        why = (str(e).splitlines() or [""])[0][:120] or "truncated or not a torch file"
        raise OpponentFileError(f"{path} is not a readable opponent checkpoint ({type(e).__name__}: {why})") from None
    idx = _opponent_shape(task)[0]
    try:
        params = ckpt["agent_params"]
        policies = [params[int(j)]["policy"] for j in idx]
        return MaddpgOpponents(task, policies)
    except (KeyError, IndexError, TypeError, AttributeError, ValueError, RuntimeError) as e:
        raise OpponentFileError(f"{path} is not a MADDPG checkpoint of {task}'s opponents (expected agent_params "
                                f"with a policy for agents {', '.join(map(str, idx))}; {type(e).__name__}: "
                                f"{str(e)[:100]})") from None


def make_paper_opponent(task: str, name: str):
    """The opponent policy ``name`` (maddpg, scripted or random) for paper task ``task``: an object
    with ``reset(stream_seeds (N,), n_steps)`` and ``act(obs (N, nO, dO) float32, t) -> (N, nO) int64``."""
    _check_task(task)
    idx, _, n_actions = _opponent_shape(task)
    if name == "maddpg":
        return load_opponents(task)
    if name == "random":
        return RandomOpponents(task, len(idx), n_actions)
    if name == "scripted":
        return ScriptedOpponents(task, len(idx), n_actions, FORK_ENCODING)
    raise ValueError(f"unknown opponent {name!r} for the paper suite; valid opponents: {', '.join(PAPER_OPPONENT_NAMES)}")
