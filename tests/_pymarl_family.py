"""Learner code shaped like PyMARL's, the RES authors' and pymarl2's, written here (transcribed
from their published structure, not copied), for checking res_core.compat inside it.

* `EpisodeBatch`: the dict-style batch PyMARL's learners index (`batch["state"]`, ...), built by
  `make_batch` the way PyMARL's episode runner fills it: episodes of different lengths, the
  final state written after the last transition, everything after it zero (avail_actions too).
* `RNNAgent` / `BasicMAC`: PyMARL's recurrent agent and its controller (obs + last action +
  agent id as inputs), one `forward(batch, t)` per step.
* `PyMARLQMixer` (hypernet_layers 1 or 2), `Pymarl2QMixer` (qmix.QMixer with `abs`) and
  `NMixer` (pymarl2's nmix.Mixer: hyper_w1/b1/w2/b2, `abs`, `qmix_pos_func`), registered with
  `res_core.compat.register_fused_mixer` (they are not the upstream code the fused path knows).
* `authors_res_target`: the RES authors' per-joint-action loop (the `if self.args.res:` branch
  of their QLearner): for each agent and each action a full mixer call of both mixers on the
  joint action "greedy for everyone, that action for that agent", then their max-shifted
  softmax weighting over the n·K entries. With `exclude=` it is Algorithm 1's variant: the
  entries with an unavailable action get no weight.
* `QLearner` (the authors' learner: 1-step targets, -9999999 masking, RES regularizer) and
  `NQLearner` (pymarl2's: full-T target_mac_out, TD(lambda)), each with `res_target="loop"` (the
  transcription), `"res_core"` (the one-line replacement) or `"qmix"` (no RES: the double-Q
  greedy target, the baseline of bench/drop_in.py, which imports this module).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from res_core.compat import register_fused_mixer, res_qmix_target, res_vdn_target
from res_core.reference import td_lambda_targets

UNAVAILABLE_Q = -9999999


@dataclass
class LearnerArgs:
    """The fields of PyMARL's args namespace these learners read."""

    n_agents: int
    n_actions: int
    state_dim: int
    obs_dim: int
    rnn_hidden_dim: int = 16
    mixer: str = "qmix"  # "qmix" or "vdn"
    mixing_embed_dim: int = 8
    hypernet_layers: int = 2
    hypernet_embed: int = 12
    abs: bool = True  # pymarl2 mixers only
    qmix_pos_func: str = "abs"  # nmix.Mixer only: "abs", "softplus" or "quadratic"
    qmix_pos_func_beta: float = 1.0
    mixer_family: str = "pymarl"  # "pymarl" (QMixer), "pymarl2_qmix" (qmix.QMixer) or "nmix"
    gamma: float = 0.99
    td_lambda: float = 0.6
    res_beta: float = 0.05
    res_lambda: float = 0.05
    lr: float = 5e-4
    grad_norm_clip: float = 10.0


# --------------------------------------------------------------------------------------------
# Episode batch


class EpisodeBatch:
    """What PyMARL's learners use of components.episode_buffer.EpisodeBatch."""

    def __init__(self, data: dict, batch_size: int, max_seq_length: int):
        self.data, self.batch_size, self.max_seq_length = data, batch_size, max_seq_length

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.data[key]


