"""The team-environment protocol every suite implements, and the pieces suites share.

A team env is N environments of one task stepped in lockstep (N = 1 is a batch of one), seen
from the learning team. Opponents, sticky actions, the action order and per-agent padding are
the env's business; the training loop only sees::

    env.reset(seeds)                       seeds: EpisodeSeeds of N episodes (or (N,) ints)
    env.observe()  -> Observation          obs (N, n, d) float32, state (N, S) float32, avail (N, n, K) bool
    env.step(actions (N, n) int64) -> StepResult   reward (N,) float64, terminated (N,) bool, truncated (N,) bool
    env.info: EnvInfo    env.n_envs: int    env.can_continue: bool    env.close()

An episode ends on the step that reports ``terminated`` (a terminal state: no bootstrap) or
``truncated`` (the time limit or the env's own cut: bootstrap from the state after it, as in
PyMARL). After its end an env keeps its last observation, ignores the actions it is given and
reports zero reward until the next ``reset``. ``can_continue``: the env may be stepped past its
episode limit (the paper suite, for true_value's continuation); ``truncated`` still marks the
limit step.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Optional, Protocol, Union, runtime_checkable

import numpy as np

__all__ = ["EnvInfo", "EpisodeSeeds", "check_actions", "check_seeds", "Observation", "StepResult", "StickyActions", "TeamVecEnv", "check_team_actions",
           "draw_per_episode", "MAX_SEED"]

#: The largest seed every suite accepts (numpy's legacy RandomState, the paper suite's resets).
MAX_SEED: int = 2**32 - 1


@dataclass(frozen=True)
class EnvInfo:
    """Static sizes of a team environment (PyMARL's ``get_env_info``)."""

    n_agents: int  #: n, the learning team's agents
    n_actions: int  #: K, shared by all agents of the team (unavailable ones masked by avail)
    obs_dim: int  #: d, per-agent observation length (the largest of the team, zero-padded)
    state_dim: int  #: S, the global state's length
    episode_limit: int  #: T, the most steps an episode records (the time limit: truncation)


@dataclass(frozen=True)
class Observation:
    """What the team sees at one step of N episodes."""

    obs: np.ndarray  #: (N, n, d) float32
    state: np.ndarray  #: (N, S) float32
    avail: np.ndarray  #: (N, n, K) bool, at least one True per agent


@dataclass(frozen=True)
class StepResult:
    """The outcome of one step of N episodes."""

    reward: np.ndarray  #: (N,) float64 team reward (0 for an episode that had already ended)
    terminated: np.ndarray  #: (N,) bool: the episode reached a terminal state on this step
    truncated: np.ndarray  #: (N,) bool: the episode was cut on this step (time limit): bootstrap


def check_seeds(seeds: object, name: str = "seeds", n: Optional[int] = None) -> np.ndarray:
    """Validate episode seeds: (N,) integers (N = ``n`` if given, else >= 1) in [0, 2**32 − 1], the
    range of numpy's legacy RandomState -> (N,) int64. TypeError / ValueError naming ``name``."""
    arr = np.asarray(seeds)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name}: expected integer seeds, got dtype {arr.dtype}")
    if arr.ndim != 1 or arr.shape[0] == 0 or (n is not None and arr.shape[0] != n):
        want = f"({n},)" if n is not None else "(N,) with N >= 1"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if np.any(arr < 0) or np.any(arr > MAX_SEED):
        bad = arr[(arr < 0) | (arr > MAX_SEED)][0]
        raise ValueError(f"{name}: seeds must be in [0, 2**32 - 1], got {bad}")
    return arr.astype(np.int64)


@dataclass(frozen=True)
class EpisodeSeeds:
    """The seeds of N episodes: one per purpose, so that no stream depends on another.

    env: (N,) the world's reset (PettingZoo's ``reset(seed=)``, the paper suite's RandomState);
    opponent: (N,) the opponents' random stream; sticky: (N,) the sticky-action coins. All int64
    in [0, 2**32 − 1].
    """

    env: np.ndarray
    opponent: np.ndarray
    sticky: np.ndarray

    def __post_init__(self) -> None:
        env = check_seeds(self.env, "seeds.env", None)
        object.__setattr__(self, "env", env)
        object.__setattr__(self, "opponent", check_seeds(self.opponent, "seeds.opponent", len(env)))
        object.__setattr__(self, "sticky", check_seeds(self.sticky, "seeds.sticky", len(env)))

    def __len__(self) -> int:
        return len(self.env)

    @classmethod
    def from_env_seeds(cls, seeds: object) -> "EpisodeSeeds":
        """From plain (N,) episode seeds: the opponent and sticky streams of episode e are the two
        children of ``numpy.random.SeedSequence(seeds[e])``."""
        env = check_seeds(seeds, "seeds", None)
        children = [np.random.SeedSequence(int(s)).spawn(2) for s in env]
        opp = np.array([int(c[0].generate_state(1, np.uint32)[0]) for c in children], np.int64)
        sticky = np.array([int(c[1].generate_state(1, np.uint32)[0]) for c in children], np.int64)
        return cls(env, opp, sticky)


