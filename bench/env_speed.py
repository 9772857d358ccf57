#!/usr/bin/env python
"""Raw environment speed, native against the reference implementation, N = 1, 8, 64, side by side.

    python bench/env_speed.py                 # the paper's four tasks against mpe2 1.1.1 (~1-2 min)
    python bench/env_speed.py --quick         # fewer rounds
    make bench-smax                           # = bench/env_speed.py --suite smax in its own venv

``--suite paper`` (the default) is res_core.app.envs.paper.PaperVecEnv against mpe2, below.

For each task, in one process and interleaved (bench/_timing.time_row), one call is one env step
with uniformly random actions of every agent (pre-drawn, so drawing costs nothing), and a reset
after every 25th step (both sides pay their resets):

  * mpe2:   ``<task>_v3.parallel_env(max_cycles=25, continuous_actions=False)``, one environment,
            ``step({agent: action})`` through its PettingZoo wrappers (simple_tag_v3,
            simple_world_comm_v3, simple_adversary_v3, simple_crypto_v3);
  * paper N: ``PaperVecEnv(task, N).step_world(actions)`` for N environments at once, with the
            native physics step (the default); "numpy physics" rows use its numpy reference
            transcription (``physics="numpy"``, bit-identical) at the same N.

Reported: median time per call, environment steps per second (N / time per call) and the ratio of
that to mpe2's steps per second (the goal: >= 50x at N = 64). Writes bench/env_speed.json.

``--suite smax`` is the native SMAX against JaxMARL 0.2.0's jitted, vmapped SMAX on 3m, 2s3z, 3s5z
and 27m_vs_30m (bench/_env_speed_smax.py says what is timed; its own options follow ``--suite
smax``). It needs jax and jaxmarl, which live in their own environment (the smax-record extra,
``make bench-smax``), never in the one the paper suite runs in; it imports neither torch nor
res_core's Python package, only the extension.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _timing import fmt_ratio, fmt_time, machine_info, print_table, time_row, write_json  # noqa: E402

LIMIT = 25
N_VALUES = (1, 8, 64)
NUMPY_N_VALUES = (8, 64)  # the reference physics, side by side
N_PREDRAWN = 4096  # steps of pre-drawn random actions, cycled
MPE2_MODULE = {
    "predator_prey": "simple_tag_v3",
    "world": "simple_world_comm_v3",
    "physical_deception": "simple_adversary_v3",
    "covert_communication": "simple_crypto_v3",
}


class Mpe2Stepper:
    """One mpe2 parallel_env: each call is one step (reset after every 25th)."""

    def __init__(self, task: str, seed: int = 0) -> None:
        import importlib

        module = importlib.import_module(f"mpe2.{MPE2_MODULE[task]}")
        self.env = module.parallel_env(max_cycles=LIMIT, continuous_actions=False)
        self.env.reset(seed=seed)
        self.agents = list(self.env.possible_agents)
        rng = np.random.default_rng(seed)
        sizes = [int(self.env.action_space(a).n) for a in self.agents]
        self.actions = [
            {a: int(x) for a, x in zip(self.agents, row)}
            for row in np.stack([rng.integers(k, size=N_PREDRAWN) for k in sizes], axis=1)
        ]
        self.i = 0
        self.t = 0
        self.episode = 0

    def __call__(self) -> None:
        self.env.step(self.actions[self.i % N_PREDRAWN])
        self.i += 1
        self.t += 1
        if self.t == LIMIT:
            self.episode += 1
            self.env.reset(seed=self.episode)
            self.t = 0


class PaperStepper:
    """One PaperVecEnv of N environments: each call is one batched step (reset after 25)."""

    def __init__(self, task: str, n_envs: int, seed: int = 0, physics: str = "native") -> None:
        from res_core.app.envs.paper import PaperVecEnv  # here: --suite smax runs without torch

        self.env = PaperVecEnv(task, n_envs, physics=physics)
        self.n = n_envs
        self.episode = 0
        self.env.reset(np.arange(n_envs))
        rng = np.random.default_rng(seed)
        k, na = self.env.info.n_actions, self.env.n_world_agents
        self.actions = rng.integers(k, size=(N_PREDRAWN, n_envs, na))  # (steps, N, Na) int64
        self.i = 0

    def __call__(self) -> None:
        _, _, reached = self.env.step_world(self.actions[self.i % N_PREDRAWN])
        self.i += 1
        if reached[0]:
            self.episode += 1
            self.env.reset(self.episode * self.n + np.arange(self.n))


def main(argv: list[str] | None = None) -> None:
    suite_parser = argparse.ArgumentParser(add_help=False)
    suite_parser.add_argument("--suite", choices=("paper", "smax"), default="paper")
    suite, rest = suite_parser.parse_known_args(argv)
    if suite.suite == "smax":
        import _env_speed_smax

        _env_speed_smax.main(rest, prog="env_speed.py --suite smax")
        return
    bench_paper(rest)


def bench_paper(argv: list[str]) -> None:
    """The paper's tasks, PaperVecEnv at N = 1, 8, 64 against one mpe2 env; writes bench/env_speed.json."""
    parser = argparse.ArgumentParser(prog="env_speed.py", description=__doc__.split("\n")[0])
    parser.add_argument("--suite", choices=("paper", "smax"), default="paper", help="paper (this) or smax")
    parser.add_argument("--quick", action="store_true", help="fewer rounds")
    parser.add_argument("--tasks", nargs="*", default=list(MPE2_MODULE))
    parser.add_argument("--out", default=os.path.join(HERE, "env_speed.json"))
    args = parser.parse_args(argv)
    rounds, budget = (5, 3.0) if args.quick else (15, 10.0)
    results = []
    table = []
    for task in args.tasks:
        variants = {"mpe2 (1 env)": Mpe2Stepper(task)}
        for n in N_VALUES:
            variants[f"paper N={n}"] = PaperStepper(task, n)
        for n in NUMPY_N_VALUES:
            variants[f"paper N={n}, numpy physics"] = PaperStepper(task, n, physics="numpy")
        timings = time_row(variants, min_sample_s=0.02, rounds=rounds, budget_s=budget)
        mpe2_sps = 1.0 / timings["mpe2 (1 env)"].median
        for name, tm in timings.items():
            n = variants[name].n if isinstance(variants[name], PaperStepper) else 1
            sps = n / tm.median
            row = {
                "task": task,
                "variant": name,
                "n_envs": n,
                "seconds_per_call": tm.median,
                "p25": tm.p25,
                "p75": tm.p75,
                "rounds": tm.rounds,
                "env_steps_per_s": sps,
                "ratio_to_mpe2": sps / mpe2_sps,
            }
            results.append(row)
            table.append([task, name, fmt_time(tm.median), f"{sps:,.0f}", fmt_ratio(sps / mpe2_sps)])
    print("\nRaw env speed, 1 thread, random actions, resets included (medians)\n")
    print_table(["task", "variant", "time per call", "env steps/s", "vs mpe2 per env"], table)
    write_json(args.out, {"machine": machine_info(), "episode_limit": LIMIT, "rows": results})
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