def make_batch(args: LearnerArgs, batch_size: int, max_seq_length: int, *, seed: int, dtype=torch.float64,
               p_avail: float = 0.6, dead_agents: bool = True, full_episodes: int = 1) -> EpisodeBatch:
    """A batch as PyMARL's runner fills it. Episode b has L_b transitions (the first
    `full_episodes` run to the time limit, L_b = T-1, not terminated; the others terminate
    earlier); steps 0..L_b are filled (the runner writes the final state at step L_b) and the
    rest is zero, avail_actions included. Every filled step gives each agent an available
    action; with `dead_agents`, some agents only have action 0 (SMAC's no-op of a dead unit)."""
    rng = np.random.default_rng(seed)
    b, t, n, k = batch_size, max_seq_length, args.n_agents, args.n_actions
    state = np.zeros((b, t, args.state_dim))
    obs = np.zeros((b, t, n, args.obs_dim))
    avail = np.zeros((b, t, n, k), dtype=np.int32)  # PyMARL stores avail_actions as int
    actions = np.zeros((b, t, n, 1), dtype=np.int64)
    reward = np.zeros((b, t, 1))
    terminated = np.zeros((b, t, 1))
    filled = np.zeros((b, t, 1))
    future_return = np.zeros((b, t, 1))
    for e in range(b):
        length = t - 1 if e < full_episodes else int(rng.integers(1, t - 1))
        filled[e, : length + 1] = 1
        state[e, : length + 1] = rng.standard_normal((length + 1, args.state_dim))
        obs[e, : length + 1] = rng.standard_normal((length + 1, n, args.obs_dim))
        av = rng.random((length + 1, n, k)) < p_avail
        if dead_agents:
            dead = rng.random((length + 1, n)) < 0.15
            av[dead] = False
            av[dead, 0] = True
        empty = ~av.any(-1)
        av[empty, rng.integers(k)] = True
        avail[e, : length + 1] = av
        for step in range(length):
            for a in range(n):
                actions[e, step, a, 0] = rng.choice(np.flatnonzero(av[step, a]))
        reward[e, :length, 0] = rng.standard_normal(length)
        if length < t - 1:
            terminated[e, length - 1] = 1
        running = 0.0
        for step in range(length - 1, -1, -1):
            running = reward[e, step, 0] + args.gamma * running
            future_return[e, step, 0] = running

    def f(x):
        return torch.tensor(x, dtype=dtype)

    actions_t = torch.tensor(actions)
    data = {
        "state": f(state), "obs": f(obs), "avail_actions": torch.tensor(avail), "actions": actions_t,
        "actions_onehot": F.one_hot(actions_t.squeeze(-1), k).to(dtype) * f(filled).unsqueeze(-1),
        "reward": f(reward), "terminated": f(terminated).to(torch.uint8), "filled": f(filled).to(torch.long),
        "future_discounted_return": f(future_return),
    }
    return EpisodeBatch(data, b, t)


# --------------------------------------------------------------------------------------------
# Agents


class RNNAgent(nn.Module):
    """PyMARL's modules/agents/rnn_agent.py: fc -> relu -> GRUCell -> fc."""

    def __init__(self, input_shape: int, args: LearnerArgs):
        super().__init__()
        self.hidden_dim = args.rnn_hidden_dim
        self.fc1 = nn.Linear(input_shape, args.rnn_hidden_dim)
        self.rnn = nn.GRUCell(args.rnn_hidden_dim, args.rnn_hidden_dim)
        self.fc2 = nn.Linear(args.rnn_hidden_dim, args.n_actions)

    def init_hidden(self) -> torch.Tensor:
        return self.fc1.weight.new_zeros(1, self.hidden_dim)

    def forward(self, inputs, hidden_state):
        x = F.relu(self.fc1(inputs))
        h = self.rnn(x, hidden_state.reshape(-1, self.hidden_dim))
        return self.fc2(h), h


class BasicMAC:
    """PyMARL's controllers/basic_controller.py, the parts a learner calls."""

    def __init__(self, args: LearnerArgs):
        self.args = args
        self.n_agents = args.n_agents
        self.agent = RNNAgent(args.obs_dim + args.n_actions + args.n_agents, args)
        self.hidden_states: Optional[torch.Tensor] = None

    def _build_inputs(self, batch: EpisodeBatch, t: int) -> torch.Tensor:
        bs = batch.batch_size
        obs = batch["obs"][:, t]  # (B, n, obs_dim)
        last = torch.zeros_like(batch["actions_onehot"][:, 0]) if t == 0 else batch["actions_onehot"][:, t - 1]  # (B, n, K)
        ids = torch.eye(self.n_agents, dtype=obs.dtype).unsqueeze(0).expand(bs, -1, -1)  # (B, n, n)
        return torch.cat([obs, last, ids], dim=-1).reshape(bs * self.n_agents, -1)  # (B·n, input)

    def forward(self, batch: EpisodeBatch, t: int) -> torch.Tensor:
        agent_outs, self.hidden_states = self.agent(self._build_inputs(batch, t), self.hidden_states)
        return agent_outs.view(batch.batch_size, self.n_agents, -1)  # (B, n, K)

    def init_hidden(self, batch_size: int) -> None:
        self.hidden_states = self.agent.init_hidden().unsqueeze(0).expand(batch_size, self.n_agents, -1)

    def parameters(self):
        return self.agent.parameters()

    def load_state(self, other: "BasicMAC") -> None:
        self.agent.load_state_dict(other.agent.state_dict())


