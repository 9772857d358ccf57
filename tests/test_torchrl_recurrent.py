"""RESQMixerLoss with a recurrent local value network (BenchMARL's GRU and LSTM) over (B, T) sequences
holding episode ends, truncations and starts inside a sequence: its TD target per transition
(read back from the priority it writes) against an independent reference that steps BenchMARL's
own model one step at a time, as its collector does (hidden state in, hidden state out, reset
at every episode start), through each episode up to o_t and then o'_t, with the RES value by
float64 brute force through the mixer's forward."""
from __future__ import annotations

import copy
import warnings

import pytest
import torch

pytest.importorskip("benchmarl")
pytest.importorskip("vmas")
from _torchrl_reference import res_next_values  # noqa: E402
from benchmarl.algorithms import QmixConfig  # noqa: E402
from benchmarl.environments import VmasTask  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models import GruConfig, LstmConfig  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.objectives import ValueEstimators  # noqa: E402

from res_core.torchrl import RESQMixerLoss  # noqa: E402

warnings.filterwarnings("ignore", category=UserWarning)
GAMMA, BETA = 0.9, 0.8
B, T = 3, 6
# Per row: (done, terminated) steps; an episode starts after each done step.
ENDS = [{}, {2: False, 4: True}, {1: True, 3: False, 4: False, 5: False}]


@pytest.fixture(scope="module", params=["gru", "lstm"])
def networks(request, tmp_path_factory):
    config = ExperimentConfig.get_from_yaml()
    for key, value in dict(max_n_iters=1, max_n_frames=None, off_policy_collected_frames_per_batch=12,
                           off_policy_n_envs_per_worker=2, evaluation=False, render=False, loggers=[],
                           create_json=False, checkpoint_interval=0, gamma=GAMMA,
                           save_folder=str(tmp_path_factory.mktemp("gru"))).items():
        setattr(config, key, value)
    model = (GruConfig if request.param == "gru" else LstmConfig).get_from_yaml()
    model.hidden_size = 16
    experiment = Experiment(task=VmasTask.BALANCE.get_from_yaml(), algorithm_config=QmixConfig.get_from_yaml(),
                            model_config=model, seed=0, config=config)
    (group,) = experiment.group_map
    qmix = experiment.losses[group]
    return qmix.local_value_network, qmix.mixer_network, experiment.algorithm.action_spec[group, "action"]


def _loss(networks, double_q):
    policy, mixer, action_spec = networks
    loss = RESQMixerLoss(policy, mixer, res_beta=BETA, res_lambda=0.0, double_q=double_q, action_space=action_spec)
    loss.set_keys(reward="reward", action=("agents", "action"), done="done", terminated="terminated",
                  action_value=("agents", "action_value"), local_value=("agents", "chosen_action_value"),
                  global_value="chosen_action_value", priority="td_error")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    torch.manual_seed(7)
    with torch.no_grad():  # target parameters that differ from the current ones
        target = loss.target_local_value_network_params.data.apply(lambda p: p + 0.3 * torch.randn_like(p))
        loss.target_local_value_network_params.data.update_(target)
        mix = loss.target_mixer_network_params.data.apply(lambda p: p + 0.3 * torch.randn_like(p))
        loss.target_mixer_network_params.data.update_(mix)
    return loss


def _sequences(n, d, k):
    """(B, T) frames as a collector writes them: o'_t = o_(t+1) inside an episode, is_init at starts."""
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(B, T, n, d, generator=g)
    next_obs = torch.randn(B, T, n, d, generator=g)
    done, terminated = torch.zeros(B, T, 1, dtype=torch.bool), torch.zeros(B, T, 1, dtype=torch.bool)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[0, 0] = True  # the other rows start mid-episode
    for b, ends in enumerate(ENDS):
        for t, term in ends.items():
            done[b, t], terminated[b, t] = True, term
            if t + 1 < T:
                is_init[b, t + 1] = True
        for t in range(T - 1):
            if not done[b, t]:
                next_obs[b, t] = obs[b, t + 1]
    agents = lambda o, **kw: TensorDict({"observation": o, **kw}, [B, T, n])  # noqa: E731
    return TensorDict({
        "agents": agents(obs, action=torch.randint(0, k, (B, T, n), generator=g)), "is_init": is_init,
        "done": torch.zeros_like(done), "terminated": torch.zeros_like(terminated),
        "next": TensorDict({"agents": agents(next_obs), "reward": torch.randn(B, T, 1, generator=g), "done": done,
                            "terminated": terminated, "is_init": torch.zeros_like(is_init)}, [B, T]),  # as BenchMARL stores it
    }, [B, T])