SeedsLike = Union[EpisodeSeeds, np.ndarray, list]


def as_episode_seeds(seeds: SeedsLike, n_envs: int) -> EpisodeSeeds:
    """``seeds`` as EpisodeSeeds of ``n_envs`` episodes (plain ints: ``EpisodeSeeds.from_env_seeds``)."""
    out = seeds if isinstance(seeds, EpisodeSeeds) else EpisodeSeeds.from_env_seeds(seeds)
    if len(out) != n_envs:
        raise ValueError(f"seeds: expected {n_envs} episode seeds (one per env), got {len(out)}")
    return out


def draw_per_episode(stream_seeds: np.ndarray, n_steps: int, shape: tuple[int, ...], kind: int, draw) -> np.ndarray:
    """(N, n_steps, *shape): episode e's block from ``numpy.random.default_rng([stream_seeds[e], kind])``.

    One generator per episode, drawn once at reset, so an episode's draws do not depend on which
    other episodes run beside it, and the first t rows do not depend on n_steps."""
    seeds = np.asarray(stream_seeds, np.int64).reshape(-1)  # (N,)
    return np.stack([draw(np.random.default_rng([int(s), kind]), (n_steps, *shape)) for s in seeds])


class StickyActions:
    """Sticky actions (appendix E.3): each agent executes its previous *executed* action with
    probability p instead of the chosen one; the first step of an episode executes the choice,
    and so does a step where the previous action is no longer available (a sticky action never
    breaks the action mask).

    The coins of episode e are ``default_rng([seeds.sticky[e], 0]).random((horizon, n))``, drawn at
    ``reset``. p = 0 draws nothing and executes every choice.
    """

    def __init__(self, prob: float, n_agents: int, horizon: int):
        if isinstance(prob, bool) or not isinstance(prob, numbers.Real) or not 0.0 <= float(prob) < 1.0:
            raise ValueError(f"sticky_prob: expected a number in [0, 1), got {prob!r}")
        self.prob, self.n_agents, self.horizon = float(prob), n_agents, horizon
        self._stick = np.zeros((0, horizon, n_agents), bool)
        self._executed: Optional[np.ndarray] = None

    def reset(self, sticky_seeds: np.ndarray) -> None:
        if self.prob > 0.0:
            self._stick = draw_per_episode(sticky_seeds, self.horizon, (self.n_agents,), 0,
                                           lambda g, s: g.random(s)) < self.prob  # (N, horizon, n)
        self._executed = None

    def apply(self, chosen: np.ndarray, t: int, avail: np.ndarray) -> np.ndarray:
        """chosen (N, n) int64 at step t, avail (N, n, K) bool the step's masks -> the executed (N, n)
        int64: ``executed[e, i] = previous[e, i]`` if the coin sticks and ``avail[e, i, previous[e, i]]``,
        else ``chosen[e, i]``."""
        if self.prob > 0.0 and t > 0 and self._executed is not None:
            if t >= self.horizon:
                raise RuntimeError(f"sticky actions were drawn for {self.horizon} steps, asked for step {t}")
            still_available = np.take_along_axis(avail, self._executed[..., None], axis=-1)[..., 0]  # (N, n)
            executed = np.where(self._stick[:, t] & still_available, self._executed, chosen)
        else:
            executed = chosen
        self._executed = executed
        return executed


def check_actions(actions: object, name: str, shape: tuple[int, ...], n_actions: int) -> np.ndarray:
    """Validate integer actions of an exact shape with values in [0, n_actions) -> C-contiguous
    int64 (what the native physics step takes). TypeError / ValueError naming ``name``."""
    a = np.asarray(actions)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{name}: expected integer actions, got dtype {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if a.size and (a.min() < 0 or a.max() >= n_actions):
        bad = a[(a < 0) | (a >= n_actions)].ravel()[0]
        raise ValueError(f"{name}: action indices must be in [0, {n_actions}), got {bad}")
    return np.ascontiguousarray(a, dtype=np.int64)


def check_team_actions(actions: object, n_envs: int, info: EnvInfo) -> np.ndarray:
    """The team's (N, n) actions through ``check_actions`` (availability is the env's to check:
    it owns the masks)."""
    return check_actions(actions, "actions", (n_envs, info.n_agents), info.n_actions)


@runtime_checkable
class TeamVecEnv(Protocol):
    """N lockstep episodes of one task, seen from the learning team (see the module docstring)."""

    info: EnvInfo
    n_envs: int
    can_continue: bool

    def reset(self, seeds: SeedsLike) -> None:
        """Start N episodes, one per seed."""

    def observe(self) -> Observation:
        """The team's view of the current step."""

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every running episode by the team's (N, n) actions."""

    def close(self) -> None:
        """Release what the env holds."""
