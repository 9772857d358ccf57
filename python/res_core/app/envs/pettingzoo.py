"""Any PettingZoo ``ParallelEnv`` with Discrete actions behind the team-env protocol (N copies).

``env = "MODULE[:FACTORY]"``: ``importlib.import_module(MODULE).FACTORY(**env_kwargs)`` builds one
copy (FACTORY defaults to ``parallel_env``). The team is ``possible_agents``, every one of them
learning. What the adapter needs of the env, and what it makes of it:

* **actions**: every agent's space is ``Discrete`` of one size K (``start`` is added back when
  sending). Actions are sent only for the agents in the episode.
* **observations**: a ``Box``, flattened to float32 and zero-padded to the largest agent's; a
  ``Dict`` observation uses its ``observation`` entry (or its only Box). An observation whose size
  differs from its space's, or that holds NaN or inf, is refused.
* **action masks**: an ``action_mask`` in the observation dict or the info dict, where present.
* **state**: ``env.state()`` flattened where the env has it and it works after ``reset``, else the
  agents' observations concatenated (with a warning saying why).
* **team reward**: the sum (``team_reward="sum"``) or the mean of the rewards of the agents
  present at the step. A reward that is not finite, or beyond ±``MAX_ABS_REWARD``, is refused.
* **episode limit**: ``episode_limit`` if given, else the env's ``max_cycles`` (a factory keyword
  or an attribute of the env); it must be >= 1. Reaching it is a truncation, as in PyMARL.

Episode ends, as Gymnasium defines them, agent by agent: an agent whose step reports both
``terminated`` and ``truncated`` terminated. An agent that **terminated** has left: from the next
observation on it sees zeros and has only action 0 (SMAC's dead agents). An agent that was
**truncated** keeps, in the observation after that step, its real last observation and mask (the
state the TD target bootstraps from); after that it has left too. The episode ends when no agent
is left in it (or the env's ``agents`` is empty); it is **terminated** if none of the agents leaving
on that step was truncated, else **truncated** (bootstrapped). Our own limit is a truncation unless
the env terminated on that step. An agent that joins after ``reset`` acts from the step it
first appears in the observations.

An env the adapter cannot serve raises ``UnservableEnvError`` (a ConfigError: res-train exits 2)
with one line naming the env, the agent and what is wrong.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import json
import warnings
from typing import Any, Optional

import numpy as np

from res_core.app.envs.base import (EnvInfo, Observation, SeedsLike, StepResult, StickyActions, as_episode_seeds,
                                    check_team_actions)
from res_core.app.errors import EnvWarning, UnservableEnvError

__all__ = ["PettingZooTeamEnv", "UnservableEnvError", "make_pettingzoo_team_env", "load_factory", "env_module_provenance",
           "MAX_ABS_REWARD"]

#: The largest reward magnitude an agent may report: beyond it the float32 learner's squared TD
#: error (returns of up to T·r/(1 − γ), squared, summed over a batch) overflows to inf.
MAX_ABS_REWARD = 1e12


def _split(env: str) -> tuple[str, str]:
    module_name, _, factory_name = env.partition(":")
    return module_name, factory_name or "parallel_env"


def load_factory(env: str):
    """The callable ``MODULE[:FACTORY]`` names (FACTORY defaults to ``parallel_env``).

    UnservableEnvError with one line if the module cannot be imported (whatever its import
    raises, ``sys.exit`` included) or has no such callable."""
    module_name, factory_name = _split(env)
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise UnservableEnvError(f"env {env}: cannot import {module_name} ({e})") from None
    except SystemExit as e:
        raise UnservableEnvError(f"env {env}: importing {module_name} called sys.exit({e.code!r})") from None
    except Exception as e:  # noqa: BLE001 - the module is the user's: any failure is a bad setting
        raise UnservableEnvError(f"env {env}: importing {module_name} raised {type(e).__name__}: {_one_line(e)}") from None
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise UnservableEnvError(f"env {env}: module {module_name} has no factory {factory_name!r} (pass MODULE:FACTORY)")
    return factory


def env_module_provenance(env: str) -> dict[str, Optional[str]]:
    """Where ``MODULE`` of ``MODULE[:FACTORY]`` comes from: ``{"module", "file", "sha256"}``, the
    file's path and the SHA-256 of its bytes (None where the module has no file)."""
    module_name, _ = _split(env)
    try:
        spec = importlib.util.find_spec(module_name)
    except (ImportError, ValueError):
        spec = None
    origin = spec.origin if spec is not None and spec.has_location else None
    digest = None
    if origin is not None:
        try:
            with open(origin, "rb") as f:
                digest = hashlib.sha256(f.read()).hexdigest()
        except OSError:
            digest = None
    return {"module": module_name, "file": origin, "sha256": digest}