@torch.no_grad()
def _stepwise_utilities(policy, params, inputs, starts):
    """BenchMARL's model stepped as its collector steps it: inputs (L, n, d) one row's observations,
    starts (L,) bool resets; the hidden state(s) carried in the tensordict, from zeros. Returns (L, n, K)."""
    rnn = policy.module[0]
    names = [key[-1] for key in policy.in_keys if isinstance(key, tuple) and key[-1].startswith("_hidden")]
    hidden = {name: torch.zeros(1, rnn.n_agents, rnn.n_layers, rnn.hidden_size) for name in names}
    out = []
    with params.to_module(policy):
        for obs, start in zip(inputs, starts):
            step = TensorDict({"agents": TensorDict({"observation": obs.unsqueeze(0), **hidden}, [1, rnn.n_agents]),
                               "is_init": start.reshape(1, 1)}, [1])
            policy(step)
            hidden = {name: step["next", "agents", name] for name in names}
            out.append(step["agents", "action_value"][0])
    return torch.stack(out)


def _reference(loss, td):
    """Per (b, t): Q_tot at o_t and the RES value at o'_t, each from the step loop over the row's
    observations up to o_t (then o'_t), reset at the row's start and at every episode start."""
    policy, mixer = loss.local_value_network, loss.mixer_network.module
    target_mixer = copy.deepcopy(loss.mixer_network)
    TensorDict.from_module(target_mixer).data.update_(loss.target_mixer_network_params.data)
    obs, nobs, is_init = td["agents", "observation"], td["next", "agents", "observation"], td["is_init"].reshape(B, T)
    starts = is_init.clone()
    starts[:, 0] = True
    q_tot = torch.zeros(B, T)
    values = torch.zeros(B, T, dtype=torch.float64)
    term = td["next", "terminated"].reshape(B, T)
    for b in range(B):
        current = _stepwise_utilities(policy, loss.local_value_network_params, obs[b], starts[b])  # (T, n, K)
        chosen = current.gather(-1, td["agents", "action"][b].unsqueeze(-1))  # (T, n, 1)
        with torch.no_grad():
            q_tot[b] = mixer(chosen, obs[b]).reshape(T)
        for t in range(T):
            if term[b, t]:
                continue
            inputs = torch.cat([obs[b, :t + 1], nobs[b, t:t + 1]])
            init = torch.cat([starts[b, :t + 1], torch.zeros(1, dtype=torch.bool)])
            tq = _stepwise_utilities(policy, loss.target_local_value_network_params, inputs, init)[-1]
            q = _stepwise_utilities(policy, loss.local_value_network_params, inputs, init)[-1] if loss.double_q else tq
            select = mixer if loss.double_q else target_mixer.module
            values[b, t] = res_next_values(q[None], tq[None], select, target_mixer.module, nobs[b, t][None], None, BETA)[0]
    return q_tot, values


@pytest.mark.parametrize("double_q", [True, False])
def test_td_targets_over_sequences_equal_the_stepwise_model(networks, double_q):
    loss = _loss(networks, double_q)
    td = _sequences(4, 16, 9)  # VMAS balance: 4 agents, 16 observations, 9 actions
    loss(td)
    q_tot, value = _reference(loss, td)
    r, term = td["next", "reward"].reshape(B, T).double(), td["next", "terminated"].reshape(B, T)
    y = r + GAMMA * (~term) * value
    torch.testing.assert_close(td["td_error"].reshape(B, T).double(), (q_tot.double() - y).pow(2), rtol=1e-4,
                               atol=1e-5)


def test_a_recurrent_network_needs_sequences(networks):
    loss = _loss(networks, True)
    td = _sequences(4, 16, 9)[:, 0]
    with pytest.raises(ValueError, match=r"\(B, T\) sequences"):
        loss(td)


def test_torchrls_own_recurrent_modules_are_refused():
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import GRUModule, MLP, QValueModule, VDNMixer

    gru = GRUModule(input_size=5, hidden_size=8, in_key=("agents", "observation"), out_key=("agents", "h"))
    head = TensorDictModule(MLP(in_features=8, out_features=3, depth=0), in_keys=[("agents", "h")],
                            out_keys=[("agents", "action_value")])
    qv = QValueModule(action_value_key=("agents", "action_value"), action_space="categorical",
                      out_keys=[("agents", "action"), ("agents", "action_value"), ("agents", "chosen_action_value")])
    policy = TensorDictSequential(gru, head, qv)
    assert "is_init" in policy.in_keys
    mixer = TensorDictModule(VDNMixer(2, "cpu"), in_keys=[("agents", "chosen_action_value")],
                             out_keys=["chosen_action_value"])
    with pytest.raises(NotImplementedError, match="GRUModule"):
        RESQMixerLoss(policy, mixer, res_beta=BETA, res_lambda=0.0, action_space="categorical")