# --------------------------------------------------------------------------------------------
# Mixers


class PyMARLQMixer(nn.Module):
    """PyMARL's modules/mixers/qmix.py (always |.| of the hypernetwork weights)."""

    def __init__(self, n_agents: int, state_dim: int, embed_dim: int, hypernet_layers: int, hypernet_embed: int = 16):
        super().__init__()
        self.n_agents, self.state_dim, self.embed_dim = n_agents, state_dim, embed_dim
        if hypernet_layers == 1:
            self.hyper_w_1 = nn.Linear(state_dim, embed_dim * n_agents)
            self.hyper_w_final = nn.Linear(state_dim, embed_dim)
        elif hypernet_layers == 2:
            self.hyper_w_1 = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, embed_dim * n_agents))
            self.hyper_w_final = nn.Sequential(nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, embed_dim))
        else:
            raise ValueError(f"hypernet_layers: 1 or 2, got {hypernet_layers}")
        self.hyper_b_1 = nn.Linear(state_dim, embed_dim)
        self.V = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def _positive(self, w: torch.Tensor) -> torch.Tensor:
        return torch.abs(w)

    def forward(self, agent_qs, states):
        bs = agent_qs.size(0)
        states = states.reshape(-1, self.state_dim)  # (B·T, S)
        agent_qs = agent_qs.reshape(-1, 1, self.n_agents)  # (B·T, 1, n)
        w1 = self._positive(self.hyper_w_1(states)).view(-1, self.n_agents, self.embed_dim)
        b1 = self.hyper_b_1(states).view(-1, 1, self.embed_dim)
        hidden = F.elu(torch.bmm(agent_qs, w1) + b1)  # (B·T, 1, E)
        w_final = self._positive(self.hyper_w_final(states)).view(-1, self.embed_dim, 1)
        v = self.V(states).view(-1, 1, 1)
        return (torch.bmm(hidden, w_final) + v).view(bs, -1, 1)  # (B, T, 1)


class Pymarl2QMixer(PyMARLQMixer):
    """pymarl2's modules/mixers/qmix.py: PyMARL's QMixer with an `abs` switch from the args."""

    def __init__(self, args: LearnerArgs):
        super().__init__(args.n_agents, args.state_dim, args.mixing_embed_dim, args.hypernet_layers, args.hypernet_embed)
        self.abs = args.abs

    def _positive(self, w):
        return w.abs() if self.abs else w


class NMixer(nn.Module):
    """pymarl2's modules/mixers/nmix.py (Mixer): hyper_w1/b1/w2/b2, `abs`, `qmix_pos_func`."""

    def __init__(self, args: LearnerArgs, abs: bool = True):
        super().__init__()
        self.args = args
        self.abs = abs
        self.n_agents, self.embed_dim, self.state_dim = args.n_agents, args.mixing_embed_dim, args.state_dim
        self.qmix_pos_func = args.qmix_pos_func
        self.hyper_w1 = nn.Sequential(nn.Linear(args.state_dim, args.hypernet_embed), nn.ReLU(inplace=True),
                                      nn.Linear(args.hypernet_embed, args.n_agents * args.mixing_embed_dim))
        self.hyper_b1 = nn.Sequential(nn.Linear(args.state_dim, args.mixing_embed_dim))
        self.hyper_w2 = nn.Sequential(nn.Linear(args.state_dim, args.hypernet_embed), nn.ReLU(inplace=True),
                                      nn.Linear(args.hypernet_embed, args.mixing_embed_dim))
        self.hyper_b2 = nn.Sequential(nn.Linear(args.state_dim, args.mixing_embed_dim), nn.ReLU(inplace=True),
                                      nn.Linear(args.mixing_embed_dim, 1))

    def forward(self, qvals, states):
        b, t, _ = qvals.size()
        qvals = qvals.reshape(b * t, 1, self.n_agents)  # (B·T, 1, n)
        states = states.reshape(-1, self.state_dim)
        w1 = self.hyper_w1(states).view(-1, self.n_agents, self.embed_dim)  # (B·T, n, E)
        b1 = self.hyper_b1(states).view(-1, 1, self.embed_dim)
        w2 = self.hyper_w2(states).view(-1, self.embed_dim, 1)  # (B·T, E, 1)
        b2 = self.hyper_b2(states).view(-1, 1, 1)
        if self.abs:
            w1, w2 = self.pos_func(w1), self.pos_func(w2)
        hidden = F.elu(torch.matmul(qvals, w1) + b1)
        return (torch.matmul(hidden, w2) + b2).view(b, t, -1)  # (B, T, 1)

    def pos_func(self, x):
        if self.qmix_pos_func == "softplus":
            return nn.Softplus(beta=self.args.qmix_pos_func_beta)(x)
        if self.qmix_pos_func == "quadratic":
            return 0.5 * x**2
        return torch.abs(x)