def _one_line(e: BaseException) -> str:
    return (str(e).splitlines() or [""])[0][:200]


def _flat_size(space) -> int:
    return int(np.prod(space.shape)) if space.shape else 1


def _obs_part(env_name: str, agent: str, space) -> tuple[Optional[str], int]:
    """(the Dict key holding the Box, or None for a Box; its flattened size)."""
    kind = type(space).__name__
    if kind == "Box":
        key, size = None, _flat_size(space)
    elif kind == "Dict":
        boxes = {k: s for k, s in space.spaces.items() if type(s).__name__ == "Box" and k != "action_mask"}
        key = "observation" if "observation" in boxes else (next(iter(boxes)) if len(boxes) == 1 else None)
        if key is None:
            raise UnservableEnvError(f"env {env_name}: agent {agent}'s observation space {space} has no single Box "
                                     "entry (use an 'observation' Box)")
        size = _flat_size(boxes[key])
    else:
        raise UnservableEnvError(f"env {env_name}: agent {agent}'s observation space {space} is not a Box or a Dict "
                                 "with a Box")
    if size < 1:
        raise UnservableEnvError(f"env {env_name}: agent {agent}'s observation space {space} holds no values")
    return key, size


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


def _check_parallel_env(env_name: str, obj: Any) -> None:
    """Refuse what a factory returned unless it is (or looks like) a ParallelEnv."""
    try:
        from pettingzoo.utils.env import AECEnv, ParallelEnv
    except ImportError:
        raise UnservableEnvError(f"env {env_name}: the pettingzoo suite needs PettingZoo: "
                                 "pip install 'res_core[pettingzoo]'") from None
    if isinstance(obj, ParallelEnv):
        return
    if isinstance(obj, AECEnv) or hasattr(obj, "agent_selection"):
        raise UnservableEnvError(f"env {env_name}: its factory returned an AEC env ({type(obj).__name__}), not a "
                                 "ParallelEnv; name the module's parallel factory or wrap it with "
                                 "pettingzoo.utils.conversions.aec_to_parallel")
    missing = [name for name in ("possible_agents", "reset", "step", "observation_space", "action_space")
               if not hasattr(obj, name)]
    if missing:
        raise UnservableEnvError(f"env {env_name}: its factory returned {type(obj).__name__} {repr(obj)[:60]}, "
                                 f"not a PettingZoo ParallelEnv (it has no {', '.join(missing)})")


