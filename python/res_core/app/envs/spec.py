"""Static interface sizes shared by every environment suite (mpe2 adapters and the paper tasks).

This module has no third-party imports beyond the standard library, so the paper suite
(:mod:`res_core.app.envs.paper`) can use :class:`EnvInfo` without importing mpe2.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EnvInfo"]


@dataclass(frozen=True)
class EnvInfo:
    """Static sizes of a team environment (PyMARL ``get_env_info``)."""

    n_agents: int  #: controlled agents (learners)
    n_actions: int  #: K, shared by all controlled agents
    obs_dim: int  #: per-agent observation length (max over the team, zero-padded)
    state_dim: int  #: sum of ALL agents' raw observation lengths
    episode_limit: int | None  #: 25; None = no limit (paper suite only: run past 25 steps)