class VDNMixer(nn.Module):
    """PyMARL's modules/mixers/vdn.py."""

    def forward(self, agent_qs, states):
        return torch.sum(agent_qs, dim=2, keepdim=True)


# These transcriptions are not the upstream code (whose forwards res_core.compat recognizes by
# their code), so they are declared to the fused path as a user would declare their own QMIX:
# PyMARLQMixer.forward (and Pymarl2QMixer, which inherits it) and NMixer.forward compute QMIX with
# the weights pymarl_qmix_weights reads, VDNMixer.forward the sum.
register_fused_mixer(PyMARLQMixer)
register_fused_mixer(NMixer)
register_fused_mixer(VDNMixer, kind="vdn")


def make_mixer(args: LearnerArgs) -> nn.Module:
    if args.mixer == "vdn":
        return VDNMixer()
    if args.mixer_family == "pymarl":
        return PyMARLQMixer(args.n_agents, args.state_dim, args.mixing_embed_dim, args.hypernet_layers, args.hypernet_embed)
    if args.mixer_family == "pymarl2_qmix":
        return Pymarl2QMixer(args)
    if args.mixer_family == "nmix":
        return NMixer(args, abs=args.abs)
    raise ValueError(f"mixer_family: {args.mixer_family!r}")


# --------------------------------------------------------------------------------------------
# The authors' loop


def authors_res_target(mac_out_detach, target_mac_out, cur_max_actions, mixer, target_mixer, next_states, beta,
                       exclude: Optional[torch.Tensor] = None):
    """The RES authors' target loop.

    Args:
        mac_out_detach: (B, T-1, n, K) current utilities at s_(t+1), -9999999 at unavailable actions.
        target_mac_out: (B, T-1, n, K) target utilities at s_(t+1) (-9999999 at unavailable).
        cur_max_actions: (B, T-1, n, 1) greedy actions at s_(t+1).
        next_states: (B, T-1, state_dim).
        exclude: None (the authors' code: every entry counts) or bool (B, T-1, n, K) available
            actions (Algorithm 1: entries with an unavailable action get weight 0).
    Returns:
        (B, T-1, 1).
    """
    b, t1, n = cur_max_actions.shape[:3]
    k = mac_out_detach.shape[-1]
    per_agent_logits, per_agent_values = [], []
    for agent in range(n):
        logits, values = [], []
        for action in range(k):
            joint = cur_max_actions.clone()  # (B, T-1, n, 1)
            joint[:, :, agent] = action
            q = torch.gather(mac_out_detach, dim=3, index=joint).squeeze(3)  # (B, T-1, n)
            tq = torch.gather(target_mac_out, dim=3, index=joint).squeeze(3)
            logits.append(mixer(q, next_states).reshape(b * t1, 1))  # (B·(T-1), 1)
            values.append(target_mixer(tq, next_states).reshape(b * t1, 1))
        per_agent_logits.append(torch.cat(logits, 1))  # (B·(T-1), K)
        per_agent_values.append(torch.cat(values, 1))
    logits = torch.stack(per_agent_logits).permute(1, 0, 2).reshape(b * t1, n * k)  # (B·(T-1), n·K), entry a·K + k
    values = torch.stack(per_agent_values).permute(1, 0, 2).reshape(b * t1, n * k)
    if exclude is not None:
        logits = logits.masked_fill(~exclude.reshape(b * t1, n * k), float("-inf"))
    # their softmax_weighting: exp(beta·(Q - max Q)) / sum
    shifted = torch.exp(beta * (logits - logits.max(-1, keepdim=True)[0]))
    weights = shifted / shifted.sum(-1, keepdim=True)
    if exclude is not None:
        weights = weights.masked_fill(~exclude.reshape(b * t1, n * k), 0.0)
    return (weights * values).sum(1, keepdim=True).reshape(b, t1, 1)


# --------------------------------------------------------------------------------------------
# Learners


