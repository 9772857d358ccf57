"""PyMARL-style team view of the four mpe2 (PettingZoo MPE) tasks of the paper.

A :class:`TeamEnv` wraps one mpe2 ``parallel_env`` (discrete actions,
``max_cycles=25``). The *controlled team* is driven through ``step(actions)``;
the remaining agents (*opponents*) are driven by a fixed policy from
:mod:`res_core.app.envs.opponents`.

=====================  =====================  ==========================  ==================
name                   mpe2 task              controlled team             opponents
=====================  =====================  ==========================  ==================
predator_prey          simple_tag_v3          adversary_0..2 (predators)  agent_0 (prey)
physical_deception     simple_adversary_v3    agent_0, agent_1            adversary_0
world                  simple_world_comm_v3   leadadversary_0,            agent_0, agent_1
                                              adversary_0..2
covert_communication   simple_crypto_v3       bob_0, alice_0              eve_0
=====================  =====================  ==========================  ==================

Team reward (as in the authors' released code, which takes ``reward[0]`` of
the cooperating agents for simple_tag/simple_world and ``reward[-1]`` for
simple_adversary/simple_crypto): the raw mpe2 reward of one representative
controlled agent, :data:`TEAM_REWARD_AGENT`. In predator_prey,
physical_deception and covert_communication every controlled agent receives
the same raw reward, so this is *the* common team reward (not a sum). In
world the adversaries' raw rewards differ in their distance shaping
(``-0.1 * own distance to the nearest good agent``); the team reward is the
leader's raw reward (``+5`` per adversary/good-agent collision pair, shared,
minus ``0.1 *`` the leader's distance to the nearest good agent).

World's leader has a Discrete(20) action space in mpe2 (``say x move``);
as in the paper (Table 2, action dim 5) it is reduced to movement: team action
``a in 0..4`` is sent as raw action ``a`` (= say_0 with movement ``a``), so the
leader's broadcast is always symbol 0. All agents therefore share ``K = 5``
and ``get_avail_actions`` is all-True for every task (the training loop
should still honour it).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from types import ModuleType
from typing import Mapping

import numpy as np

#: The mpe2 releases this adapter is written and tested for. mpe2 1.2 renamed the tasks
#: (simple_tag_v3 -> v4, ...) and made success on simple_tag's last cycle a termination, which
#: changes the episodes this module promises; it is refused rather than half-supported.
SUPPORTED_MPE2 = (">=1.1", "<1.2")


class UnsupportedMPE2Error(ImportError):
    """The installed mpe2 is missing or outside :data:`SUPPORTED_MPE2`."""


def _check_mpe2_version(found: str | None) -> None:
    """Raise :class:`UnsupportedMPE2Error` unless ``found`` (a version string) is in 1.1.x."""
    hint = ("res_core's mpe2 suite (env_suite='mpe2') needs mpe2 >=1.1,<1.2: "
            "pip install 'mpe2>=1.1,<1.2' (or `make develop`, which installs the lock), "
            "or use the native paper suite (env_suite='paper'), which needs no mpe2")
    if found is None:
        raise UnsupportedMPE2Error(f"mpe2 is not installed. {hint}")
    parts = found.split(".")
    try:
        major, minor = int(parts[0]), int(parts[1])
    except (IndexError, ValueError):
        raise UnsupportedMPE2Error(f"mpe2 {found} has an unrecognised version. {hint}") from None
    if (major, minor) != (1, 1):
        raise UnsupportedMPE2Error(f"mpe2 {found} is installed. {hint}")


def _installed_mpe2_version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mpe2")
    except PackageNotFoundError:
        return None


_check_mpe2_version(_installed_mpe2_version())
from mpe2 import simple_adversary_v3, simple_crypto_v3, simple_tag_v3, simple_world_comm_v3  # noqa: E402

from res_core.app.envs.opponents import OPPONENT_NAMES, OpponentPolicy, make_opponent
from res_core.app.envs.spec import EnvInfo

__all__ = [
    "ENV_NAMES",
    "OPPONENT_NAMES",
    "EPISODE_LIMIT",
    "TEAM_REWARD_AGENT",
    "EnvInfo",
    "StepRecord",
    "TeamEnv",
    "make_env",
]

ENV_NAMES: tuple[str, ...] = (
    "predator_prey",
    "physical_deception",
    "world",
    "covert_communication",
)
EPISODE_LIMIT: int = 25


@dataclass(frozen=True)
class _TaskSpec:
    module: ModuleType
    controlled: tuple[str, ...]
    team_reward_agent: str
    # team action count per controlled agent (<= its raw mpe2 action count)
    n_team_actions: tuple[int, ...]


_TASKS: dict[str, _TaskSpec] = {
    "predator_prey": _TaskSpec(
        simple_tag_v3, ("adversary_0", "adversary_1", "adversary_2"), "adversary_0", (5, 5, 5)
    ),
    "physical_deception": _TaskSpec(
        simple_adversary_v3, ("agent_0", "agent_1"), "agent_1", (5, 5)
    ),
    "world": _TaskSpec(
        simple_world_comm_v3,
        ("leadadversary_0", "adversary_0", "adversary_1", "adversary_2"),
        "leadadversary_0",
        (5, 5, 5, 5),  # leader reduced from Discrete(20) to movement (say_0)
    ),
    "covert_communication": _TaskSpec(
        simple_crypto_v3, ("bob_0", "alice_0"), "alice_0", (4, 4)
    ),
}

#: env name -> mpe2 agent whose raw reward is the team reward.
TEAM_REWARD_AGENT: dict[str, str] = {k: v.team_reward_agent for k, v in _TASKS.items()}


@dataclass(frozen=True)
class StepRecord:
    """What actually happened in the last ``step`` (for logging and tests).

    Attributes:
        chosen_actions: (n_agents,) int64, the actions passed to ``step``.
        executed_actions: (n_agents,) int64, after sticky-action replacement.
        raw_actions: mpe2 agent name -> raw action sent to mpe2 (all agents).
        raw_rewards: mpe2 agent name -> raw mpe2 reward of that step (all agents).
    """

    chosen_actions: np.ndarray
    executed_actions: np.ndarray
    raw_actions: dict[str, int]
    raw_rewards: dict[str, float]


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


class TeamEnv:
    """One mpe2 task seen from its controlled team; build it with :func:`make_env`.

    Attributes:
        info: the :class:`EnvInfo`.
        name: task name (one of ``ENV_NAMES``).
        opponent: opponent policy name (one of ``OPPONENT_NAMES``).
        sticky_prob: probability of repeating an agent's previous executed action.
        agent_names: controlled agents' mpe2 names, in team order.
        opponent_names: opponents' mpe2 names.
        all_agent_names: every mpe2 agent, in the order used by ``get_state``.
    """

    def __init__(self, name: str, opponent: str, sticky_prob: float, seed: int) -> None:
        """Prefer :func:`make_env`, which validates the arguments."""
        spec = _TASKS[name]
        self.name: str = name
        self.opponent: str = opponent
        self.sticky_prob: float = float(sticky_prob)
        self._spec = spec
        self._env = spec.module.parallel_env(max_cycles=EPISODE_LIMIT, continuous_actions=False)
        self.all_agent_names: tuple[str, ...] = tuple(self._env.possible_agents)
        self.agent_names: tuple[str, ...] = spec.controlled
        self.opponent_names: tuple[str, ...] = tuple(
            a for a in self.all_agent_names if a not in spec.controlled
        )
        self._obs_dims: dict[str, int] = {
            a: int(self._env.observation_space(a).shape[0]) for a in self.all_agent_names
        }
        raw_n: dict[str, int] = {a: int(self._env.action_space(a).n) for a in self.all_agent_names}
        for a, k in zip(spec.controlled, spec.n_team_actions):
            assert k <= raw_n[a], (a, k, raw_n[a])
        n_actions = max(spec.n_team_actions)
        self._avail = np.zeros((len(spec.controlled), n_actions), dtype=bool)
        for i, k in enumerate(spec.n_team_actions):
            self._avail[i, :k] = True
        self.info: EnvInfo = EnvInfo(
            n_agents=len(spec.controlled),
            n_actions=n_actions,
            obs_dim=max(self._obs_dims[a] for a in spec.controlled),
            state_dim=sum(self._obs_dims.values()),
            episode_limit=EPISODE_LIMIT,
        )
        self._opponent: OpponentPolicy = make_opponent(
            name, opponent, self.opponent_names, {a: raw_n[a] for a in self.opponent_names}
        )
        self._obs: dict[str, np.ndarray] = {}
        self._t: int = 0
        self._done: bool = True
        self._prev_actions: np.ndarray | None = None
        self._sticky_rng: np.random.Generator = np.random.default_rng(0)
        self._last: StepRecord | None = None
        self.reset(seed)

    # ------------------------------------------------------------------ API
    def reset(self, seed: int) -> None:
        """Start a new episode fully determined by ``seed`` (non-negative int).

        mpe2 is reset with ``seed``; the opponent and sticky-action generators
        are ``numpy.random.default_rng`` of the two children of
        ``numpy.random.SeedSequence(seed).spawn(2)``.
        """
        seed = _check_seed(seed)
        opp_seq, sticky_seq = np.random.SeedSequence(seed).spawn(2)
        obs, _ = self._env.reset(seed=seed)
        self._obs = {a: np.asarray(obs[a], dtype=np.float32) for a in self.all_agent_names}
        self._opponent.reset(np.random.default_rng(opp_seq))
        self._sticky_rng = np.random.default_rng(sticky_seq)
        self._prev_actions = None
        self._t = 0
        self._done = False
        self._last = None

    def get_obs(self) -> np.ndarray:
        """Controlled agents' observations, (n_agents, obs_dim) float32.

        Row ``i`` is the raw mpe2 observation of ``agent_names[i]``, zero-padded
        at the end to ``obs_dim`` when the team's observation lengths differ
        (they do not in the four default tasks).
        """
        out = np.zeros((self.info.n_agents, self.info.obs_dim), dtype=np.float32)
        for i, a in enumerate(self.agent_names):
            o = self._obs[a]
            out[i, : o.shape[0]] = o
        return out

    def get_state(self) -> np.ndarray:
        """Global state, (state_dim,) float32: the concatenation of ALL agents'
        raw observations (opponents included) in ``all_agent_names`` order,
        as in the paper and mpe2's ``state()``."""
        return np.concatenate([self._obs[a] for a in self.all_agent_names]).astype(np.float32)

    def get_avail_actions(self) -> np.ndarray:
        """Available-action mask, (n_agents, n_actions) bool (a fresh copy)."""
        return self._avail.copy()

    def step(self, actions: np.ndarray) -> tuple[float, bool, dict[str, bool]]:
        """Advance one step.

        Args:
            actions: (n_agents,) integer actions of the controlled team; each
                must be available. With probability ``sticky_prob`` (drawn
                independently per agent) an agent's previous *executed* action
                is executed instead; on the first step of an episode the chosen
                action is always executed.

        Returns:
            ``(team_reward, terminated, info)``: ``team_reward`` is the raw mpe2
            reward of ``TEAM_REWARD_AGENT[name]``; ``terminated`` is always
            False (MPE tasks have no terminal states); ``info["episode_limit"]``
            is True on the 25th step, after which the episode is over.

        Raises:
            ValueError: wrong shape, non-integer or unavailable actions.
            RuntimeError: the episode is over (call ``reset``).
        """
        if self._done:
            raise RuntimeError("episode is over: call reset(seed) before step()")
        chosen = self._check_actions(actions)
        executed = chosen.copy()
        if self._prev_actions is not None and self.sticky_prob > 0.0:
            stick = self._sticky_rng.random(self.info.n_agents) < self.sticky_prob
            executed = np.where(stick, self._prev_actions, chosen).astype(np.int64)
        raw: dict[str, int] = {a: int(executed[i]) for i, a in enumerate(self.agent_names)}
        raw.update(self._opponent.act({a: self._obs[a] for a in self.opponent_names}))
        obs, rewards, _, truncations, _ = self._env.step(raw)
        self._obs = {a: np.asarray(obs[a], dtype=np.float32) for a in self.all_agent_names}
        self._prev_actions = executed
        self._t += 1
        limit = self._t >= EPISODE_LIMIT
        assert limit == all(truncations[a] for a in self.all_agent_names)
        self._done = limit
        self._last = StepRecord(
            chosen_actions=chosen,
            executed_actions=executed,
            raw_actions=raw,
            raw_rewards={a: float(rewards[a]) for a in self.all_agent_names},
        )
        return float(rewards[self._spec.team_reward_agent]), False, {"episode_limit": limit}

    def close(self) -> None:
        """Release the mpe2 environment."""
        self._env.close()

    # --------------------------------------------------------------- extras
    @property
    def t(self) -> int:
        """Steps taken in the current episode."""
        return self._t

    @property
    def last_step(self) -> StepRecord:
        """The :class:`StepRecord` of the last ``step`` (RuntimeError before one)."""
        if self._last is None:
            raise RuntimeError("no step taken in this episode yet")
        return self._last

    def raw_observations(self) -> Mapping[str, np.ndarray]:
        """mpe2 agent name -> its current raw (obs_dim_of_agent,) float32 observation."""
        return dict(self._obs)

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self.info.n_agents,):
            raise ValueError(
                f"actions must have shape ({self.info.n_agents},), got {a.shape}"
            )
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions must be integers, got dtype {a.dtype}")
        a = a.astype(np.int64)
        if np.any(a < 0) or np.any(a >= self.info.n_actions):
            raise ValueError(f"actions must be in [0, {self.info.n_actions}), got {a.tolist()}")
        if not np.all(self._avail[np.arange(self.info.n_agents), a]):
            raise ValueError(f"unavailable action in {a.tolist()}")
        return a


