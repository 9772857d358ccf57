"""Runs to analyse: finding run directories, and a run's learner at its checkpoint."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
import torch

from res_core.app import rundir
from res_core.app.collect import Rollout, collect
from res_core.app.config import TrainConfig, env_options, from_dict, upgrade_saved_config
from res_core.app.controller import Controller
from res_core.app.envs.base import EpisodeSeeds
from res_core.app.envs.registry import make_team_env
from res_core.app.learner import Learner

__all__ = ["Trained", "run_dirs", "load_trained", "probe_seeds", "probe_env", "probe_episodes"]

#: Seeds of the probe episodes (other than any run's test seeds, so every machine measures the same).
PROBE_ENV_SEED, PROBE_OPPONENT_SEED, PROBE_STICKY_SEED = 5000, 7000, 9000


def run_dirs(paths: Iterable[Path], need_checkpoint: bool = False) -> list[Path]:
    """The run directories in ``paths``: each path itself if it is one (a config.json), else its
    subdirectories that are (a sweep, or a directory of snapshots); with ``need_checkpoint``, only
    those holding checkpoint.pt. RunDirError naming a path that holds none."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise rundir.RunDirError(f"{p} is not a directory")
        candidates = [p] if (p / rundir.CONFIG).exists() else sorted(d for d in p.iterdir() if (d / rundir.CONFIG).exists())
        if need_checkpoint:
            candidates = [d for d in candidates if (d / rundir.CHECKPOINT).exists()]
        if not candidates:
            what = "run directories with a checkpoint" if need_checkpoint else "run directories"
            raise rundir.RunDirError(f"{p} holds no {what} (config.json{' and checkpoint.pt' if need_checkpoint else ''})")
        found.extend(candidates)
    return found


@dataclass
class Trained:
    """A run at its checkpoint."""

    cfg: TrainConfig  #: the checkpoint's own config
    learner: Learner  #: with the checkpoint's parameters
    t_env: int  #: the steps it had trained
    episode_limit: int  #: T, its env's time limit
    can_continue: bool  #: its env runs past the limit


def load_trained(run_dir: Path) -> Trained:
    """The run in ``run_dir`` at its checkpoint.pt (RunDirError naming the file if unusable)."""
    path = Path(run_dir) / rundir.CHECKPOINT
    ck = rundir.load_checkpoint(path)
    cfg = from_dict(upgrade_saved_config(ck["config"]))
    env = make_team_env(env_options(cfg), 1)
    info, can_continue = env.info, env.can_continue
    env.close()
    learner = Learner(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
    try:
        learner.load_state_dict(ck["learner"])
    except (KeyError, RuntimeError) as e:
        raise rundir.RunDirError(f"{path} does not fit its own config: {str(e).splitlines()[0][:160]}") from None
    return Trained(cfg, learner, int(ck["counters"]["t_env"]), info.episode_limit, can_continue)


def probe_seeds(n: int) -> EpisodeSeeds:
    """EpisodeSeeds of the n probe episodes."""
    i = np.arange(n)
    return EpisodeSeeds(PROBE_ENV_SEED + i, PROBE_OPPONENT_SEED + i, PROBE_STICKY_SEED + i)


def probe_env(run: Trained, n_episodes: int, extra_steps: int = 0):
    """The run's task as a test env (no sticky actions) of n episodes running ``extra_steps`` past the limit."""
    return make_team_env(env_options(run.cfg), n_episodes, horizon=run.episode_limit + extra_steps, train=False)


@torch.no_grad()
def probe_episodes(run: Trained, env, *, extra_steps: int = 0, restart_every: Optional[int] = None) -> Rollout:
    """env.n_envs greedy episodes of ``env`` (``probe_env``) from the probe seeds, continued
    ``extra_steps`` past the limit."""
    return collect(env, Controller(run.learner.agent, env.n_envs, run.cfg.backend), probe_seeds(env.n_envs),
                   extra_steps=extra_steps, restart_every=restart_every)