class _LearnerBase:
    def __init__(self, args: LearnerArgs, res_target: str, unavailable: str, backend: str, dtype, *, seed: int,
                 pass_mask: bool = True):
        torch.manual_seed(seed)
        self.args, self.res_target, self.unavailable, self.backend = args, res_target, unavailable, backend
        self.pass_mask = pass_mask
        self.mac = BasicMAC(args)
        self.mac.agent.to(dtype)
        self.mixer = make_mixer(args).to(dtype)
        self.target_mixer = copy.deepcopy(self.mixer)
        self.target_mac = copy.deepcopy(self.mac)
        # different target weights, so that the double estimator shows
        with torch.no_grad():
            for p in list(self.target_mac.parameters()) + list(self.target_mixer.parameters()):
                p.add_(0.1 * torch.randn_like(p))
        self.params = list(self.mac.parameters()) + list(self.mixer.parameters())
        self.optimiser = torch.optim.RMSprop(self.params, lr=args.lr, alpha=0.99, eps=1e-5)
        self.last_target_max_qvals: Optional[torch.Tensor] = None
        self.last_target_info = None  # res_core.compat.TargetInfo of the last res_qmix_target call

    def _unroll(self, mac: BasicMAC, batch: EpisodeBatch, steps: range) -> list:
        mac.init_hidden(batch.batch_size)
        return [mac.forward(batch, t=t) for t in steps]

    def _optimise(self, loss):
        self.optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, self.args.grad_norm_clip)
        self.optimiser.step()


def pymarl_slices(batch: EpisodeBatch):
    """The first lines of every PyMARL-family ``train``: rewards, actions, terminated (B, T-1, 1|n),
    PyMARL's mask (filled, zeroed after a terminal step) and the full-T avail_actions (B, T, n, K)."""
    rewards = batch["reward"][:, :-1]
    actions = batch["actions"][:, :-1]
    terminated = batch["terminated"][:, :-1].to(rewards.dtype)
    mask = batch["filled"][:, :-1].to(rewards.dtype)
    mask[:, 1:] = mask[:, 1:] * (1 - terminated[:, :-1])
    return rewards, actions, terminated, mask, batch["avail_actions"]


class QLearner(_LearnerBase):
    """The RES authors' learners/q_learner.py (`double_q` and `res` on), with the RES target by
    their loop (`res_target="loop"`) or by res_core.compat in one line (`"res_core"`)."""

    def train(self, batch: EpisodeBatch) -> float:
        args = self.args
        rewards, actions, terminated, mask, avail_actions = pymarl_slices(batch)

        mac_out = torch.stack(self._unroll(self.mac, batch, range(batch.max_seq_length)), dim=1)  # (B, T, n, K)
        chosen_action_qvals = torch.gather(mac_out[:, :-1], dim=3, index=actions).squeeze(3)  # (B, T-1, n)
        target_mac_out = torch.stack(self._unroll(self.target_mac, batch, range(batch.max_seq_length))[1:], dim=1)  # (B, T-1, n, K)
        target_mac_out[avail_actions[:, 1:] == 0] = UNAVAILABLE_Q
        mac_out_detach = mac_out.clone().detach()
        mac_out_detach[avail_actions == 0] = UNAVAILABLE_Q
        cur_max_actions = mac_out_detach[:, 1:].max(dim=3, keepdim=True)[1]  # (B, T-1, n, 1)

        chosen_action_qvals = self.mixer(chosen_action_qvals, batch["state"][:, :-1])  # (B, T-1, 1)
        if self.res_target == "qmix":  # plain double-Q QMIX, no RES (the benchmark's baseline)
            target_max_qvals = torch.gather(target_mac_out, 3, cur_max_actions).squeeze(3)  # (B, T-1, n)
            target_max_qvals = self.target_mixer(target_max_qvals, batch["state"][:, 1:])
        elif self.res_target == "loop":
            exclude = (avail_actions[:, 1:] != 0) if self.unavailable == "exclude" else None
            with torch.no_grad():
                target_max_qvals = authors_res_target(mac_out_detach[:, 1:], target_mac_out, cur_max_actions, self.mixer,
                                                      self.target_mixer, batch["state"][:, 1:], args.res_beta, exclude)
            if exclude is not None:  # Algorithm 1 has no value at padding: the replacement's 0
                target_max_qvals = target_max_qvals.masked_fill(mask == 0, 0.0)
        elif args.mixer == "vdn":
            target_max_qvals = res_vdn_target(mac_out, target_mac_out, avail_actions, args.res_beta,
                                              mask=mask if self.pass_mask else None, unavailable=self.unavailable,
                                              backend=self.backend)
        else:
            target_max_qvals, self.last_target_info = res_qmix_target(
                mac_out, target_mac_out, self.mixer, self.target_mixer, batch["state"], avail_actions, args.res_beta,
                mask=mask if self.pass_mask else None, unavailable=self.unavailable, backend=self.backend, return_info=True)
        self.last_target_max_qvals = target_max_qvals

        targets = rewards + args.gamma * (1 - terminated) * target_max_qvals
        td_error = chosen_action_qvals - targets.detach()
        mask = mask.expand_as(td_error)
        loss = ((td_error * mask) ** 2).sum() / mask.sum()
        q_return_diff = chosen_action_qvals - batch["future_discounted_return"][:, :-1]
        loss = loss + args.res_lambda * ((q_return_diff * mask) ** 2).sum() / mask.sum()
        self._optimise(loss)
        return float(loss.detach())


