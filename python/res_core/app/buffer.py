"""Episode replay buffer (PyMARL's ``ReplayBuffer``): whole episodes, batch-major, with masks.

One slot holds one episode of at most T = episode_limit steps, padded:

    obs     (T+1, n, obs_dim) float32   observations o_0 .. o_L (o_L is the last s')
    state   (T+1, state_dim)  float32   global states s_0 .. s_L
    avail   (T+1, n, K)       bool      available actions at s_0 .. s_L
    actions (T, n)            int64     u_0 .. u_{L-1}
    reward  (T,)              float32   r_0 .. r_{L-1} (team reward)
    terminated (T,)           float32   1 at the step that ended the episode by termination
                                         (0 when it was cut by the episode limit: bootstrap there)
    filled  (T,)              float32   1 for the L real steps, 0 for the padding (the "mask")

Slots are overwritten first in, first out once ``buffer_size`` episodes are stored. Sampling is
uniform without replacement from a caller-supplied ``numpy.random.Generator`` (reproducible), and
the buffer round-trips through ``state_dict`` / ``load_state_dict`` as plain tensors, so it can be
saved in a ``torch.load(weights_only=True)`` checkpoint.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

FIELDS = ("obs", "state", "avail", "actions", "reward", "terminated", "filled")


@dataclass
class EpisodeBatch:
    """A batch of B episodes (batch-major). Shapes as in the module docstring with a leading B."""

    obs: torch.Tensor  # (B, T+1, n, obs_dim)
    state: torch.Tensor  # (B, T+1, state_dim)
    avail: torch.Tensor  # (B, T+1, n, K) bool
    actions: torch.Tensor  # (B, T, n) int64
    reward: torch.Tensor  # (B, T)
    terminated: torch.Tensor  # (B, T)
    filled: torch.Tensor  # (B, T)

    @property
    def batch_size(self) -> int:
        return self.reward.shape[0]

    @property
    def max_t(self) -> int:
        return self.reward.shape[1]

    def truncate(self, t: int) -> "EpisodeBatch":
        """Keep the first t transitions (and t+1 observation slots)."""
        return EpisodeBatch(
            obs=self.obs[:, : t + 1], state=self.state[:, : t + 1], avail=self.avail[:, : t + 1],
            actions=self.actions[:, :t], reward=self.reward[:, :t],
            terminated=self.terminated[:, :t], filled=self.filled[:, :t],
        )

    def max_filled(self) -> int:
        """Length of the longest episode in the batch."""
        per_ep = self.filled.sum(1)  # (B,)
        return int(per_ep.max().item()) if per_ep.numel() else 0


class EpisodeRecorder:
    """Collects one episode step by step (numpy in, tensors out)."""

    def __init__(self, n_agents: int, n_actions: int, obs_dim: int, state_dim: int, episode_limit: int):
        T = episode_limit
        self.T = T
        self.obs = np.zeros((T + 1, n_agents, obs_dim), np.float32)
        self.state = np.zeros((T + 1, state_dim), np.float32)
        self.avail = np.zeros((T + 1, n_agents, n_actions), np.bool_)
        self.avail[:] = True  # padding slots: all available (never used: masked out)
        self.actions = np.zeros((T, n_agents), np.int64)
        self.reward = np.zeros((T,), np.float32)
        self.terminated = np.zeros((T,), np.float32)
        self.filled = np.zeros((T,), np.float32)
        self.t = 0

    def add_observation(self, obs: np.ndarray, state: np.ndarray, avail: np.ndarray) -> None:
        """Record o_t, s_t, avail_t at the current step t (call once more after the last step)."""
        self.obs[self.t] = obs
        self.state[self.t] = state
        self.avail[self.t] = avail

    def add_transition(self, actions: np.ndarray, reward: float, terminated: bool) -> None:
        t = self.t
        if t >= self.T:
            raise RuntimeError(f"episode longer than episode_limit={self.T}")
        self.actions[t] = actions
        self.reward[t] = reward
        self.terminated[t] = float(terminated)
        self.filled[t] = 1.0
        self.t += 1

    def to_batch(self) -> EpisodeBatch:
        """The episode as a batch of one."""
        return EpisodeBatch(**{f: torch.from_numpy(getattr(self, f).copy()).unsqueeze(0) for f in FIELDS})


def episode_layout(n_agents: int, n_actions: int, obs_dim: int, state_dim: int, episode_limit: int) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Per-episode (shape, dtype) of each stored field, T = episode_limit."""
    T = episode_limit
    return {
        "obs": ((T + 1, n_agents, obs_dim), torch.float32),
        "state": ((T + 1, state_dim), torch.float32),
        "avail": ((T + 1, n_agents, n_actions), torch.bool),
        "actions": ((T, n_agents), torch.int64),
        "reward": ((T,), torch.float32),
        "terminated": ((T,), torch.float32),
        "filled": ((T,), torch.float32),
    }


