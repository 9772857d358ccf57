"""The learner: networks, targets through the res_core operators, and the RES loss.

One training step on a batch of B episodes of T transitions (batch-major, PyMARL masks):

    agent_qs, target_agent_qs   (B, T+1, n, K)   current / target DRQN over the whole episodes
    q_tot                       (B, T)           Q_tot(s_t, u_t), with gradient
    target                      (B, T)           operator at s_{t+1}, no gradient (res_core)
    y    = r + gamma (1 - terminated) target
    R_t  = res_core.discounted_returns(r, filled, gamma)
    loss = masked mean (q_tot - y)^2 + lambda masked mean reg(q_tot - R_t)^2
           reg = identity (RE) or max(., 0) (RE+)

The targets res_core computes are on the no-gradient side. Autograd crosses into Rust in one
place: the current DRQN's pass over the batch (`res_core.drqn_sequence`, via RNNAgent on CPU).
"""
from __future__ import annotations

import copy
import math
from typing import Any

import torch

import res_core
from res_core.app.buffer import EpisodeBatch
from res_core.app.config import TrainConfig
from res_core.app.flat_rmsprop import FlatRMSprop
from res_core.nn import QMixer, RNNAgent, VDNMixer


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite; the step was not applied."""


class Learner:
    def __init__(self, cfg: TrainConfig, n_agents: int, n_actions: int, obs_dim: int, state_dim: int):
        self.cfg = cfg
        self.n_agents, self.n_actions = n_agents, n_actions
        self.agent = RNNAgent(obs_dim, n_agents, n_actions, cfg.rnn_hidden_dim)
        if cfg.mixer == "qmix":
            self.mixer = QMixer(n_agents, state_dim, cfg.mixing_embed_dim, cfg.hypernet_embed)
        else:
            self.mixer = VDNMixer()
        self.target_agent = copy.deepcopy(self.agent)
        self.target_mixer = copy.deepcopy(self.mixer)
        for p in list(self.target_agent.parameters()) + list(self.target_mixer.parameters()):
            p.requires_grad_(False)
        self.params = list(self.agent.parameters()) + list(self.mixer.parameters())
        # PyMARL's clip + RMSprop, bit for bit, with the parameters in one flat buffer: one kernel per
        # stage instead of one per tensor (the targets were copied above, before the move)
        self.optimiser = FlatRMSprop(self.params, lr=cfg.lr, alpha=cfg.optim_alpha, eps=cfg.optim_eps)
        self.last_target_update_episode = 0
        self.n_updates = 0

    # ------------------------------------------------------------------ forward passes
    def agent_inputs(self, batch: EpisodeBatch) -> torch.Tensor:
        """The DRQN inputs at every step (observation, one-hot last action, one-hot agent id):
        (B, T+1, n, input_dim). The same for the current and the target network."""
        no_action = torch.full_like(batch.actions[:, :1], -1)  # (B, 1, n)
        last_actions = torch.cat([no_action, batch.actions], dim=1)  # (B, T+1, n)
        return self.agent.build_inputs(batch.obs, last_actions)  # (B, T+1, n, input_dim)

    def agent_qs(self, agent: RNNAgent, batch: EpisodeBatch, inputs: torch.Tensor | None = None) -> torch.Tensor:
        """Utilities of every action at every step: (B, T+1, n, K). ``inputs``: agent_inputs(batch), if built already."""
        if inputs is None:
            inputs = self.agent_inputs(batch)  # (B, T+1, n, input_dim)
        qs, _ = agent(inputs, agent.init_hidden(batch.batch_size))  # (B, T+1, n, K)
        return qs

    def mix(self, mixer, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """agent_qs (..., n), states (..., state_dim) -> Q_tot (...)."""
        return mixer(agent_qs, states)

    def chosen_q_tot(self, batch: EpisodeBatch, agent_qs: torch.Tensor | None = None,
                     mix_weights: res_core.QMixWeights | None = None) -> torch.Tensor:
        """Q_tot(s_t, u_t) of the taken joint actions: (B, T) (with gradient unless in no_grad).

        mix_weights: the current QMixer's weights at s_0 .. s_T (leading shape (B, T+1)), if
        computed already (``loss`` shares them with the target side); None computes them here.
        """
        if agent_qs is None:
            agent_qs = self.agent_qs(self.agent, batch)  # (B, T+1, n, K)
        chosen = torch.gather(agent_qs[:, :-1], dim=3, index=batch.actions.unsqueeze(3)).squeeze(3)  # (B, T, n)
        if mix_weights is not None:
            return QMixer.mix(chosen, res_core.QMixWeights(*(w[:, :-1] for w in mix_weights)))  # (B, T)
        return self.mix(self.mixer, chosen, batch.state[:, :-1])  # (B, T)

    # ------------------------------------------------------------------ target side (no grad)
    @torch.no_grad()
    def target_values(self, batch: EpisodeBatch, agent_qs: torch.Tensor, target_agent_qs: torch.Tensor,
                      mix_weights: res_core.QMixWeights | None = None) -> torch.Tensor:
        """The operator's value at s_{t+1} for every t: (B, T).

        mix_weights: the current QMixer's weights at s_0 .. s_T (leading shape (B, T+1)), if
        computed already; the double estimator selects with their s_1 .. s_T part.
        """
        cfg = self.cfg
        next_qs = agent_qs[:, 1:].detach()  # (B, T, n, K) current network at s'
        next_tqs = target_agent_qs[:, 1:]  # (B, T, n, K) target network at s'
        next_avail = batch.avail[:, 1:]  # (B, T, n, K)
        next_states = batch.state[:, 1:]  # (B, T, state_dim)
        # Single estimator: the target network also chooses (greedy action / softmax weights).
        select_qs = next_qs if cfg.double_q else next_tqs  # (B, T, n, K)

        if cfg.target == "max":
            greedy = res_core.greedy_actions(select_qs, next_avail, backend=cfg.backend)  # (B, T, n) int64
            target_chosen = torch.gather(next_tqs, dim=3, index=greedy.unsqueeze(3)).squeeze(3)  # (B, T, n)
            return self.mix(self.target_mixer, target_chosen, next_states)  # (B, T)

        if cfg.target == "agentwise":
            # Appendix B.3: f_s(sm_beta(Q_1(s', .)), ..., sm_beta(Q_n(s', .))) with the target mixer.
            per_agent = res_core.softmax_value(select_qs, next_tqs, cfg.res_beta, mask=next_avail, backend=cfg.backend)  # (B, T, n)
            return self.mix(self.target_mixer, per_agent, next_states)  # (B, T)

        if cfg.mixer == "vdn":  # target == "subspace"
            values, _ = res_core.vdn_subspace_target(
                select_qs, next_tqs, cfg.res_beta, avail_actions=next_avail, backend=cfg.backend)
            return values  # (B, T)

        target_mix = self.target_mixer.weights(next_states)  # QMixWeights, (B, T, n, E) ...
        if not cfg.double_q:
            select_mix = target_mix
        elif mix_weights is not None:
            select_mix = res_core.QMixWeights(*(w[:, 1:] for w in mix_weights))  # (B, T, ...)
        else:
            select_mix = self.mixer.weights(next_states)
        select_mix = res_core.QMixWeights(*(w.detach() for w in select_mix))
        if cfg.target == "subspace":
            values, _ = res_core.qmix_subspace_target(
                select_qs, next_tqs, select_mix, target_mix, cfg.res_beta,
                avail_actions=next_avail, backend=cfg.backend)
            return values  # (B, T)
        if cfg.target == "full":
            if not bool(next_avail.all()):
                raise ValueError("target 'full' does not support unavailable actions (avail_actions masks)")
            return res_core.full_space_target(
                select_qs, next_tqs, select_mix, target_mix, cfg.res_beta,
                max_joint_actions=cfg.full_space_max_joint_actions, backend=cfg.backend)  # (B, T)
        raise ValueError(f"unknown target {cfg.target!r}")

    # ------------------------------------------------------------------ loss
    def loss(self, batch: EpisodeBatch) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        mask = batch.filled  # (B, T)
        reward = batch.reward  # (B, T)
        not_done = 1.0 - batch.terminated  # (B, T)

        inputs = self.agent_inputs(batch)  # (B, T+1, n, input_dim), built once for both networks
        agent_qs = self.agent_qs(self.agent, batch, inputs)  # (B, T+1, n, K)
        with torch.no_grad():
            target_agent_qs = self.agent_qs(self.target_agent, batch, inputs)  # (B, T+1, n, K)
        # QMIX: the current hypernetworks once over s_0 .. s_T (with gradient), shared by Q_tot(s_t, u_t)
        # (s_0 .. s_{T-1}) and the double estimator's selection at s' (s_1 .. s_T, detached) instead
        # of two passes over 2T states. Row by row the same numbers.
        mix_weights = self.mixer.weights(batch.state) if isinstance(self.mixer, QMixer) else None  # (B, T+1, ...)
        q_tot = self.chosen_q_tot(batch, agent_qs, mix_weights)  # (B, T)

        with torch.no_grad():
            target = self.target_values(batch, agent_qs, target_agent_qs, mix_weights=mix_weights)  # (B, T)
            y = reward + cfg.gamma * not_done * target  # (B, T)
            returns = res_core.discounted_returns(reward, mask, cfg.gamma, backend=cfg.backend)  # (B, T)

        n_valid = mask.sum().clamp(min=1.0)
        td = (q_tot - y) * mask  # (B, T)
        td_loss = (td ** 2).sum() / n_valid
        if cfg.regularizer == "none" or cfg.res_lambda == 0:
            reg = torch.zeros_like(q_tot)  # (B, T)
        elif cfg.regularizer == "re":
            reg = (q_tot - returns) * mask  # (B, T)
        else:  # re_plus: penalise only overestimation of the collected return
            reg = torch.clamp(q_tot - returns, min=0.0) * mask  # (B, T)
        reg_loss = (reg ** 2).sum() / n_valid
        loss = td_loss + cfg.res_lambda * reg_loss
        with torch.no_grad():  # the statistics in one tensor, read with one .tolist() instead of 7 .item()
            masked_sums = torch.stack([td.abs(), q_tot * mask, y * mask, returns * mask]).sum(dim=(1, 2))  # (4,)
            values = torch.cat([torch.stack([loss, td_loss, reg_loss]), masked_sums / n_valid]).tolist()
        stats = dict(zip(("loss", "td_loss", "reg_loss", "td_error_abs", "q_taken_mean", "target_mean",
                          "return_t_mean"), values))
        return loss, stats

    def train(self, batch: EpisodeBatch, episode: int) -> dict[str, float]:
        """One gradient step; hard target update every ``target_update_interval`` episodes.

        Raises NonFiniteLossError (without changing any parameter) if the loss is not finite.
        """
        loss, stats = self.loss(batch)
        if not math.isfinite(stats["loss"]):
            raise NonFiniteLossError(f"non-finite loss ({stats['loss']}) (td_loss={stats['td_loss']}, reg_loss={stats['reg_loss']})")
        self.optimiser.zero_grad()
        loss.backward()  # accumulates into the optimiser's flat gradient buffer
        grad_norm = self.optimiser.clip_grad_norm_(self.cfg.grad_norm_clip)
        stats["grad_norm"] = float(grad_norm)
        if not math.isfinite(stats["grad_norm"]):
            raise NonFiniteLossError(f"non-finite gradient norm ({stats['grad_norm']}) at loss {stats['loss']}")
        self.optimiser.step()
        self.n_updates += 1
        if (episode - self.last_target_update_episode) / self.cfg.target_update_interval >= 1.0:
            self.update_targets()
            self.last_target_update_episode = episode
        return stats

    def update_targets(self) -> None:
        self.target_agent.load_state_dict(self.agent.state_dict())
        self.target_mixer.load_state_dict(self.mixer.state_dict())

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        return {
            "agent": self.agent.state_dict(),
            "mixer": self.mixer.state_dict(),
            "target_agent": self.target_agent.state_dict(),
            "target_mixer": self.target_mixer.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "last_target_update_episode": self.last_target_update_episode,
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.agent.load_state_dict(sd["agent"])
        self.mixer.load_state_dict(sd["mixer"])
        self.target_agent.load_state_dict(sd["target_agent"])
        self.target_mixer.load_state_dict(sd["target_mixer"])
        self.optimiser.load_state_dict(sd["optimiser"])
        self.last_target_update_episode = int(sd["last_target_update_episode"])
        self.n_updates = int(sd["n_updates"])