class NQLearner(_LearnerBase):
    """pymarl2's learners/nq_learner.py (double Q, TD(lambda) targets from the full-T target
    network output), with the RES target in place of the greedy one."""

    def train(self, batch: EpisodeBatch) -> float:
        args = self.args
        rewards, actions, terminated, mask, avail_actions = pymarl_slices(batch)

        mac_out = torch.stack(self._unroll(self.mac, batch, range(batch.max_seq_length)), dim=1)  # (B, T, n, K)
        chosen_action_qvals = torch.gather(mac_out[:, :-1], dim=3, index=actions).squeeze(3)  # (B, T-1, n)
        with torch.no_grad():
            target_mac_out = torch.stack(self._unroll(self.target_mac, batch, range(batch.max_seq_length)), dim=1)  # (B, T, n, K)
            mac_out_detach = mac_out.clone().detach()
            mac_out_detach[avail_actions == 0] = UNAVAILABLE_Q
            cur_max_actions = mac_out_detach.max(dim=3, keepdim=True)[1]  # (B, T, n, 1)
            if self.res_target == "qmix":  # plain double-Q QMIX, no RES (the benchmark's baseline)
                next_values = self.target_mixer(torch.gather(target_mac_out[:, 1:], 3, cur_max_actions[:, 1:]).squeeze(3),
                                                batch["state"][:, 1:])
            elif self.res_target == "loop":
                exclude = (avail_actions[:, 1:] != 0) if self.unavailable == "exclude" else None
                # the authors' loop on pymarl2's tensors: it writes -9999999 into the target utilities
                next_target = target_mac_out[:, 1:].masked_fill(avail_actions[:, 1:] == 0, UNAVAILABLE_Q)
                next_values = authors_res_target(mac_out_detach[:, 1:], next_target, cur_max_actions[:, 1:], self.mixer,
                                                 self.target_mixer, batch["state"][:, 1:], args.res_beta, exclude)
                if exclude is not None:
                    next_values = next_values.masked_fill(mask == 0, 0.0)
            if self.res_target == "res_core":  # in place of target_mixer(target_max_qvals, batch["state"]), (B, T, 1)
                target_max_qvals, self.last_target_info = res_qmix_target(
                    mac_out, target_mac_out, self.mixer, self.target_mixer, batch["state"], avail_actions, args.res_beta,
                    layout="pymarl2_full", mask=mask if self.pass_mask else None, unavailable=self.unavailable,
                    backend=self.backend, return_info=True)
                next_values = target_max_qvals[:, 1:]  # (B, T-1, 1)
            else:
                # build_td_lambda_targets reads target_qs[:, 1:] only: step 0 is a placeholder
                target_max_qvals = torch.cat([next_values.new_zeros(batch.batch_size, 1, 1), next_values], dim=1)  # (B, T, 1)
            self.last_target_max_qvals = next_values
            targets = td_lambda_targets(rewards, terminated, mask, target_max_qvals, args.gamma, args.td_lambda)

        chosen_action_qvals = self.mixer(chosen_action_qvals, batch["state"][:, :-1])
        td_error2 = 0.5 * (chosen_action_qvals - targets.detach()).pow(2)
        mask = mask.expand_as(td_error2)
        loss = (td_error2 * mask).sum() / mask.sum()
        self._optimise(loss)
        return float(loss.detach())
