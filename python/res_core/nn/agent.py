"""The paper's DRQN agent network, shared by all agents of a team (PyMARL's ``RNNAgent``).

fc(input -> 64) + ReLU, GRU (64), fc(64 -> K). The input of agent a at step t is its observation,
the one-hot of its previous action (zeros at t = 0) and its own one-hot id, so one set of parameters
serves every agent.

The GRU's parameters live in an ``nn.GRU`` (its state_dict keys, its initialisation). On CPU
the whole-episode pass is one `res_core.drqn_sequence` call each way (the network and its
backward in Rust, instead of torch's layers around the recurrence: the cost that dominated the
learner update); on other devices it runs through the torch layers and ``nn.GRU`` (cuDNN).
Acting on CPU (``step`` without gradient) is one `res_core.drqn_step` call for all agents of all
environments: the same function, to float rounding (~1e-6), at a fraction of the operator overhead.
A rollout acts through a ``DrqnActor`` (``RNNAgent.actor``): the same call on numpy arrays, with
the parameters and the input buffer set up once per rollout instead of once per step.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .. import ops


def write_inputs(out: np.ndarray, obs: np.ndarray, last_actions: np.ndarray, n_actions: int, caller: str) -> np.ndarray:
    """Writes the first two blocks of the DRQN input layout into ``out`` (..., n, d + K + n):
    [observation | one-hot of the last action | (agent id: the caller's)], after checking that
    last_actions (..., n) is in [-1, K) (-1 = none yet: a zero one-hot). Returns ``out``."""
    d, K = obs.shape[-1], n_actions
    if last_actions.size and not (-1 <= last_actions.min() and last_actions.max() < K):
        raise ValueError(f"{caller}: last_actions must be in [-1, {K}) (-1 = none), "
                         f"got [{last_actions.min()}, {last_actions.max()}]")
    out[..., :d] = obs
    out[..., d:d + K] = last_actions[..., None] == np.arange(K)  # all False where last = -1
    return out


class RNNAgent(nn.Module):
    def __init__(self, obs_dim: int, n_agents: int, n_actions: int, rnn_hidden_dim: int = 64):
        super().__init__()
        self.obs_dim = obs_dim
        self.n_agents = n_agents
        self.n_actions = n_actions
        self.rnn_hidden_dim = rnn_hidden_dim
        self.input_dim = obs_dim + n_actions + n_agents
        self.fc1 = nn.Linear(self.input_dim, rnn_hidden_dim)
        # Time-major (the parameters and state_dict keys are those of batch_first=True).
        self.rnn = nn.GRU(rnn_hidden_dim, rnn_hidden_dim)
        self.fc2 = nn.Linear(rnn_hidden_dim, n_actions)

    def build_inputs(self, obs: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """The DRQN input of every agent: [observation | one-hot of its last action | one-hot of its id].

        obs (..., n, obs_dim) float, last_actions (..., n) int (-1 = none yet: a zero one-hot)
        -> (..., n, obs_dim + K + n), obs' dtype and device.
        """
        d, K, n = self.obs_dim, self.n_actions, self.n_agents
        # Built in numpy: at rollout size (8 envs x 3 agents, once per step) the four numpy
        # operations take ~46 us against ~110 us for torch's one_hot/expand/cat (bench/acting_step.py).
        obs_np = obs.detach().cpu().numpy()  # (..., n, d)
        last = last_actions.detach().cpu().numpy()  # (..., n)
        if obs_np.shape[-2:] != (n, d) or last.shape != obs_np.shape[:-1]:
            raise ValueError(f"build_inputs: expected obs (..., {n}, {d}) and last_actions (..., {n}) with the same "
                             f"leading shape, got {tuple(obs.shape)} and {tuple(last_actions.shape)}")
        out = np.empty(obs_np.shape[:-1] + (d + K + n,), obs_np.dtype)  # (..., n, d + K + n)
        out[..., d + K:] = np.eye(n, dtype=obs_np.dtype)  # (n, n), broadcast over the leading axes
        write_inputs(out, obs_np, last, K, "build_inputs")
        return torch.from_numpy(out).to(obs.device)

    def init_hidden(self, batch_size: int) -> torch.Tensor:
        """Zero hidden state for ``batch_size`` teams: (batch_size, n, H)."""
        return torch.zeros(batch_size, self.n_agents, self.rnn_hidden_dim)

    def forward(self, inputs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Run a sequence.

        inputs (B, T, n, input_dim), hidden (B, n, H) -> agent_qs (B, T, n, K), next hidden (B, n, H).
        """
        B, T, n, _ = inputs.shape
        H = self.rnn_hidden_dim
        h0 = hidden.reshape(B * n, H)  # (B*n, H), row b*n + a = agent a of team b
        if inputs.device.type == "cpu":
            # batch-major rows, each agent's sequence contiguous (the kernel's layout)
            x = inputs.transpose(1, 2).reshape(B * n, T, self.input_dim)  # (B*n, T, input_dim)
            rnn = self.rnn
            qs, h = ops.drqn_sequence(x, h0, self.fc1.weight, self.fc1.bias, rnn.weight_ih_l0, rnn.bias_ih_l0,
                                      rnn.weight_hh_l0, rnn.bias_hh_l0, self.fc2.weight, self.fc2.bias)  # (B*n, T, K)
            qs = qs.reshape(B, n, T, self.n_actions).transpose(1, 2)  # (B, T, n, K) (a view)
            return qs, h.reshape(B, n, H)  # (B, T, n, K), (B, n, H)
        x = F.relu(self.fc1(inputs))  # (B, T, n, H)
        # Time-major and contiguous for nn.GRU: its input projection is then one mm (on
        # batch_first's transposed view aten expands W_ih to a (T, H, 3H) bmm, ~4x slower).
        x = x.transpose(0, 1).reshape(T, B * n, H)  # (T, B*n, H)
        out, h = self.rnn(x, h0.unsqueeze(0))  # out (T, B*n, H), h (1, B*n, H)
        qs = self.fc2(out)  # (T, B*n, K)
        qs = qs.reshape(T, B, n, self.n_actions).transpose(0, 1)  # (B, T, n, K) (a view)
        return qs, h.reshape(B, n, H)  # (B, T, n, K), (B, n, H)

    def actor(self, n_teams: int, backend: str = "auto") -> "DrqnActor":
        """A `DrqnActor` for ``n_teams`` teams: acting on numpy arrays, set up once per rollout."""
        return DrqnActor(self, n_teams, backend)

    def step(self, inputs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: inputs (B, n, input_dim), hidden (B, n, H) -> agent_qs (B, n, K), hidden (B, n, H).

        Acting (CPU, no gradient) is one `res_core.drqn_step` call; otherwise a sequence of one.
        """
        B, n, _ = inputs.shape
        if inputs.device.type == "cpu" and not torch.is_grad_enabled():
            rnn = self.rnn
            qs, h = ops.drqn_step(inputs.reshape(B * n, self.input_dim), hidden.reshape(B * n, self.rnn_hidden_dim),
                                  self.fc1.weight, self.fc1.bias, rnn.weight_ih_l0, rnn.bias_ih_l0,
                                  rnn.weight_hh_l0, rnn.bias_hh_l0, self.fc2.weight, self.fc2.bias)  # (B*n, K), (B*n, H)
            return qs.reshape(B, n, self.n_actions), h.reshape(B, n, self.rnn_hidden_dim)
        qs, h = self.forward(inputs.unsqueeze(1), hidden)  # (B, 1, n, K)
        return qs.squeeze(1), h  # (B, n, K), (B, n, H)


class DrqnActor:
    """An `RNNAgent`'s acting step for N teams on numpy arrays, set up once per rollout.

    ``step`` computes what ``agent.step(agent.build_inputs(obs, last_actions), hidden)`` computes,
    bit for bit on CPU (the same `res_core.drqn_step` call on the same numbers), without its
    per-step costs: the ten tensor-to-array conversions, the input tensor's allocation and the
    torch wrappers (at N = 8, 285 against 92 µs per step: bench/acting_step.py). The
    parameters are numpy views of the agent's own (no copies: they see in-place updates); make a
    new actor after replacing parameter tensors (``load_state_dict`` copies in place, so it does
    not). On other devices, or with ``backend="torch"``, ``step`` runs `res_core.drqn_step`'s torch
    path on the agent's device and returns numpy arrays all the same.

    Args:
        agent: the network.
        n_teams: N, the leading size of every ``step`` argument.
        backend: "auto" (the native kernel on CPU), "rust" or "torch", as for `res_core.drqn_step`.
    """

    def __init__(self, agent: RNNAgent, n_teams: int, backend: str = "auto"):
        if isinstance(n_teams, bool) or not isinstance(n_teams, int) or n_teams < 0:
            raise ValueError(f"n_teams: expected an int >= 0, got {n_teams!r}")
        self.agent, self.n_teams = agent, n_teams
        rnn = agent.rnn
        self._params = (agent.fc1.weight, agent.fc1.bias, rnn.weight_ih_l0, rnn.bias_ih_l0,
                        rnn.weight_hh_l0, rnn.bias_hh_l0, agent.fc2.weight, agent.fc2.bias)
        self.dtype = agent.fc1.weight.dtype
        self.native = backend != "torch" and all(p.device.type == "cpu" for p in self._params)
        self.backend = backend
        if self.native:
            self._params = tuple(p.detach().numpy() for p in self._params)  # views, C-contiguous
        d, K, n = agent.obs_dim, agent.n_actions, agent.n_agents
        np_dtype = torch.empty((), dtype=self.dtype).numpy().dtype
        self._inputs = np.zeros((n_teams, n, d + K + n), np_dtype)  # (N, n, I), rewritten by every step
        self._inputs[..., d + K:] = np.eye(n, dtype=np_dtype)  # the agent ids never change

    def initial_hidden(self) -> np.ndarray:
        """Zero hidden state: (N, n, H), the parameters' dtype."""
        return np.zeros((self.n_teams, self.agent.n_agents, self.agent.rnn_hidden_dim), self._inputs.dtype)

    def step(self, obs: np.ndarray, last_actions: np.ndarray, hidden: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of every agent of every team.

        obs (N, n, obs_dim) float, last_actions (N, n) int in [-1, K) (-1 = none yet), hidden
        (N, n, H) -> utilities (N, n, K) and the next hidden state (N, n, H), the parameters' dtype.
        """
        agent, N = self.agent, self.n_teams
        d, K, n, H = agent.obs_dim, agent.n_actions, agent.n_agents, agent.rnn_hidden_dim
        obs, last, hidden = np.asarray(obs), np.asarray(last_actions), np.asarray(hidden)
        if obs.shape != (N, n, d) or last.shape != (N, n) or hidden.shape != (N, n, H):
            raise ValueError(f"DrqnActor.step: expected obs {(N, n, d)}, last_actions {(N, n)} and hidden {(N, n, H)}, "
                             f"got {obs.shape}, {last.shape} and {hidden.shape}")
        inputs = write_inputs(self._inputs, obs, last, K, "DrqnActor.step")  # (N, n, d + K + n), ids set once
        rows, hid = inputs.reshape(N * n, d + K + n), hidden.reshape(N * n, H)  # (N·n, I), (N·n, H)
        if self.native:
            q, h = ops.drqn_step(rows, np.ascontiguousarray(hid, self._inputs.dtype), *self._params,
                                 backend=self.backend)  # (N·n, K), (N·n, H)
        else:
            device = self._params[0].device
            q, h = ops.drqn_step(torch.from_numpy(rows).to(device), torch.from_numpy(np.ascontiguousarray(hid)).to(device),
                                 *self._params, backend=self.backend)
            q, h = q.cpu().numpy(), h.cpu().numpy()
        return q.reshape(N, n, K), h.reshape(N, n, H)
