"""Any PettingZoo ``ParallelEnv`` with Discrete actions behind the team-env protocol (N copies).

``env = "MODULE[:FACTORY]"``: ``importlib.import_module(MODULE).FACTORY(**env_kwargs)`` builds one
copy (FACTORY defaults to ``parallel_env``). The team is ``possible_agents``, every one of them
learning. What the adapter needs of the env, and what it makes of it:

* **actions**: every agent's space is ``Discrete`` of one size K (``start`` is added back when
  sending). An agent that has left the episode (terminated or truncated) has only action 0
  available, and its actions are never sent.
* **observations**: a ``Box``, flattened to float32 and zero-padded to the largest agent's; a
  ``Dict`` observation uses its ``observation`` entry (or its only Box). An agent that has left
  sees zeros.
* **action masks**: an ``action_mask`` in the observation dict or the info dict, where present.
* **state**: ``env.state()`` flattened where the env has it, else the agents' observations
  concatenated.
* **team reward**: the sum (``team_reward="sum"``) or the mean of the rewards of the agents
  present at the step.
* **episode limit**: ``episode_limit`` if given, else the env's ``max_cycles`` (a factory keyword
  or an attribute of the env). Reaching it is a truncation (bootstrapped), as in PyMARL; the env
  cutting the episode itself is one too. An episode whose last agents all terminated is terminal.

An env the adapter cannot serve raises ``UnservableEnvError`` (a ConfigError: res-train exits 2)
with one line naming the env, the agent and the space.
"""
from __future__ import annotations

import importlib
import inspect
import json
from typing import Any, Optional

import numpy as np

from res_core.app.config import ConfigError
from res_core.app.envs.base import (EnvInfo, Observation, SeedsLike, StepResult, StickyActions, as_episode_seeds,
                                    check_team_actions)

__all__ = ["PettingZooTeamEnv", "UnservableEnvError", "make_pettingzoo_team_env", "load_factory"]


class UnservableEnvError(ConfigError):
    """The PettingZoo env cannot be served by the adapter (the message names env, agent and space)."""


def load_factory(env: str):
    """The callable ``MODULE[:FACTORY]`` names (FACTORY defaults to ``parallel_env``)."""
    module_name, _, factory_name = env.partition(":")
    factory_name = factory_name or "parallel_env"
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise UnservableEnvError(f"env {env}: cannot import {module_name} ({e})") from None
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise UnservableEnvError(f"env {env}: module {module_name} has no factory {factory_name!r} (pass MODULE:FACTORY)")
    return factory


def _flat_size(space) -> int:
    return int(np.prod(space.shape)) if space.shape else 1


def _obs_part(env_name: str, agent: str, space) -> tuple[Optional[str], int]:
    """(the Dict key holding the Box, or None for a Box; its flattened size)."""
    kind = type(space).__name__
    if kind == "Box":
        return None, _flat_size(space)
    if kind == "Dict":
        boxes = {k: s for k, s in space.spaces.items() if type(s).__name__ == "Box" and k != "action_mask"}
        key = "observation" if "observation" in boxes else (next(iter(boxes)) if len(boxes) == 1 else None)
        if key is not None:
            return key, _flat_size(boxes[key])
        raise UnservableEnvError(f"env {env_name}: agent {agent}'s observation space {space} has no single Box entry "
                                 "(use an 'observation' Box)")
    raise UnservableEnvError(f"env {env_name}: agent {agent}'s observation space {space} is not a Box or a Dict with a Box")


def _max_cycles(env, kwargs: dict[str, Any], factory) -> Optional[int]:
    """The env's own time limit: the max_cycles keyword, an attribute, or the factory's default."""
    if isinstance(kwargs.get("max_cycles"), int):
        return kwargs["max_cycles"]
    inner = getattr(env, "unwrapped", env)
    for obj in (env, inner, getattr(inner, "env", None)):
        value = getattr(obj, "max_cycles", None)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    try:
        default = inspect.signature(factory).parameters.get("max_cycles")
    except (TypeError, ValueError):
        default = None
    return default.default if default is not None and isinstance(default.default, int) else None


