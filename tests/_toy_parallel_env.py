"""Small PettingZoo ParallelEnvs for the generic adapter's tests (importable as ``_toy_parallel_env``).

``parallel_env``: three agents on a line of cells; each step every agent moves (action 1), stays
(0) or jumps (2, only allowed on even cells: the ``action_mask`` of its Dict observation). Reward:
each agent's new cell / 10. ``agent_2`` terminates (leaves) after its 3rd step, ``agent_1`` after its
5th when ``terminate_all`` and ``agent_0`` then too (a terminal episode); the env truncates every
agent after ``max_cycles`` steps. It records every action dict it received in ``sent``.

The other factories are what the adapter must refuse or handle: ``info_mask_env`` (masks in the
info dict, Box observations, no ``state()``), ``continuous_env`` (Box actions), ``multidiscrete_env``,
``mixed_k_env`` (one agent with another K), ``no_box_env`` (a Dict observation without a Box).
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

AGENTS = ("agent_0", "agent_1", "agent_2")


class ToyLine(ParallelEnv):
    metadata = {"name": "toy_line_v0"}

    def __init__(self, max_cycles: int = 8, terminate_all: bool = False, dict_obs: bool = True, with_state: bool = True,
                 action_space=None, obs_space=None, k: int = 3):
        self.possible_agents = list(AGENTS)
        self.max_cycles, self.terminate_all, self.dict_obs, self.with_state = max_cycles, terminate_all, dict_obs, with_state
        self._k = k
        self._action_space = action_space
        box = spaces.Box(-100.0, 100.0, (2,), np.float32)
        self._obs_space = obs_space or (spaces.Dict({"observation": box, "action_mask": spaces.MultiBinary(k)})
                                        if dict_obs else box)
        self.sent: list[dict] = []
        if not with_state:
            self.state = None  # this env has no global state

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._action_space or spaces.Discrete(self._k)

    def _mask(self, a: str) -> np.ndarray:
        m = np.ones(self._k, np.int8)
        m[2:] = self.cells[a] % 2 == 0  # jumps only from even cells
        return m

    def _obs(self, a: str):
        o = np.array([self.cells[a], self.t], np.float32)
        return {"observation": o, "action_mask": self._mask(a)} if self.dict_obs else o

    def _infos(self):
        return {a: {} if self.dict_obs else {"action_mask": self._mask(a)} for a in self.agents}

    def reset(self, seed=None, options=None):
        rng = np.random.default_rng(seed)
        self.agents = list(AGENTS)
        self.cells = {a: int(rng.integers(0, 5)) for a in AGENTS}
        self.steps = {a: 0 for a in AGENTS}
        self.t = 0
        return {a: self._obs(a) for a in self.agents}, self._infos()

    def step(self, actions):
        self.sent.append(dict(actions))
        assert set(actions) == set(self.agents), (actions, self.agents)
        self.t += 1
        for a, act in actions.items():
            assert self._mask(a)[act], (a, act, self.cells[a])
            self.cells[a] += {0: 0, 1: 1, 2: 2}[int(act)]
            self.steps[a] += 1
        rewards = {a: self.cells[a] / 10.0 for a in self.agents}
        term = {a: (a == "agent_2" and self.steps[a] == 3) or (self.terminate_all and self.steps[a] == 5)
                for a in self.agents}
        trunc = {a: self.t >= self.max_cycles for a in self.agents}
        obs = {a: self._obs(a) for a in self.agents}
        infos = self._infos()
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rewards, term, trunc, infos

    def state(self):
        return np.array([self.cells[a] for a in AGENTS] + [self.t], np.float32)


def parallel_env(**kwargs):
    return ToyLine(**kwargs)


def info_mask_env(**kwargs):
    return ToyLine(dict_obs=False, with_state=False, **kwargs)


def continuous_env():
    return ToyLine(action_space=spaces.Box(-1.0, 1.0, (2,), np.float32))


def multidiscrete_env():
    return ToyLine(action_space=spaces.MultiDiscrete([3, 3]))


class _MixedK(ToyLine):
    def action_space(self, agent):
        return spaces.Discrete(5 if agent == "agent_1" else 3)


def mixed_k_env():
    return _MixedK()


def no_box_env():
    return ToyLine(obs_space=spaces.Dict({"action_mask": spaces.MultiBinary(3), "cell": spaces.Discrete(9)}))


# ----------------------------------------------------------------------------- episode ends and odd envs
class _SameStepEnd(ToyLine):
    """Every agent reports terminated and truncated on its max_cycles-th step (Gymnasium: terminal)."""

    def step(self, actions):
        obs, rewards, term, trunc, infos = super().step(actions)
        if self.t >= self.max_cycles:
            term = {a: True for a in term}
        return obs, rewards, term, trunc, infos


def same_step_end_env(**kwargs):
    return _SameStepEnd(**kwargs)


class _LateJoiner(ToyLine):
    """agent_2 joins after the first step: absent from reset's observations, present in the first
    step's, and expected to act (the env asserts it) from the second step on."""

    def reset(self, seed=None, options=None):
        obs, infos = super().reset(seed, options)
        self.agents = ["agent_0", "agent_1"]
        return {a: obs[a] for a in self.agents}, {a: infos[a] for a in self.agents}

    def step(self, actions):
        obs, rewards, term, trunc, infos = super().step(actions)
        if self.t == 1:
            self.agents.append("agent_2")
            obs["agent_2"], infos["agent_2"] = self._obs("agent_2"), {}
        return obs, rewards, term, trunc, infos