def make_env(
    name: str, *, opponent: str = "scripted", sticky_prob: float = 0.0, seed: int = 0
) -> TeamEnv:
    """Build a :class:`TeamEnv`, already reset with ``seed``.

    Args:
        name: one of ``ENV_NAMES``.
        opponent: ``"scripted"`` (default) or ``"random"``.
        sticky_prob: sticky-action probability ``p`` in ``[0, 1]`` (appendix E.3),
            applied to the controlled team.
        seed: seed of the first episode (later episodes: ``reset(seed)``).

    Raises:
        ValueError: unknown name/opponent (the message lists the valid ones),
            ``sticky_prob`` outside ``[0, 1]`` or not a number, negative seed.
    """
    if name not in _TASKS:
        raise ValueError(f"unknown environment {name!r}; valid environments: {', '.join(ENV_NAMES)}")
    if opponent not in OPPONENT_NAMES:
        raise ValueError(
            f"unknown opponent {opponent!r}; valid opponents: {', '.join(OPPONENT_NAMES)}"
        )
    if isinstance(sticky_prob, bool) or not isinstance(sticky_prob, numbers.Real):
        raise ValueError(f"sticky_prob must be a number in [0, 1], got {sticky_prob!r}")
    p = float(sticky_prob)
    if math.isnan(p) or not 0.0 <= p <= 1.0:
        raise ValueError(f"sticky_prob must be in [0, 1], got {sticky_prob!r}")
    return TeamEnv(name, opponent, p, _check_seed(seed))