class PettingZooTeamEnv:
    """N copies of a PettingZoo ParallelEnv, every agent in the learning team (module docstring).

    Args:
        env: "MODULE[:FACTORY]".
        n_envs: N >= 1.
        env_kwargs: keyword arguments of the factory.
        team_reward: "sum" or "mean".
        episode_limit: the time limit T (None: the env's max_cycles).
        sticky_prob: p in [0, 1) of sticky actions.
    """

    can_continue = False

    def __init__(self, env: str, n_envs: int, *, env_kwargs: Optional[dict[str, Any]] = None, team_reward: str = "sum",
                 episode_limit: Optional[int] = None, sticky_prob: float = 0.0):
        factory, kwargs = load_factory(env), dict(env_kwargs or {})
        self.name, self.n_envs, self.team_reward = env, n_envs, team_reward
        try:
            self._envs = [factory(**kwargs) for _ in range(n_envs)]
        except Exception as e:  # noqa: BLE001 - the factory is the user's: any failure is a bad setting
            raise UnservableEnvError(f"env {env}: {type(e).__name__} from its factory with env_kwargs {kwargs}: {e}") from None
        first = self._envs[0]
        self.agents: tuple[str, ...] = tuple(first.possible_agents)
        if not self.agents:
            raise UnservableEnvError(f"env {env}: it has no possible_agents")
        self._K, self._start = self._action_spaces(first)
        parts = {a: _obs_part(env, a, first.observation_space(a)) for a in self.agents}
        self._obs_key = {a: parts[a][0] for a in self.agents}
        self._obs_size = {a: parts[a][1] for a in self.agents}
        limit = episode_limit if episode_limit is not None else _max_cycles(first, kwargs, factory)
        if limit is None:
            raise UnservableEnvError(f"env {env}: no max_cycles found; pass --episode-limit")
        self._has_state = callable(getattr(first, "state", None)) and self._probe_state(first)
        state_dim = self._state_size(first) if self._has_state else sum(self._obs_size.values())
        self.info = EnvInfo(n_agents=len(self.agents), n_actions=self._K, obs_dim=max(self._obs_size.values()),
                            state_dim=state_dim, episode_limit=int(limit))
        self.sticky = StickyActions(sticky_prob, self.info.n_agents, self.info.episode_limit)
        N, n = n_envs, self.info.n_agents
        self._obs = np.zeros((N, n, self.info.obs_dim), np.float32)  # (N, n, d)
        self._state = np.zeros((N, state_dim), np.float32)  # (N, S)
        self._avail = np.zeros((N, n, self._K), bool)  # (N, n, K)
        self._alive = np.zeros((N, n), bool)  # (N, n): the agent is in its episode
        self._running = np.zeros(N, bool)  # (N,): the episode has not ended
        self.t = 0

    def _action_spaces(self, env) -> tuple[int, dict[str, int]]:
        sizes, starts = {}, {}
        for a in self.agents:
            space = env.action_space(a)
            if type(space).__name__ != "Discrete":
                raise UnservableEnvError(f"env {self.name}: agent {a}'s action space {space} is not Discrete "
                                         "(continuous and MultiDiscrete actions cannot be served)")
            sizes[a], starts[a] = int(space.n), int(getattr(space, "start", 0))
        if len(set(sizes.values())) != 1:
            other = next(a for a in self.agents if sizes[a] != sizes[self.agents[0]])
            raise UnservableEnvError(f"env {self.name}: agent {other}'s action space {env.action_space(other)} differs "
                                     f"from {self.agents[0]}'s {env.action_space(self.agents[0])} (one K for all agents)")
        return sizes[self.agents[0]], starts

    def _probe_state(self, env) -> bool:
        try:
            env.reset(seed=0)
            np.asarray(env.state(), np.float32)
        except (NotImplementedError, AttributeError, TypeError):
            return False
        return True

    def _state_size(self, env) -> int:
        return int(np.asarray(env.state()).size)

    # ---------------------------------------------------------------- protocol
    def reset(self, seeds: SeedsLike) -> None:
        s = as_episode_seeds(seeds, self.n_envs)
        for e, env in enumerate(self._envs):
            obs, infos = env.reset(seed=int(s.env[e]))
            self._alive[e] = [a in obs for a in self.agents]
            self._store(e, env, obs, infos)
        self._running[:] = True
        self.sticky.reset(s.sticky)
        self.t = 0

    def observe(self) -> Observation:
        return Observation(self._obs.copy(), self._state.copy(), self._avail.copy())

    def step(self, actions: np.ndarray) -> StepResult:
        chosen = check_team_actions(actions, self.n_envs, self.info)  # (N, n)
        if not self._running.any():
            raise RuntimeError("every episode is over: call reset(seeds)")
        ok = self._avail[np.arange(self.n_envs)[:, None], np.arange(self.info.n_agents)[None], chosen]  # (N, n)
        if not ok[self._running].all():
            e, i = np.argwhere(~ok & self._running[:, None])[0]
            raise ValueError(f"actions: agent {self.agents[i]} of env {e} chose unavailable action {chosen[e, i]}")
        executed = self.sticky.apply(chosen, self.t)  # (N, n)
        reward = np.zeros(self.n_envs)
        terminated, truncated = np.zeros(self.n_envs, bool), np.zeros(self.n_envs, bool)
        self.t += 1
        for e, env in enumerate(self._envs):
            if self._running[e]:
                reward[e], terminated[e], truncated[e] = self._step_one(e, env, executed[e])
        return StepResult(reward, terminated, truncated)

    def _step_one(self, e: int, env, executed: np.ndarray) -> tuple[float, bool, bool]:
        """Step copy e; (team reward, terminated, truncated)."""
        send = {a: int(executed[i]) + self._start[a] for i, a in enumerate(self.agents) if self._alive[e, i]}
        obs, rewards, terms, truncs, infos = env.step(send)
        present = [float(rewards[a]) for a in self.agents if a in rewards]
        team = sum(present) if self.team_reward == "sum" else (sum(present) / len(present) if present else 0.0)
        leaving = [a for a in self.agents if a in send and (terms.get(a, False) or truncs.get(a, False))]
        self._alive[e] = [self._alive[e, i] and a not in leaving and a in obs for i, a in enumerate(self.agents)]
        self._store(e, env, obs, infos)
        ended = not self._alive[e].any() or not getattr(env, "agents", True)
        cut = any(truncs.get(a, False) for a in leaving)
        if ended:
            self._running[e] = False
            return team, not cut, cut
        if self.t >= self.info.episode_limit:  # our time limit
            self._running[e] = False
            return team, False, True
        return team, False, False

    def _store(self, e: int, env, obs: dict, infos: dict) -> None:
        """Copy e's observations, masks and state after a reset or step."""
        d = self.info.obs_dim
        for i, a in enumerate(self.agents):
            self._obs[e, i] = 0.0
            self._avail[e, i] = False
            if not self._alive[e, i] or a not in obs:
                self._avail[e, i, 0] = True  # an agent that has left: only action 0, never sent
                continue
            raw = obs[a]
            key = self._obs_key[a]
            flat = np.asarray(raw[key] if key is not None else raw, np.float32).reshape(-1)
            self._obs[e, i, : min(flat.size, d)] = flat[:d]
            mask = raw.get("action_mask") if isinstance(raw, dict) else None
            if mask is None and isinstance(infos.get(a), dict):
                mask = infos[a].get("action_mask")
            self._avail[e, i] = True if mask is None else np.asarray(mask, bool).reshape(-1)[: self._K]
            if not self._avail[e, i].any():
                raise RuntimeError(f"env {self.name}: agent {a}'s action_mask allows no action")
        if self._has_state:
            self._state[e] = np.asarray(env.state(), np.float32).reshape(-1)
        else:
            self._state[e] = np.concatenate([self._obs[e, i, : self._obs_size[a]] for i, a in enumerate(self.agents)])

    def close(self) -> None:
        for env in self._envs:
            env.close()


def make_pettingzoo_team_env(options, n_envs: int, *, horizon: Optional[int], sticky_prob: float) -> PettingZooTeamEnv:
    """The registry's factory (``res_core.app.envs.registry.make_team_env``)."""
    env = PettingZooTeamEnv(options.env, n_envs, env_kwargs=json.loads(options.env_kwargs), team_reward=options.team_reward,
                            episode_limit=options.episode_limit, sticky_prob=sticky_prob)
    if horizon is not None and horizon != env.info.episode_limit:
        env.close()
        raise ValueError(f"horizon: PettingZoo episodes cannot run past their {env.info.episode_limit} steps, got {horizon}")
    return env