def late_joiner_env(**kwargs):
    return _LateJoiner(**kwargs)


class _AlternatingMask(ToyLine):
    """Action 0 always; action 1 only on even steps, action 2 only on odd ones (the env asserts
    that every action it receives was allowed by the mask it showed)."""

    def reset(self, seed=None, options=None):
        self._shown_t = 0  # the step whose mask the last observation showed
        return super().reset(seed, options)

    def _mask(self, a: str) -> np.ndarray:
        return np.array([1, self._shown_t % 2 == 0, self._shown_t % 2 == 1], np.int8)

    def step(self, actions):
        obs, rewards, term, trunc, infos = super().step(actions)  # checks the actions against the shown mask
        self._shown_t = self.t
        return {a: self._obs(a) for a in obs}, rewards, term, trunc, infos


def alternating_mask_env(**kwargs):
    return _AlternatingMask(**kwargs)


class _StateFails(ToyLine):
    def __init__(self, error: str = "RuntimeError", **kwargs):
        super().__init__(**kwargs)
        self._error = {"RuntimeError": RuntimeError, "ValueError": ValueError}[error]

    def state(self):
        raise self._error("no state in this build")


def state_fails_env(**kwargs):
    return _StateFails(**kwargs)


class _Values(ToyLine):
    """Observations of ``obs_size`` values for a (``declared``,) space, or a non-finite value / huge
    reward at step 2. Masks in the info dict."""

    def __init__(self, obs_size: int = 2, bad_obs: float = 0.0, bad_reward: float = 0.0, declared: int = 2, **kwargs):
        super().__init__(dict_obs=False, obs_space=spaces.Box(-100.0, 100.0, (declared,), np.float32), **kwargs)
        self.obs_size, self.bad_obs, self.bad_reward = obs_size, bad_obs, bad_reward

    def _obs(self, a):
        o = np.zeros(self.obs_size, np.float32)
        o[: min(2, self.obs_size)] = np.array([self.cells[a], self.t], np.float32)[: self.obs_size]
        if self.t == 2 and self.bad_obs and a == "agent_1":
            o[0] = self.bad_obs
        return o

    def step(self, actions):
        obs, rewards, term, trunc, infos = super().step(actions)
        if self.t == 2 and self.bad_reward:
            rewards["agent_0"] = self.bad_reward
        return obs, rewards, term, trunc, infos


def values_env(**kwargs):
    return _Values(**kwargs)


def empty_obs_env():
    return ToyLine(obs_space=spaces.Box(-1.0, 1.0, (0,), np.float32), dict_obs=False)


def returns_none():
    return None


def returns_str():
    return "toy_line_v0"


def aec_env():
    from pettingzoo.sisl import pursuit_v6
    return pursuit_v6.env(max_cycles=5)