class PettingZooTeamEnv:
    """N copies of a PettingZoo ParallelEnv, every agent in the learning team (module docstring).

    Args:
        env: "MODULE[:FACTORY]".
        n_envs: N >= 1.
        env_kwargs: keyword arguments of the factory.
        team_reward: "sum" or "mean".
        episode_limit: the time limit T (None: the env's max_cycles).
        sticky_prob: p in [0, 1) of sticky actions.

    Attributes: ``agents`` (the team, ``possible_agents``' order), ``state_source`` ("state()" or
    "observations") and ``provenance`` (``env_module_provenance(env)``).
    """

    can_continue = False

    def __init__(self, env: str, n_envs: int, *, env_kwargs: Optional[dict[str, Any]] = None, team_reward: str = "sum",
                 episode_limit: Optional[int] = None, sticky_prob: float = 0.0):
        factory, kwargs = load_factory(env), dict(env_kwargs or {})
        self.name, self.n_envs, self.team_reward = env, n_envs, team_reward
        self.t = 0  # the step of the running episodes (messages name it)
        self.provenance = env_module_provenance(env)
        self._envs = []
        try:
            for _ in range(n_envs):
                try:
                    copy = factory(**kwargs)
                except Exception as e:  # noqa: BLE001 - the factory is the user's: any failure is a bad setting
                    raise UnservableEnvError(f"env {env}: {type(e).__name__} from its factory with env_kwargs {kwargs}: "
                                             f"{_one_line(e)}") from None
                _check_parallel_env(env, copy)
                self._envs.append(copy)
            self._describe(self._envs[0], kwargs, factory, episode_limit)
        except BaseException:
            self.close()
            raise
        self.sticky = StickyActions(sticky_prob, self.info.n_agents, self.info.episode_limit)
        N, n = n_envs, self.info.n_agents
        self._obs = np.zeros((N, n, self.info.obs_dim), np.float32)  # (N, n, d)
        self._state = np.zeros((N, self.info.state_dim), np.float32)  # (N, S)
        self._avail = np.zeros((N, n, self._K), bool)  # (N, n, K)
        self._alive = np.zeros((N, n), bool)  # (N, n): the agent acts in its episode
        self._departed = np.zeros((N, n), bool)  # (N, n): the agent has left its episode
        self._running = np.zeros(N, bool)  # (N,): the episode has not ended

    def _describe(self, first, kwargs: dict[str, Any], factory, episode_limit: Optional[int]) -> None:
        """Spaces, limit and state of the first copy -> self.info (UnservableEnvError if unservable)."""
        env = self.name
        self.agents: tuple[str, ...] = tuple(getattr(first, "possible_agents", ()) or ())
        if not self.agents:
            raise UnservableEnvError(f"env {env}: it has no possible_agents")
        self._K, self._start = self._action_spaces(first)
        self._obs_space = {a: first.observation_space(a) for a in self.agents}
        parts = {a: _obs_part(env, a, self._obs_space[a]) for a in self.agents}
        self._obs_key = {a: parts[a][0] for a in self.agents}
        self._obs_size = {a: parts[a][1] for a in self.agents}
        limit = episode_limit if episode_limit is not None else _max_cycles(first, kwargs, factory)
        if limit is None:
            raise UnservableEnvError(f"env {env}: no max_cycles found; pass --episode-limit")
        if limit < 1:
            source = "episode_limit" if episode_limit is not None else "its max_cycles"
            raise UnservableEnvError(f"env {env}: an episode limit of {limit} steps ({source}); it must be >= 1")
        obs = self._probe_reset(first)
        self.state_source = self._probe_state(first)
        state_dim = (int(np.asarray(first.state()).size) if self.state_source == "state()"
                     else sum(self._obs_size.values()))
        self.info = EnvInfo(n_agents=len(self.agents), n_actions=self._K, obs_dim=max(self._obs_size.values()),
                            state_dim=state_dim, episode_limit=int(limit))
        for a in obs:  # the sizes and values of the first observations, checked once before training
            if a in self._obs_size:
                self._flat_obs(a, obs[a], e=0)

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

    def _probe_reset(self, env) -> dict:
        """reset(seed=0) once: it must return (observations, infos) dicts (every episode is reset
        with its own seed, so the probe changes none of them)."""
        try:
            out = env.reset(seed=0)
        except Exception as e:  # noqa: BLE001 - the env is the user's
            raise UnservableEnvError(f"env {self.name}: reset(seed=0) raised {type(e).__name__}: {_one_line(e)}") from None
        if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], dict) and isinstance(out[1], dict)):
            raise UnservableEnvError(f"env {self.name}: reset() returned {type(out).__name__}, not PettingZoo's "
                                     "(observations, infos) dicts")
        return out[0]

    def _probe_state(self, env) -> str:
        """"state()" if the env's state() works after reset, else "observations" (with a warning
        naming what failed)."""
        state = getattr(env, "state", None)
        if not callable(state):
            return "observations"
        try:
            value = np.asarray(state(), np.float32)
        except Exception as e:  # noqa: BLE001 - NotImplementedError is PettingZoo's "no state"; any failure falls back
            if not isinstance(e, NotImplementedError):
                warnings.warn(EnvWarning(f"env {self.name}: state() raised {type(e).__name__} ({_one_line(e)}); "
                                         "the state is the agents' observations concatenated"), stacklevel=2)
            return "observations"
        if value.size < 1 or not np.isfinite(value).all():
            warnings.warn(EnvWarning(f"env {self.name}: state() gave {value.size} values"
                                     f"{'' if value.size < 1 else ', not all finite'}; the state is the agents' "
                                     "observations concatenated"), stacklevel=2)
            return "observations"
        return "state()"

    # ---------------------------------------------------------------- protocol
    def reset(self, seeds: SeedsLike) -> None:
        s = as_episode_seeds(seeds, self.n_envs)
        self.t = 0
        self._departed[:] = False
        for e, env in enumerate(self._envs):
            obs, infos = env.reset(seed=int(s.env[e]))
            self._alive[e] = [a in obs for a in self.agents]
            self._store(e, env, obs, infos, self._alive[e])
        self._running[:] = True
        self.sticky.reset(s.sticky)

    def observe(self) -> Observation:
        return Observation(self._obs.copy(), self._state.copy(), self._avail.copy())

    def step(self, actions: np.ndarray) -> StepResult:
        chosen = check_team_actions(actions, self.n_envs, self.info)  # (N, n)
        if not self._running.any():
            raise RuntimeError("every episode is over: call reset(seeds)")
        ok = np.take_along_axis(self._avail, chosen[..., None], axis=-1)[..., 0]  # (N, n)
        if not ok[self._running].all():
            e, i = np.argwhere(~ok & self._running[:, None])[0]
            raise ValueError(f"actions: agent {self.agents[i]} of env {e} chose unavailable action {chosen[e, i]}")
        executed = self.sticky.apply(chosen, self.t, self._avail)  # (N, n)
        reward = np.zeros(self.n_envs)
        terminated, truncated = np.zeros(self.n_envs, bool), np.zeros(self.n_envs, bool)
        self.t += 1
        for e, env in enumerate(self._envs):
            if self._running[e]:
                reward[e], terminated[e], truncated[e] = self._step_one(e, env, executed[e])
        return StepResult(reward, terminated, truncated)

    def _step_one(self, e: int, env, executed: np.ndarray) -> tuple[float, bool, bool]:
        """Step copy e; (team reward, terminated, truncated) as the module docstring defines them."""
        send = {a: int(executed[i]) + self._start[a] for i, a in enumerate(self.agents) if self._alive[e, i]}
        obs, rewards, terms, truncs, infos = env.step(send)
        team = self._team_reward(e, rewards)
        term = np.array([a in send and bool(terms.get(a, False)) for a in self.agents])  # (n,)
        cut = np.array([a in send and bool(truncs.get(a, False)) for a in self.agents]) & ~term  # terminated wins
        self._departed[e] |= term | cut
        present = set(getattr(env, "agents", obs))
        self._alive[e] = [not self._departed[e, i] and a in obs and a in present for i, a in enumerate(self.agents)]
        self._store(e, env, obs, infos, self._alive[e] | cut)
        ended = not self._alive[e].any() or not getattr(env, "agents", True)
        if ended or self.t >= self.info.episode_limit:  # the env's end, or our time limit (a cut)
            self._running[e] = False
            env_terminated = ended and not cut.any()
            return team, env_terminated, not env_terminated
        return team, False, False

    def _team_reward(self, e: int, rewards: dict) -> float:
        present = []
        for a in self.agents:
            if a in rewards:
                r = float(rewards[a])
                if not np.isfinite(r) or abs(r) > MAX_ABS_REWARD:
                    raise UnservableEnvError(f"env {self.name}: agent {a}'s reward at step {self.t} (copy {e}) is {r}; "
                                             f"rewards must be finite and within ±{MAX_ABS_REWARD:g} (scale them)")
                present.append(r)
        if self.team_reward == "sum":
            return sum(present)
        return sum(present) / len(present) if present else 0.0

    def _flat_obs(self, a: str, raw: Any, e: int) -> np.ndarray:
        """Agent a's observation, flattened to float32 and checked against its space."""
        key = self._obs_key[a]
        flat = np.asarray(raw[key] if key is not None else raw, np.float32).reshape(-1)
        if flat.size != self._obs_size[a]:
            raise UnservableEnvError(f"env {self.name}: agent {a}'s observation at step {self.t} (copy {e}) has "
                                     f"{flat.size} values; its observation space {self._obs_space[a]} has {self._obs_size[a]}")
        if not np.isfinite(flat).all():
            bad = flat[~np.isfinite(flat)][0]
            raise UnservableEnvError(f"env {self.name}: agent {a}'s observation at step {self.t} (copy {e}) holds {bad}; "
                                     "observations must be finite (in float32)")
        return flat

    def _store(self, e: int, env, obs: dict, infos: dict, shown: np.ndarray) -> None:
        """Copy e's observations, masks and state after a reset or step; ``shown`` (n,): the agents
        whose real observation is kept (in the episode, or truncated on this step); the others see
        zeros and only action 0."""
        for i, a in enumerate(self.agents):
            self._obs[e, i] = 0.0
            self._avail[e, i] = False
            if not shown[i] or a not in obs:
                self._avail[e, i, 0] = True  # an agent that has left (or not yet joined): only action 0, never sent
                continue
            raw = obs[a]
            flat = self._flat_obs(a, raw, e)
            self._obs[e, i, : flat.size] = flat
            mask = raw.get("action_mask") if isinstance(raw, dict) else None
            if mask is None and isinstance(infos.get(a), dict):
                mask = infos[a].get("action_mask")
            self._avail[e, i] = True if mask is None else np.asarray(mask, bool).reshape(-1)[: self._K]
            if not self._avail[e, i].any():
                raise UnservableEnvError(f"env {self.name}: agent {a}'s action_mask at step {self.t} allows no action")
        if self.state_source == "state()":
            self._state[e] = self._env_state(e, env)
        else:
            self._state[e] = np.concatenate([self._obs[e, i, : self._obs_size[a]] for i, a in enumerate(self.agents)])

    def _env_state(self, e: int, env) -> np.ndarray:
        try:
            state = np.asarray(env.state(), np.float32).reshape(-1)
        except Exception as e_:  # noqa: BLE001 - the env is the user's
            raise UnservableEnvError(f"env {self.name}: state() raised {type(e_).__name__} at step {self.t} (copy {e}): "
                                     f"{_one_line(e_)}") from None
        if state.size != self.info.state_dim or not np.isfinite(state).all():
            raise UnservableEnvError(f"env {self.name}: state() at step {self.t} (copy {e}) gave {state.size} values "
                                     f"({'not all finite' if state.size == self.info.state_dim else f'after reset: {self.info.state_dim}'})")
        return state

    def close(self) -> None:
        for env in getattr(self, "_envs", []):
            try:
                env.close()
            except Exception:  # noqa: BLE001 - closing is best effort; the first error is the one to report
                pass


def make_pettingzoo_team_env(options, n_envs: int, *, horizon: Optional[int], sticky_prob: float) -> PettingZooTeamEnv:
    """The registry's factory (``res_core.app.envs.registry.make_team_env``)."""
    env = PettingZooTeamEnv(options.env, n_envs, env_kwargs=json.loads(options.env_kwargs), team_reward=options.team_reward,
                            episode_limit=options.episode_limit, sticky_prob=sticky_prob)
    if horizon is not None and horizon != env.info.episode_limit:
        env.close()
        raise ValueError(f"horizon: PettingZoo episodes cannot run past their {env.info.episode_limit} steps, got {horizon}")
    return env
