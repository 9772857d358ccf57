#!/usr/bin/env python
"""One rollout step of the DRQN agent at N = 8 paper predator-prey envs (24 agents), old path vs new.

    python bench/acting_step.py            # 40 interleaved rounds of 200 calls (~1 min)

Variants, each timed in every round in a rotated order (1 thread, no gradient):

  inputs: torch       the DRQN input built with one_hot / expand / cat (the formula before numpy)
  inputs: numpy       RNNAgent.build_inputs
  step: sequence      a sequence of one through RNNAgent.forward (gru_sequence), the old acting path
  step: drqn_step     RNNAgent.step: res_core.drqn_step, one native call
  inputs + step       build_inputs then RNNAgent.step: a rollout step before DrqnActor
  DrqnActor.step      the same on numpy arrays, parameters and input buffer set up once per rollout

Medians and quartiles of µs per call over rounds. Writes bench/acting_step.json.
"""
from __future__ import annotations

import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from res_core.nn import RNNAgent  # noqa: E402

from _timing import _quantile, machine_info, print_table, set_threads, write_json  # noqa: E402

B, N_AGENTS, OBS_DIM, N_ACTIONS = 8, 3, 16, 5  # paper predator_prey: 8 envs x 3 predators


def torch_inputs(obs: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """The input formula in torch operators: [obs | one-hot last action | one-hot id]."""
    onehot = F.one_hot(last.clamp(min=0), N_ACTIONS).to(obs.dtype) * (last >= 0).unsqueeze(-1).to(obs.dtype)
    ids = torch.eye(N_AGENTS, dtype=obs.dtype).expand(*obs.shape[:-2], N_AGENTS, N_AGENTS)
    return torch.cat([obs, onehot, ids], dim=-1)


def main() -> None:
    set_threads(1)
    torch.manual_seed(0)
    agent = RNNAgent(OBS_DIM, N_AGENTS, N_ACTIONS)
    obs, last = torch.randn(B, N_AGENTS, OBS_DIM), torch.randint(-1, N_ACTIONS, (B, N_AGENTS))
    inputs, hidden = agent.build_inputs(obs, last), torch.randn(B, N_AGENTS, agent.rnn_hidden_dim)
    actor = agent.actor(B)
    obs_np, last_np, hidden_np = obs.numpy(), last.numpy(), hidden.numpy()
    variants = {
        "inputs: torch one_hot/cat": lambda: torch_inputs(obs, last),
        "inputs: numpy (build_inputs)": lambda: agent.build_inputs(obs, last),
        "step: sequence of one (gru_sequence)": lambda: agent.forward(inputs.unsqueeze(1), hidden),
        "step: drqn_step (RNNAgent.step)": lambda: agent.step(inputs, hidden),
        "inputs + step (build_inputs, RNNAgent.step)": lambda: agent.step(agent.build_inputs(obs, last), hidden),
        "inputs + step (DrqnActor.step, numpy)": lambda: actor.step(obs_np, last_np, hidden_np),
    }
    rounds, number = 40, 200
    samples: dict[str, list[float]] = {k: [] for k in variants}
    names = list(variants)
    with torch.no_grad():
        assert torch.equal(torch_inputs(obs, last), agent.build_inputs(obs, last))
        q_actor, _ = actor.step(obs_np, last_np, hidden_np)
        assert torch.equal(torch.from_numpy(q_actor), agent.step(inputs, hidden)[0])
        for r in range(rounds):
            for name in names[r % len(names):] + names[:r % len(names)]:
                f = variants[name]
                t0 = time.perf_counter()
                for _ in range(number):
                    f()
                samples[name].append(1e6 * (time.perf_counter() - t0) / number)
    res = {k: {"median_us": statistics.median(v), "p25_us": _quantile(v, 0.25), "p75_us": _quantile(v, 0.75),
               "samples_us": v} for k, v in samples.items()}
    print(f"\none DRQN acting step, {B} envs x {N_AGENTS} agents, 1 thread; {rounds} rounds x {number} calls; "
          f"loadavg {os.getloadavg()[0]:.1f}\n")
    print_table(["variant", "median µs", "p25-p75"],
                [[k, f"{v['median_us']:.1f}", f"{v['p25_us']:.1f}-{v['p75_us']:.1f}"] for k, v in res.items()])
    write_json(os.path.join(HERE, "acting_step.json"), {"machine": machine_info(), "settings": {
        "envs": B, "agents": N_AGENTS, "obs_dim": OBS_DIM, "actions": N_ACTIONS, "rounds": rounds, "number": number},
        "results": res})


if __name__ == "__main__":
    main()
