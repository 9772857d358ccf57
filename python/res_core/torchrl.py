"""RES for TorchRL: `RESQMixerLoss`, a drop-in for `torchrl.objectives.multiagent.QMixerLoss`.

Needs the `torchrl` extra (`pip install "res_core[torchrl]"`: torchrl 0.11, tensordict 0.11).

    loss_module = RESQMixerLoss(policy, mixer, res_beta=0.05, res_lambda=0.05,
                                action_space="categorical")
    loss_module.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
    out = loss_module(batch)      # batch holds "discounted_return" (see EpisodeReturns)
    out["loss"].backward()

What differs from QMixerLoss, and only this:
  * the next value fed to TorchRL's estimator (its `value_estimate(next_value=...)` hook, so
    TD(0), TD(1) and TD(lambda) all work) is RES's softmax over the greedy subspace (Eq. 19 of
    Pan et al. 2021) with double estimators: greedy actions and softmax logits from the current
    network, values from the target network, computed by res_core.compat.res_qmix_next_value
    (fused for TorchRL's QMixer and VDNMixer, otherwise the mixer's own forward);
  * loss = loss_td + loss_res_reg, loss_res_reg = res_lambda · mean((Q_tot - R)^2), R the
    discounted return of the transition's episode from its step on (key "discounted_return").
  * a recurrent local value network (one that reads "is_init") runs over (B, T) sequences with
    the last next observation appended, so next states are valued with the hidden state an
    uninterrupted run has there (QMixerLoss's next pass restarts the RNN at the first next
    observation and never resets it inside the sequence).
`target="max"` gives the max target instead (double-Q with double_q=True, TorchRL's own
target-argmax with double_q=False), and res_lambda=0 drops the regularizer: QMIX with a
double-Q target, which differs from RES-QMIX only in RES.

TorchRL's QMixerLoss with `delay_value=True` (its docstring's "double DQN") takes the argmax
over the target network's utilities, not the current network's: not double-Q.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Optional

import torch

try:
    from tensordict import TensorDict, TensorDictBase
    from tensordict.utils import NestedKey
    from torchrl.modules.tensordict_module.actors import QValueModule
    from torchrl.objectives.multiagent import QMixerLoss
    from torchrl.objectives.utils import distance_loss
except ImportError as err:  # pragma: no cover - exercised in a subprocess without torchrl
    raise ImportError(f"res_core.torchrl needs the torchrl extra: pip install \"res_core[torchrl]\" (torchrl>=0.11.1,<0.12, "
                      f"tensordict>=0.11,<0.12); {err}") from err

from . import compat
from . import _compat_mixers as mx

__all__ = ["RESQMixerLoss", "EpisodeReturns", "sequence_returns", "TARGETS"]

TARGETS = ("res", "max")
"""`target=`: "res" (RES's softmax over the greedy subspace) or "max" (the mixer at the greedy
joint action)."""


def _find_action_mask_key(network) -> Optional[NestedKey]:
    """The action_mask_key of the (first) QValueModule inside the local value network, if any."""
    modules = network.modules() if isinstance(network, torch.nn.Module) else ()
    for module in modules:
        if isinstance(module, QValueModule) and module.action_mask_key is not None:
            return module.action_mask_key
    return None


class RESQMixerLoss(QMixerLoss):
    """QMixerLoss with RES's target and regularizer (module doc).

        y = r + gamma (1 - terminated) V_RES(s'),      TD(0); TD(1)/TD(lambda) through TorchRL
        V_RES(s') = sum_{(a,k)} softmax(res_beta · Q_tot(u_ak | s'; theta)) Q_tot(u_ak | s'; theta^-)
        loss_td = mean l(Q_tot(s, a), y),  loss_res_reg = res_lambda · mean((Q_tot(s, a) - R)^2)
        loss = loss_td + loss_res_reg
    (loss_res_reg's mean: over the transitions whose R is known, where the batch says which.)

    u_ak: the greedy joint action of the current network at s' with agent a's action set to k
    (available actions only); theta^- the target parameters (double_q=False: theta^- for the
    selection and the logits too). Terminal next states (key "terminated") get no bootstrap and
    are never valued. Action masks: ("next", action_mask) where the key `action_mask` is set
    (set_keys), else the action_mask_key of the QValueModule in the local value network, else
    every action is available.

    Args:
        local_value_network, mixer_network: as QMixerLoss (a QValueActor or TensorDictSequential
            ending in a QValueModule; a TensorDictModule around a TorchRL Mixer whose in_keys
            are (local_value[, state])). For target="res" the mixer must be a TorchRL Mixer
            (torchrl.modules.models.multiagent): QMixer and VDNMixer are fused, others run their
            own forward over the subspace.
        res_beta: RES's inverse temperature (> 0 finite; None only with target="max").
        res_lambda: the regularizer's weight (>= 0; 0 needs no "discounted_return").
        double_q: select and take logits with the current network (True, the paper) or with the
            target network (False, as TorchRL's QMixerLoss).
        target: "res" or "max", see `TARGETS`.
        loss_function, delay_value, action_space, priority_key: as QMixerLoss.
        fused: res_core.compat's `fused=` ("auto", True, False).
    Output (a TensorDict, batch size []): loss (backpropagate this one), loss_td and
        loss_res_reg (detached: their sum is loss), target_value_mean, q_tot_mean; and where the
        batch holds the discounted return (any res_lambda), over the transitions whose R_t is
        known: discounted_return_mean, mean(R_t), and q_tot_minus_return_mean, mean(Q_tot - R_t),
        the estimate's bias against the return the sampled transitions collected.
    Keys (set_keys): QMixerLoss's, plus discounted_return ("discounted_return", (*B, 1) or
        (*B,)) and action_mask (None: found as above).
    """

    @dataclass
    class _AcceptedKeys(QMixerLoss._AcceptedKeys):
        """QMixerLoss's keys, plus:
            discounted_return: the transition's discounted return R_t, (*B, 1) or (*B,).
            return_known: where R_t is known, (*B, 1) or (*B,) bool (see sequence_returns); a
                batch without it has every return known.
            action_mask: the agents' action mask key (under "next"), (*B, n, K) bool; None:
                the local value network's QValueModule's, or none.
        """

        discounted_return: NestedKey = "discounted_return"
        return_known: NestedKey = "discounted_return_known"
        action_mask: Optional[NestedKey] = None

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, local_value_network, mixer_network, *, res_beta: Optional[float], res_lambda: float,
                 double_q: bool = True, target: str = "res", loss_function: str = "l2", delay_value: bool = True,
                 action_space=None, priority_key=None, fused="auto") -> None:
        if not isinstance(target, str) or target not in TARGETS:
            raise ValueError(f"target: expected one of {TARGETS}, got {target!r}")
        if res_beta is None and target == "res":
            raise ValueError("res_beta: RES needs an inverse temperature (a finite float > 0); None is only for target='max'")
        if res_beta is not None:
            res_beta = _positive(res_beta, "res_beta")
        if isinstance(res_lambda, bool) or not isinstance(res_lambda, (int, float)) or not res_lambda >= 0 \
                or res_lambda == float("inf"):
            raise ValueError(f"res_lambda: expected a finite float >= 0, got {res_lambda!r}")
        if not isinstance(double_q, bool):
            raise TypeError(f"double_q: expected True or False, got {double_q!r}")
        compat._fused_choice(fused)
        super().__init__(local_value_network, mixer_network, loss_function=loss_function, delay_value=delay_value,
                         action_space=action_space, priority_key=priority_key)
        if target == "res" and not mx.is_torchrl_mixer(self.mixer_network.module):
            raise TypeError(f"mixer_network: target='res' needs a TorchRL Mixer (torchrl.modules.models.multiagent) inside "
                            f"the TensorDictModule, got {type(self.mixer_network.module).__name__}")
        self.res_beta, self.res_lambda, self.double_q, self.target, self.fused = res_beta, float(res_lambda), double_q, target, fused
        self._is_recurrent = self._recurrent()  # refuses the recurrent networks it does not handle
        # A second mixer object for the target parameters, so that res_core sees both mixers at once.
        self.__dict__["_target_mixer"] = copy.deepcopy(self.mixer_network)
        self.last_target_info: Optional[compat.TargetInfo] = None
        """Which path (fused or generic) computed the last RES target, and why."""

    # ----------------------------------------------------------------------------------------
    # keys

    def _set_in_keys(self):
        super()._set_in_keys()
        keys = set(self._in_keys)
        if self.res_lambda > 0:
            keys.add(self.tensor_keys.discounted_return)
        mask = self._action_mask_key()
        if mask is not None:
            keys.add(("next", *_as_tuple(mask)))
        self._in_keys = list(keys)

    def _action_mask_key(self) -> Optional[NestedKey]:
        key = self.tensor_keys.action_mask
        return key if key is not None else _find_action_mask_key(self.local_value_network)

    # ----------------------------------------------------------------------------------------
    # the loss

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.clone(False)
        action = tensordict.get(self.tensor_keys.action)
        if self._is_recurrent:
            q_tot, select_q, target_q = self._sequence_passes(td, tensordict.get("next"), action)
        else:
            q_tot = self._q_tot(td, action)  # (*B), with grad
            select_q = target_q = None
        next_value = self._next_value(tensordict, select_q, target_q)  # (*B), no grad
        reward = tensordict.get(("next", self.tensor_keys.reward))
        y = self.value_estimator.value_estimate(td, next_value=next_value.reshape(reward.shape).to(reward.dtype))
        y = y.reshape(q_tot.shape)  # (*B)
        with torch.no_grad():
            tensordict.set(self.tensor_keys.priority, (q_tot - y).pow(2).unsqueeze(-1), inplace=True)
        loss_td = distance_loss(q_tot, y, self.loss_function).mean()
        loss_reg = q_tot.new_zeros(())
        out = {"target_value_mean": y.detach().mean(), "q_tot_mean": q_tot.detach().mean()}
        if self.res_lambda > 0 or self.tensor_keys.discounted_return in tensordict.keys(True):
            ret = _return_tensor(tensordict, self.tensor_keys.discounted_return, q_tot)  # (*B)
            known = tensordict.get(self.tensor_keys.return_known, None)
            known = torch.ones_like(q_tot, dtype=torch.bool) if known is None else \
                _return_tensor(tensordict, self.tensor_keys.return_known, q_tot).bool()  # (*B)
            n_known = known.sum().clamp(min=1)  # the means below are over the transitions whose R_t is known
            gap = (q_tot - ret).masked_fill(~known, 0.0)
            loss_reg = self.res_lambda * gap.pow(2).sum() / n_known
            out["discounted_return_mean"] = ret.masked_fill(~known, 0.0).sum().detach() / n_known
            out["q_tot_minus_return_mean"] = gap.sum().detach() / n_known
        return TensorDict({"loss": loss_td + loss_reg, "loss_td": loss_td.detach(), "loss_res_reg": loss_reg.detach(),
                           **out}, [])

    def _q_tot(self, td: TensorDictBase, action: torch.Tensor, values: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Q_tot(s, a) of the taken joint action with the current parameters, (*B), as QMixerLoss.
        `action` is read before the network runs: its QValueModule overwrites the action key.
        `values`: the current utilities at s (*B, n, K) when already computed (sequences)."""
        if values is None:
            with self.local_value_network_params.to_module(self.local_value_network):
                self.local_value_network(td)
            values = td.get(self.tensor_keys.action_value)  # (*B, n, K)
        else:
            td.set(self.tensor_keys.action_value, values)
        if self.action_space == "categorical":
            chosen = values.gather(-1, action if action.shape == values.shape else action.unsqueeze(-1))
        else:
            chosen = (values * action.to(values.dtype)).sum(-1, keepdim=True)  # (*B, n, 1)
        td.set(self.tensor_keys.local_value, chosen)
        with self.mixer_network_params.to_module(self.mixer_network):
            self.mixer_network(td)
        return td.get(self.tensor_keys.global_value).squeeze(-1)

    @torch.no_grad()
    def _utilities(self, next_td: TensorDictBase, params) -> torch.Tensor:
        step = next_td.clone(False)
        with params.to_module(self.local_value_network):
            self.local_value_network(step)
        return step.get(self.tensor_keys.action_value)  # (*B, n, K)

    @torch.no_grad()
    def _next_value(self, tensordict: TensorDictBase, select_q: Optional[torch.Tensor] = None,
                    target_q: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The target's next-state value (*B): RES or max, 0 at terminal next states.
        select_q, target_q: the utilities at the next states (*B, n, K) when already computed
        (sequences), else one pass of each network over the "next" entries."""
        next_td = tensordict.get("next")
        lead = tuple(next_td.batch_size)
        if target_q is None:
            target_q = self._utilities(next_td, self.target_local_value_network_params)
            select_q = self._utilities(next_td, self.local_value_network_params) if self.double_q else target_q
        n, k = select_q.shape[-2:]
        mask_key = self._action_mask_key()
        avail = None if mask_key is None else next_td.get(mask_key).reshape(-1, n, k).bool()  # (M, n, K)
        terminated = next_td.get(self.tensor_keys.terminated).reshape(-1).bool()  # (M,)
        q, tq = select_q.reshape(-1, n, k), target_q.reshape(-1, n, k)  # (M, n, K)
        if avail is not None:  # QValueModule wrote finfo.min there; the kernels never read those entries
            q, tq = q.masked_fill(~avail, 0.0), tq.masked_fill(~avail, 0.0)
        real = ~terminated
        if avail is not None:
            avail = avail | terminated.reshape(-1, 1, 1)  # a terminal state is not valued: any action will do
        with self.target_mixer_network_params.to_module(self._target_mixer), \
                self.mixer_network_params.to_module(self.mixer_network):
            selector = self.mixer_network if self.double_q else self._target_mixer
            if self.target == "max":
                values = self._max_value(next_td, q, tq, avail)
            else:
                states = self._states(next_td)
                values, self.last_target_info = compat.res_qmix_next_value(
                    q, tq, selector.module, self._target_mixer.module, states, avail, self.res_beta, mask=real,
                    fused=self.fused, check="once", return_info=True)
        return values.masked_fill(terminated, 0.0).reshape(lead)

    # ----------------------------------------------------------------------------------------
    # recurrent local value networks: (B, T) sequences

    def _recurrent(self) -> bool:
        """A local value network that reads "is_init" is run over (B, T) sequences (time last).
        TorchRL's own GRUModule/LSTMModule (whose sequence mode is set_recurrent_mode's and
        whose hidden state comes from the batch) are refused: that path is not checked."""
        if "is_init" not in self.local_value_network.in_keys:
            return False
        from torchrl.modules import GRUModule, LSTMModule

        if any(isinstance(m, (GRUModule, LSTMModule)) for m in self.local_value_network.modules()):
            raise NotImplementedError("local_value_network: RESQMixerLoss's sequence path is checked with BenchMARL's "
                                      "GRU and LSTM models, not with TorchRL's GRUModule/LSTMModule")
        return True

    def _sequence_passes(self, td: TensorDictBase, next_td: TensorDictBase, action: torch.Tensor):
        """Q_tot (B, T) with grad, and the utilities of the selecting and the target network at
        the next states (B, T, n, K), with the hidden state an uninterrupted run would have there.

        Each network runs once over X = (o_0, ..., o_(T-1), o'_(T-1)) with the sequence's is_init
        (False at the appended step). For a causal network the output of X at t+1 is its value at
        o'_t after o_0..o_t wherever the episode continues into step t+1 (o'_t = o_(t+1); not
        done_t, not is_init_(t+1)); the first T outputs are those of the sequence itself. A next
        state the sequence does not continue into (an episode end at t < T-1 that is not
        terminated, i.e. truncated) gets its own row: X with step t+1 replaced by o'_t (is_init
        False), read at t+1. Terminal next states are never valued."""
        if td.batch_dims < 2:
            raise ValueError(f"tensordict: a recurrent local value network (it reads 'is_init') needs (B, T) sequences, "
                             f"got batch size {tuple(td.batch_size)}")
        dim = td.batch_dims - 1  # the time axis
        x = self._appended_sequence(td, next_td, dim)  # (B, T + 1)
        rows, where = self._broken_rows(x, next_td, dim)  # (R, T + 1), (R,) per leading index
        with self.local_value_network_params.to_module(self.local_value_network):
            self.local_value_network(x)
        values = x.get(self.tensor_keys.action_value)  # (B, T + 1, n, K)
        q_tot = self._q_tot(td, action, values.narrow(dim, 0, td.batch_size[dim]))
        with torch.no_grad():
            select_q = values.narrow(dim, 1, td.batch_size[dim]).detach().clone()  # (B, T, n, K)
            target_q = self._utilities(x, self.target_local_value_network_params)
            target_q = target_q.narrow(dim, 1, td.batch_size[dim]).clone()  # (B, T, n, K)
            if rows is not None:
                steps = where[-1] + 1
                select_rows = self._utilities(rows, self.local_value_network_params)
                target_rows = self._utilities(rows, self.target_local_value_network_params)
                arange = torch.arange(steps.numel())
                select_q[where] = select_rows[arange, steps]
                target_q[where] = target_rows[arange, steps]
        return q_tot, (select_q if self.double_q else target_q), target_q

    def _appended_sequence(self, td: TensorDictBase, next_td: TensorDictBase, dim: int) -> TensorDictBase:
        """The network's inputs over the sequence and, appended, the last step's next entries (B, T + 1)."""
        keys = [key for key in self.local_value_network.in_keys if key != "is_init"]
        here, there = td.select(*keys, strict=False), next_td.select(*keys, strict=False)
        if set(here.keys(True, True)) != set(there.keys(True, True)):
            missing = set(here.keys(True, True)) ^ set(there.keys(True, True))
            raise ValueError(f"tensordict: the local value network's inputs {sorted(map(str, missing))} are in only one "
                             "of the batch and its 'next' entries")
        last = there.narrow(dim, there.batch_size[dim] - 1, 1)
        x = torch.cat([here, last], dim)
        is_init = td.get("is_init")
        x.set("is_init", torch.cat([is_init, torch.zeros_like(is_init.narrow(dim, 0, 1))], dim))
        return x

    def _broken_rows(self, x: TensorDictBase, next_td: TensorDictBase, dim: int):
        """Rows for the next states at t < T-1 that step t+1 of the sequence does not continue
        (done_t or is_init_(t+1)) and that are not terminal: X with step t+1 replaced by o'_t.
        Returns (rows (R, T + 1), the (b, t) indices as a tuple of (R,) tensors), or (None, None)."""
        t_len = next_td.batch_size[dim]
        done = next_td.get(self.tensor_keys.done).reshape(next_td.batch_size).bool()  # (B, T)
        terminated = next_td.get(self.tensor_keys.terminated).reshape(next_td.batch_size).bool()
        is_init = x.get("is_init").reshape(x.batch_size).bool()  # (B, T + 1)
        broken = (done | is_init.narrow(dim, 1, t_len)) & ~terminated
        broken = broken.narrow(dim, 0, t_len - 1)  # the last step always continues into the appended one
        if not bool(broken.any()):
            return None, None
        where = broken.nonzero(as_tuple=True)  # (b, t), each (R,)
        rows = x[where[:-1]].narrow(1, 0, int(where[-1].max()) + 2).clone()  # (R, <= T): a causal network needs no more
        arange = torch.arange(where[0].numel())
        replaced = next_td.select(*[k for k in x.keys(True, True) if k != "is_init"])[where]  # (R,)
        for key in replaced.keys(True, True):
            value = rows.get(key).clone()
            value[arange, where[-1] + 1] = replaced.get(key)
            rows.set(key, value)
        init = rows.get("is_init").clone()
        init[arange, where[-1] + 1] = False
        rows.set("is_init", init)
        return rows, where

    def _states(self, next_td: TensorDictBase) -> Optional[torch.Tensor]:
        """The mixer's state input at the next states, (M, *state_shape), or None (no state)."""
        mixer = self.mixer_network.module
        if not mixer.needs_state:
            return None
        state_key = [key for key in self.mixer_network.in_keys if key != self.tensor_keys.local_value]
        if len(state_key) != 1:
            raise ValueError(f"mixer_network: expected in_keys (local_value, state), got {self.mixer_network.in_keys}")
        state = next_td.get(state_key[0])
        return state.reshape(-1, *mixer.state_shape)

    def _max_value(self, next_td, q, tq, avail) -> torch.Tensor:
        """target mixer(tq at argmax of q over available actions), (M,): the target mixer's own forward."""
        pick = q if avail is None else q.masked_fill(~avail, float("-inf"))
        greedy = pick.argmax(-1, keepdim=True)  # (M, n, 1)
        chosen = tq.gather(-1, greedy)  # (M, n, 1)
        step = next_td.clone(False)
        lead = tuple(step.batch_size)
        step.set(self.tensor_keys.local_value, chosen.reshape(*lead, *chosen.shape[1:]))
        self._target_mixer(step)
        return step.get(self.tensor_keys.global_value).reshape(-1)


def _positive(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
        raise ValueError(f"{name}: expected a finite float > 0, got {value!r}")
    return float(value)


def _as_tuple(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _return_tensor(tensordict: TensorDictBase, key: NestedKey, like: torch.Tensor) -> torch.Tensor:
    """The discounted return at `key`, shaped as Q_tot (*B), or a KeyError saying how to make it."""
    ret = tensordict.get(key, None)
    if ret is None:
        raise KeyError(f"RESQMixerLoss: the batch has no {key!r}, the discounted return its regularizer needs "
                       "(res_core.torchrl.EpisodeReturns attaches it to collected frames); pass res_lambda=0 to "
                       "train without the regularizer, or set_keys(discounted_return=...) to name another key")
    if ret.numel() != like.numel():
        raise ValueError(f"{key!r}: expected one return per transition, {tuple(like.shape)} or {tuple(like.shape) + (1,)}, "
                         f"got {tuple(ret.shape)}")
    return ret.reshape(like.shape).to(like.dtype)


class EpisodeReturns:
    """Attaches the discounted return R_t to collected frames whose episodes cross batch ends.

        R_t = r_t + gamma (1 - done_t) R_(t+1),   within one env's stream of frames

    A collector returns fixed-length frames (n_envs, T): an episode running at a batch's end has
    no return yet (TorchRL's reward2go would treat the cut as the episode's end). This holds each
    env's running episode back and releases its transitions, with R_t exact, in the call whose
    frames hold the episode's end: none lost, none released later than its episode's end. Only
    the transitions of episodes still running are pending; `state_dict` holds them for a
    checkpoint (`truncate_running` when the envs restart rather than continue). Episode ends
    are `done` (terminated or truncated: a return is the sum the episode collected, not a
    bootstrap).

    Args:
        gamma: the discount, in [0, 1].
        reward_key, done_key: where the frames hold r_t and the episode end, (n_envs, T[, 1]).
        return_key: where the released transitions get R_t, shaped as the reward.
    Call:
        frames (n_envs, T) TensorDict, the same n_envs every call -> TensorDict (M,) of the
        transitions whose episodes ended, env-major and in time order within an env.
    """

    def __init__(self, gamma: float, *, reward_key: NestedKey = ("next", "reward"), done_key: NestedKey = ("next", "done"),
                 return_key: NestedKey = "discounted_return"):
        _check_gamma(gamma)
        self.gamma, self.reward_key, self.done_key, self.return_key = float(gamma), reward_key, done_key, return_key
        self._pending: Optional[TensorDictBase] = None  # (n_envs, P): the last P frames of each env
        self._start: Optional[torch.Tensor] = None  # (n_envs,) long: env e's running episode starts at column start[e]

    def __call__(self, frames: TensorDictBase) -> TensorDictBase:
        _check_frames(frames)
        n_envs, t = frames.batch_size
        if self._pending is not None and self._pending.batch_size[0] != n_envs:
            raise ValueError(f"frames: {n_envs} envs, but the pending episodes are of {self._pending.batch_size[0]}")
        frames = frames.exclude(self.return_key) if self.return_key in frames.keys(True) else frames
        joined = frames if self._pending is None else torch.cat([self._pending, frames], dim=1)  # (n_envs, P + T)
        start = torch.zeros(n_envs, dtype=torch.long) if self._start is None else self._start
        width = joined.batch_size[1]
        reward = joined.get(self.reward_key)
        done = joined.get(self.done_key).reshape(n_envs, width).bool()  # (n_envs, P + T)
        returns = _backward_returns(reward.reshape(n_envs, width), done, self.gamma)  # (n_envs, P + T)
        columns = torch.arange(width)
        last_end = _last_end(done)  # (n_envs,), -1: no episode ended
        released = (columns >= start.unsqueeze(1)) & (columns <= last_end.unsqueeze(1))  # (n_envs, P + T)
        joined.set(self.return_key, returns.reshape(reward.shape).to(reward.dtype))
        out = joined[released]  # (M,), env-major
        new_start = torch.maximum(start, last_end + 1)
        keep_from = int(new_start.min())
        self._pending = joined[:, keep_from:].exclude(self.return_key) if keep_from < width else None
        self._start = new_start - keep_from if self._pending is not None else None
        return out

    @property
    def n_pending(self) -> int:
        """How many transitions wait for their episode's end."""
        if self._pending is None:
            return 0
        return int((self._pending.batch_size[1] - self._start).sum())

    def state_dict(self) -> dict:
        """The pending frames and where each env's running episode starts (for a checkpoint):
        tensors, dicts and torch.Size only, so that torch.load(weights_only=True) reads it."""
        return {"gamma": self.gamma, "pending": None if self._pending is None else self._pending.state_dict(),
                "start": None if self._start is None else self._start.clone()}

    def load_state_dict(self, state: dict) -> None:
        """Resumes from `state_dict()`: the next frames must continue the same envs' streams."""
        if float(state["gamma"]) != self.gamma:
            raise ValueError(f"state: saved with gamma={state['gamma']}, this EpisodeReturns has gamma={self.gamma}")
        pending = state["pending"]
        if pending is not None and not isinstance(pending, TensorDictBase):
            pending = _td_from_state(pending)
        self._pending, self._start = pending, None if state["start"] is None else state["start"].clone()

    def truncate_running(self) -> int:
        """Ends every running episode at its last pending frame, as a truncation: that frame's
        done (and "truncated", where the frames have it next to done) becomes True, so the next
        call releases the episode with R_t over the rewards it collected, and the next frames
        start new episodes. For a stream that restarts (the envs were reset) rather than
        continues. Returns how many transitions that releases."""
        count = self.n_pending
        if count == 0:
            return 0
        running = self._start < self._pending.batch_size[1]  # (n_envs,) envs with a running episode
        done_key = _as_tuple(self.done_key)
        keys = [done_key] + [(*done_key[:-1], "truncated")] * ((*done_key[:-1], "truncated") in self._pending.keys(True))
        for key in keys:
            flag = self._pending.get(key).clone()  # (n_envs, P[, 1])
            flag[running, -1] = True
            self._pending.set(key, flag)
        return count


def _td_from_state(state) -> TensorDict:
    """A TensorDict rebuilt from TensorDictBase.state_dict()'s nested dicts ("__batch_size", "__device")."""
    items = {key: _td_from_state(value) if isinstance(value, dict) else value
             for key, value in state.items() if key not in ("__batch_size", "__device")}
    return TensorDict(items, batch_size=state["__batch_size"], device=state.get("__device"))


def sequence_returns(frames: TensorDictBase, gamma: float, *, reward_key: NestedKey = ("next", "reward"),
                     done_key: NestedKey = ("next", "done"), return_key: NestedKey = "discounted_return",
                     known_key: NestedKey = "discounted_return_known") -> TensorDictBase:
    """The discounted return of each transition of fixed-length rows, where the row knows it.

        R_t = r_t + gamma (1 - done_t) R_(t+1),   known_t = (some done_s with s >= t in the row)

    For recurrent models, which train on whole rows (one env's T frames of one collection) and
    so cannot wait for an episode running at a row's end: the transitions of that episode get
    known_t = False (R_t = 0), and RESQMixerLoss leaves them out of its regularizer only (their
    TD term is unchanged). Every known R_t is exact: it needs only the rewards from t to the
    episode's end, all in the row. Episode ends are `done`, as in EpisodeReturns.

    Args:
        frames: (n_envs, T) TensorDict, written in place and returned.
        gamma: the discount, in [0, 1].
        reward_key, done_key: r_t and the episode end, (n_envs, T[, 1]).
        return_key, known_key: where R_t and known_t go, shaped as the reward.
    """
    _check_gamma(gamma)
    _check_frames(frames)
    n_envs, width = frames.batch_size
    reward = frames.get(reward_key)
    done = frames.get(done_key).reshape(n_envs, width).bool()  # (n_envs, T)
    columns = torch.arange(width)
    last_end = _last_end(done)  # (n_envs,)
    known = columns <= last_end.unsqueeze(1)  # (n_envs, T)
    returns = _backward_returns(reward.reshape(n_envs, width), done, float(gamma)).masked_fill(~known, 0.0)
    frames.set(return_key, returns.reshape(reward.shape).to(reward.dtype))
    frames.set(known_key, known.reshape(reward.shape))
    return frames


def _check_gamma(gamma: object) -> None:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma: expected a float in [0, 1], got {gamma!r}")


def _check_frames(frames: object) -> None:
    if not isinstance(frames, TensorDictBase) or frames.batch_dims != 2:
        got = tuple(frames.batch_size) if isinstance(frames, TensorDictBase) else type(frames).__name__
        raise ValueError(f"frames: expected a TensorDict of batch size (n_envs, T), got {got}")


def _last_end(done: torch.Tensor) -> torch.Tensor:
    """(n_envs,) long: the column of each row's last episode end in done (n_envs, W) bool, -1 if none."""
    return torch.where(done, torch.arange(done.shape[1]), -1).max(dim=1).values


def _backward_returns(reward: torch.Tensor, done: torch.Tensor, gamma: float) -> torch.Tensor:
    """R_t = r_t + gamma (1 - done_t) R_(t+1) over (n_envs, W), R_W = 0 (never released: no end seen)."""
    out = torch.zeros_like(reward, dtype=torch.float64)
    running = torch.zeros(reward.shape[0], dtype=torch.float64)
    for t in reversed(range(reward.shape[1])):
        running = reward[:, t].double() + gamma * (~done[:, t]).double() * running
        out[:, t] = running
    return out
