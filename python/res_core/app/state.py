"""The training loop's state, checkpointed as a whole: counters, the per-interval accumulators, the
last test round, the sampling stream, and the learner's and the buffer's own state.

``checkpoint.pt`` (written by ``rundir.save_checkpoint``, format ``rundir.CHECKPOINT_FORMAT``)::

    format, config            the resolved TrainConfig as a dict
    learner, buffer           Learner.state_dict(), ReplayBuffer.state_dict()
    rng                       {"torch": torch's CPU RNG state, "sample": the buffer sampler's bit-generator state}
    counters                  TrainState.COUNTERS
    acc                       {"returns": [...], "train_stats": [...]} since the last metrics row
    last_test                 the latest test round's metrics
    metrics_lines             metrics.jsonl's rows when it was written (resume cuts the file back to them)

Format 1 (before the team-env interface) is read for paper-suite runs, whose trajectories did not
change; its mpe2 runs explored from one run-long generator and are refused. Formats 1 and 2 hold
the buffer's slots whole (padding included); 3 packs them to the filled steps; all restore alike.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from res_core.app import rundir
from res_core.app.buffer import ReplayBuffer
from res_core.app.config import TrainConfig, upgrade_saved_config
from res_core.app.learner import Learner
from res_core.app.rundir import RunDirError

__all__ = ["TrainState", "checkpoint", "restore"]


@dataclass
class TrainState:
    """Everything the loop carries from one iteration to the next (besides the networks and buffer)."""

    t_env: int = 0  #: environment steps taken (the team's steps)
    episode: int = 0  #: training episodes collected
    last_log_t: int = 0  #: t_env of the last metrics row
    last_test_t: int = 0  #: t_env of the last test round
    test_rounds: int = 0  #: test rounds run
    last_save_episode: int = 0  #: episode of the last checkpoint
    returns: list[float] = field(default_factory=list)  #: training returns since the last metrics row
    train_stats: list[dict[str, float]] = field(default_factory=list)  #: learner statistics since then
    last_test: dict[str, Any] = field(default_factory=dict)  #: the latest test round's metrics (with its t_env)

    COUNTERS = ("t_env", "episode", "last_log_t", "last_test_t", "test_rounds", "last_save_episode")

    def start_interval(self) -> None:
        """A metrics row was written: the accumulators start again."""
        self.returns, self.train_stats = [], []


def checkpoint(cfg: TrainConfig, state: TrainState, learner: Learner, buffer: ReplayBuffer,
               rng_sample: np.random.Generator, metrics_lines: int) -> dict[str, Any]:
    """The checkpoint of a run (plain containers and tensors: ``torch.load(weights_only=True)``)."""
    return {
        "format": rundir.CHECKPOINT_FORMAT,
        "config": dataclasses.asdict(cfg),
        "learner": learner.state_dict(),
        "buffer": buffer.state_dict(),
        "rng": {"torch": torch.get_rng_state(), "sample": rng_sample.bit_generator.state},
        "counters": {k: getattr(state, k) for k in TrainState.COUNTERS},
        "acc": {"returns": list(state.returns), "train_stats": [dict(s) for s in state.train_stats]},
        "last_test": dict(state.last_test),
        "metrics_lines": metrics_lines,
    }


def restore(path: Path, cfg: TrainConfig, learner: Learner, buffer: ReplayBuffer,
            rng_sample: np.random.Generator) -> tuple[TrainState, int]:
    """Load ``path`` into the learner, the buffer, torch's RNG and ``rng_sample``; returns the state
    and metrics_lines. RunDirError naming the file if it was written by another run or cannot serve."""
    ck = rundir.load_checkpoint(path)
    rundir.check_checkpoint_matches({**ck, "config": upgrade_saved_config(ck["config"])}, dataclasses.asdict(cfg), path)
    if ck["format"] == 1 and cfg.env_suite != "paper":
        raise RunDirError(f"{path} was written by an earlier res_core whose {cfg.env_suite} episodes were collected "
                          "differently; it cannot be continued exactly: start the run anew")
    try:
        learner.load_state_dict(ck["learner"])
        buffer.load_state_dict(ck["buffer"])
        torch.set_rng_state(ck["rng"]["torch"])
        rng_sample.bit_generator.state = ck["rng"]["sample"]
        state = TrainState(**{k: int(ck["counters"][k]) for k in TrainState.COUNTERS},
                           returns=list(ck["acc"]["returns"]), train_stats=[dict(s) for s in ck["acc"]["train_stats"]],
                           last_test=dict(ck["last_test"]))
    except (KeyError, ValueError, RuntimeError, TypeError) as e:
        first = (str(e).splitlines() or [type(e).__name__])[0][:160]
        raise RunDirError(f"{path} does not fit this run ({cfg.algo} on {cfg.env}): {first}") from None
    return state, int(ck["metrics_lines"])
