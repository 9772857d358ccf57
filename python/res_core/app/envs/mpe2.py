"""The paper's particle tasks on PettingZoo's mpe2 (1.1.x), N copies behind the team-env protocol.

=====================  =====================  ==========================  ==================
name                   mpe2 task              learning team               opponents
=====================  =====================  ==========================  ==================
predator_prey          simple_tag_v3          adversary_0..2 (predators)  agent_0 (prey)
physical_deception     simple_adversary_v3    agent_0, agent_1            adversary_0
world                  simple_world_comm_v3   leadadversary_0,            agent_0, agent_1
                                              adversary_0..2
covert_communication   simple_crypto_v3       bob_0, alice_0              eve_0
cooperative_navigation simple_spread_v3       agent_0..2                  none
=====================  =====================  ==========================  ==================

Team reward, as in the RES authors' code (``reward[0]`` of the cooperating agents for simple_tag
and simple_world, ``reward[-1]`` for simple_adversary and simple_crypto): the raw reward of one
representative agent (``TEAM_REWARD_AGENT``). In predator_prey, physical_deception and
covert_communication every learner receives that same reward; in world the adversaries' differ by
their own distance shaping and the leader's is the team's. cooperative_navigation has no
representative: its team reward is the sum of the three agents' rewards (what the generic
PettingZoo suite computes with ``team_reward sum``).

World's leader acts in Discrete(20) (``say x move``); as in the paper (action dim 5) it is reduced
to movement: team action a is sent as raw action a (say_0, move a). Every learner then has K = 5
(4 in covert communication) and every action is available.

Opponents (``scripted`` or ``random``, ``res_core.app.envs.scripted`` in mpe2's encoding) act on
their raw mpe2 observations; their randomness, like the sticky actions', comes from the episode's
seeds. The state is mpe2's ``state()``: every agent's raw observation, concatenated.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Optional

import numpy as np

#: The mpe2 releases this adapter is written and tested for. mpe2 1.2 renamed the tasks
#: (simple_tag_v3 -> v4, ...) and made success on simple_tag's last cycle a termination, which
#: changes the episodes this module promises; it is refused rather than half-supported.
SUPPORTED_MPE2 = (">=1.1", "<1.2")


class UnsupportedMPE2Error(ImportError):
    """The installed mpe2 is missing or outside :data:`SUPPORTED_MPE2`."""


def _check_mpe2_version(found: Optional[str]) -> None:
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


def _installed_mpe2_version() -> Optional[str]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mpe2")
    except PackageNotFoundError:
        return None


_check_mpe2_version(_installed_mpe2_version())
from mpe2 import simple_adversary_v3, simple_crypto_v3, simple_spread_v3, simple_tag_v3, simple_world_comm_v3  # noqa: E402

from res_core.app.envs.base import (EnvInfo, Observation, SeedsLike, StepResult, StickyActions,  # noqa: E402
                                    as_episode_seeds, check_team_actions)
from res_core.app.envs.paper.vec_env import EPISODE_LIMIT  # noqa: E402
from res_core.app.envs.registry import SUITES  # noqa: E402
from res_core.app.envs.scripted import MPE2_MOVES, Encoding, RandomOpponents, ScriptedOpponents  # noqa: E402

__all__ = ["Mpe2TeamEnv", "StepRecord", "TEAM_REWARD_AGENT", "MPE2_ENCODING", "UnsupportedMPE2Error",
           "make_mpe2_team_env"]

#: mpe2's action encoding; in simple_world_comm a predator inside a forest shows at (0, 0).
MPE2_ENCODING = Encoding(moves=MPE2_MOVES, hidden_threats=True)
SUM = "sum"  # team reward: the sum over the learning team


@dataclass(frozen=True)
class _TaskSpec:
    module: ModuleType
    team: tuple[str, ...]
    team_reward: str  #: an agent whose raw reward is the team's, or SUM
    n_team_actions: tuple[int, ...]  #: per learner, <= its raw mpe2 action count


_TASKS: dict[str, _TaskSpec] = {
    "predator_prey": _TaskSpec(simple_tag_v3, ("adversary_0", "adversary_1", "adversary_2"), "adversary_0", (5, 5, 5)),
    "physical_deception": _TaskSpec(simple_adversary_v3, ("agent_0", "agent_1"), "agent_1", (5, 5)),
    "world": _TaskSpec(simple_world_comm_v3, ("leadadversary_0", "adversary_0", "adversary_1", "adversary_2"),
                       "leadadversary_0", (5, 5, 5, 5)),  # leader reduced from Discrete(20) to movement (say_0)
    "covert_communication": _TaskSpec(simple_crypto_v3, ("bob_0", "alice_0"), "alice_0", (4, 4)),
    "cooperative_navigation": _TaskSpec(simple_spread_v3, ("agent_0", "agent_1", "agent_2"), SUM, (5, 5, 5)),
}
assert tuple(_TASKS) == SUITES["mpe2"].tasks  # the registry owns the names

#: task -> the mpe2 agent whose raw reward is the team reward (SUM: the team's sum).
TEAM_REWARD_AGENT: dict[str, str] = {k: v.team_reward for k, v in _TASKS.items()}


@dataclass(frozen=True)
class StepRecord:
    """What one copy did in the last ``step`` (for logging and tests): chosen_actions and
    executed_actions (n,) int64 (after sticky replacement), raw_actions and raw_rewards of every
    mpe2 agent."""

    chosen_actions: np.ndarray
    executed_actions: np.ndarray
    raw_actions: dict[str, int]
    raw_rewards: dict[str, float]


class Mpe2TeamEnv:
    """N copies of one mpe2 task (``max_cycles = 25``), seen from the learning team.

    Args:
        task: one of ``SUITES["mpe2"].tasks``.
        n_envs: N >= 1.
        opponent: scripted or random (``none`` for cooperative_navigation).
        sticky_prob: p in [0, 1) of sticky actions.

    ``reset(seeds)``: copy e is ``reset(seed=seeds.env[e])``; the opponents draw from
    ``seeds.opponent``, the sticky coins from ``seeds.sticky``. Attributes: ``team``, ``opponents``,
    ``all_agents`` (the state's order) and ``last_step`` (a StepRecord per copy).
    """

    can_continue = False

    def __init__(self, task: str, n_envs: int, *, opponent: str = "scripted", sticky_prob: float = 0.0):
        if task not in _TASKS:
            raise ValueError(f"task: unknown mpe2 task {task!r}; valid tasks: {', '.join(_TASKS)}")
        valid = SUITES["mpe2"].opponent_names(task)
        if opponent not in valid:
            raise ValueError(f"opponent: unknown opponent {opponent!r} for {task}; valid opponents: {', '.join(valid)}")
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs: expected a positive int, got {n_envs!r}")
        spec = self._spec = _TASKS[task]
        self.task, self.n_envs = task, n_envs
        self._envs = [spec.module.parallel_env(max_cycles=EPISODE_LIMIT, continuous_actions=False) for _ in range(n_envs)]
        first = self._envs[0]
        self.all_agents: tuple[str, ...] = tuple(first.possible_agents)
        self.team: tuple[str, ...] = spec.team
        self.opponents: tuple[str, ...] = tuple(a for a in self.all_agents if a not in spec.team)
        self._obs_dims = {a: int(first.observation_space(a).shape[0]) for a in self.all_agents}
        K = max(spec.n_team_actions)
        self._avail = np.zeros((len(spec.team), K), bool)  # (n, K)
        for i, k in enumerate(spec.n_team_actions):
            self._avail[i, :k] = True
        self.info = EnvInfo(n_agents=len(spec.team), n_actions=K, obs_dim=max(self._obs_dims[a] for a in spec.team),
                            state_dim=sum(self._obs_dims.values()), episode_limit=EPISODE_LIMIT)
        self._opponent = self._make_opponent(opponent, first)
        self.sticky = StickyActions(sticky_prob, self.info.n_agents, EPISODE_LIMIT)
        self._obs: list[dict[str, np.ndarray]] = []
        self.t = 0
        self.last_step: list[StepRecord] = []

    def _make_opponent(self, name: str, env):
        if not self.opponents:
            return None
        n_actions = {int(env.action_space(a).n) for a in self.opponents}
        assert len(n_actions) == 1, n_actions
        if name == "random":
            return RandomOpponents(self.task, len(self.opponents), n_actions.pop())
        return ScriptedOpponents(self.task, len(self.opponents), n_actions.pop(), MPE2_ENCODING)

    def reset(self, seeds: SeedsLike) -> None:
        s = as_episode_seeds(seeds, self.n_envs)
        self._obs = []
        for env, seed in zip(self._envs, s.env.tolist()):
            obs, _ = env.reset(seed=seed)
            self._obs.append({a: np.asarray(obs[a], np.float32) for a in self.all_agents})
        if self._opponent is not None:
            self._opponent.reset(s.opponent, EPISODE_LIMIT)
        self.sticky.reset(s.sticky)
        self.t, self.last_step = 0, []

    def observe(self) -> Observation:
        n, d = self.info.n_agents, self.info.obs_dim
        obs = np.zeros((self.n_envs, n, d), np.float32)  # (N, n, d), zero-padded per agent
        for e, raw in enumerate(self._obs):
            for i, a in enumerate(self.team):
                obs[e, i, : raw[a].shape[0]] = raw[a]
        state = np.stack([np.concatenate([raw[a] for a in self.all_agents]) for raw in self._obs])  # (N, S)
        return Observation(obs, state.astype(np.float32), np.broadcast_to(self._avail, (self.n_envs, *self._avail.shape)).copy())

    def step(self, actions: np.ndarray) -> StepResult:
        chosen = check_team_actions(actions, self.n_envs, self.info)  # (N, n)
        if not self._obs or self.t >= EPISODE_LIMIT:
            raise RuntimeError("episode is over: call reset(seeds) before step()")
        if not np.all(self._avail[np.arange(self.info.n_agents), chosen]):
            raise ValueError(f"actions: an unavailable action in {chosen.tolist()}")
        executed = self.sticky.apply(chosen, self.t, np.broadcast_to(self._avail, (self.n_envs, *self._avail.shape)))  # (N, n)
        opp_actions = None
        if self._opponent is not None:
            opp_obs = np.stack([np.stack([raw[a] for a in self.opponents]) for raw in self._obs])  # (N, nO, dO)
            opp_actions = self._opponent.act(opp_obs.astype(np.float32), self.t)  # (N, nO)
        reward = np.zeros(self.n_envs)
        self.last_step = []
        for e, env in enumerate(self._envs):
            raw = {a: int(executed[e, i]) for i, a in enumerate(self.team)}
            if opp_actions is not None:
                raw.update({a: int(opp_actions[e, j]) for j, a in enumerate(self.opponents)})
            obs, rewards, _, _, _ = env.step(raw)
            self._obs[e] = {a: np.asarray(obs[a], np.float32) for a in self.all_agents}
            team_agent = self._spec.team_reward
            reward[e] = sum(float(rewards[a]) for a in self.team) if team_agent == SUM else float(rewards[team_agent])
            self.last_step.append(StepRecord(chosen[e], executed[e], raw, {a: float(rewards[a]) for a in self.all_agents}))
        self.t += 1
        return StepResult(reward, np.zeros(self.n_envs, bool), np.full(self.n_envs, self.t == EPISODE_LIMIT))

    def close(self) -> None:
        for env in self._envs:
            env.close()


def make_mpe2_team_env(options, n_envs: int, *, horizon: Optional[int], sticky_prob: float) -> Mpe2TeamEnv:
    """The registry's factory (``res_core.app.envs.registry.make_team_env``)."""
    if horizon is not None and horizon != EPISODE_LIMIT:
        raise ValueError(f"horizon: mpe2 episodes cannot run past their {EPISODE_LIMIT} steps, got {horizon}")
    return Mpe2TeamEnv(options.env, n_envs, opponent=options.opponent, sticky_prob=sticky_prob)
