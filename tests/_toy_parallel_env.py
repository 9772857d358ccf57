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