def replay_buffer_bytes(buffer_size: int, n_agents: int, n_actions: int, obs_dim: int, state_dim: int, episode_limit: int) -> int:
    """Bytes a ReplayBuffer of ``buffer_size`` episodes preallocates: buffer_size x sum over the
    fields of prod(shape) x itemsize."""
    per_episode = sum(math.prod(shape) * torch.empty((), dtype=dt).element_size()
                      for shape, dt in episode_layout(n_agents, n_actions, obs_dim, state_dim, episode_limit).values())
    return buffer_size * per_episode


class ReplayBuffer:
    """First-in-first-out store of ``buffer_size`` episodes, preallocated as tensors.

    A slot holds its episode's L filled steps (L + 1 observation slots) and the padding after them:
    zeros, and True in ``avail`` (what ``collect`` and ``EpisodeRecorder`` write). ``insert``
    writes that padding whatever the producer's was, so a checkpoint keeps only the filled steps.
    """

    def __init__(self, buffer_size: int, n_agents: int, n_actions: int, obs_dim: int, state_dim: int, episode_limit: int):
        if buffer_size <= 0:
            raise ValueError(f"buffer_size must be positive, got {buffer_size}")
        N = buffer_size
        self.buffer_size = N
        self.shapes = episode_layout(n_agents, n_actions, obs_dim, state_dim, episode_limit)
        self.data = {f: torch.zeros((N, *shape), dtype=dt) for f, (shape, dt) in self.shapes.items()}
        self.index = 0  # next slot to write
        self.size = 0  # episodes stored
        self.episodes_seen = 0

    def __len__(self) -> int:
        return self.size

    def insert(self, episode: EpisodeBatch) -> None:
        """Store the B episodes of ``episode`` (each overwrites the oldest when full): the filled
        prefix of each, which ``filled`` must mark (1 on its first L steps, then 0), then the padding."""
        lengths = _prefix_lengths(episode.filled, "episode.filled")  # (B,)
        for b in range(episode.batch_size):
            L = int(lengths[b])
            for f in FIELDS:
                n = L + 1 if f in OBSERVATION_FIELDS else L
                slot = self.data[f][self.index]
                slot[:n] = getattr(episode, f)[b, :n]
                slot[n:] = PADDING[f]
            self.index = (self.index + 1) % self.buffer_size
            self.size = min(self.size + 1, self.buffer_size)
            self.episodes_seen += 1

    def can_sample(self, batch_size: int) -> bool:
        return self.size >= batch_size

    def sample(self, batch_size: int, rng: np.random.Generator) -> EpisodeBatch:
        """``batch_size`` distinct stored episodes, uniformly at random, truncated to the longest one."""
        if not self.can_sample(batch_size):
            raise ValueError(f"cannot sample {batch_size} episodes from a buffer holding {self.size}")
        idx = torch.from_numpy(rng.choice(self.size, size=batch_size, replace=False).astype(np.int64))
        t = int(self.data["filled"][idx].sum(1).max().item())  # the longest: copy no step past it
        return EpisodeBatch(**{f: self.data[f][idx, : t + 1 if f in OBSERVATION_FIELDS else t] for f in FIELDS})

    # --- checkpointing: plain containers of tensors and ints (torch.load(weights_only=True)) ---
    def state_dict(self) -> dict:
        """The stored episodes packed, and the counters: "lengths" (E,) int64, the filled steps L_e
        of each stored episode e, and per field the filled steps of all of them in slot order,
        concatenated, (sum_e L_e, ...) (obs, state, avail: their L_e + 1 slots, (sum_e (L_e + 1), ...)).
        On SMAX's 3m late in training (L about 14 of 101) that is a tenth of the padded slots."""
        size = self.size
        lengths = self.data["filled"][:size].sum(1).to(torch.int64)  # (E,)
        T = self.data["filled"].shape[1]
        if bool((lengths == T).all()):  # every episode ran to the limit: the slots whole, a plain copy
            packed = {f: self.data[f][:size].flatten(0, 1).clone() for f in FIELDS}
        else:
            steps, slots = _filled_masks(lengths, T)
            packed = {f: self.data[f][:size][slots if f in OBSERVATION_FIELDS else steps] for f in FIELDS}
        return {"lengths": lengths, "packed": packed, "index": self.index, "size": size,
                "episodes_seen": self.episodes_seen}

    def load_state_dict(self, sd: dict) -> None:
        """Restore ``state_dict``'s episodes (or the padded "data" of checkpoints written before
        the packed format), padding included."""
        size = int(sd["size"])
        if size > self.buffer_size:
            raise ValueError(f"checkpoint buffer holds {size} episodes, more than buffer_size={self.buffer_size}")
        if "packed" in sd:
            self._load_packed(sd["lengths"], sd["packed"], size)
        else:
            for f in FIELDS:
                src = sd["data"][f]
                if tuple(src.shape[1:]) != tuple(self.data[f].shape[1:]):
                    raise ValueError(f"checkpoint buffer field {f!r} has shape {tuple(src.shape[1:])}, expected {tuple(self.data[f].shape[1:])}")
                self.data[f][:size] = src
        self.index = int(sd["index"])
        self.size = size
        self.episodes_seen = int(sd["episodes_seen"])

    def _load_packed(self, lengths: torch.Tensor, packed: dict, size: int) -> None:
        T = self.data["filled"].shape[1]
        if tuple(lengths.shape) != (size,) or bool((lengths < 0).any()) or bool((lengths > T).any()):
            raise ValueError(f"checkpoint buffer lengths must be {size} episode lengths in [0, {T}], "
                             f"got shape {tuple(lengths.shape)}")
        steps, slots = _filled_masks(lengths, T)
        for f in FIELDS:
            mask = slots if f in OBSERVATION_FIELDS else steps
            src, want = packed[f], (int(mask.sum()), *self.data[f].shape[2:])
            if tuple(src.shape) != want:
                raise ValueError(f"checkpoint buffer field {f!r} has shape {tuple(src.shape)}, expected {want}")
            region = self.data[f][:size]  # a view: writes land in the buffer
            region.fill_(PADDING[f])
            region[mask] = src


OBSERVATION_FIELDS = frozenset({"obs", "state", "avail"})  # T+1 slots: o_0 .. o_L; the others have T
PADDING = {"obs": 0.0, "state": 0.0, "avail": True, "actions": 0, "reward": 0.0, "terminated": 0.0, "filled": 0.0}


def _filled_masks(lengths: torch.Tensor, T: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(steps (E, T), slots (E, T+1)) bool: the L_e filled steps and their L_e + 1 observation slots."""
    return torch.arange(T) < lengths[:, None], torch.arange(T + 1) <= lengths[:, None]


def _prefix_lengths(filled: torch.Tensor, name: str) -> torch.Tensor:
    """(B,) int64 lengths L_b of masks (B, T) that are 1 on their first L_b steps and 0 after, or a
    ValueError naming ``name``."""
    lengths = filled.sum(1).to(torch.int64)  # (B,)
    prefix = (torch.arange(filled.shape[1]) < lengths[:, None]).to(filled.dtype)  # (B, T)
    if not torch.equal(filled, prefix):
        raise ValueError(f"{name} must be 1 on each episode's first steps and 0 after them (a prefix mask)")
    return lengths
