"""The environment suites: one table per name, and the one factory the training loop calls.

=============  ==================================================  =========================  ==========
suite          tasks                                               opponents (first: default)  continues
=============  ==================================================  =========================  ==========
paper          the RES authors' four particle tasks, native         maddpg, scripted, random   yes
mpe2           the same four on PettingZoo's mpe2 (1.1), and        scripted, random; none     no
               cooperative_navigation (simple_spread_v3)            for cooperative_navigation
pettingzoo     any ``ParallelEnv``: ``MODULE[:FACTORY]``            none (every agent learns)  no
smax           JaxMARL's SMAX maps (3m, 2s3z, ...), native          heuristic                  no
=============  ==================================================  =========================  ==========

Nothing here imports mpe2 or pettingzoo: the factories are imported when an env is built.
"""
from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from typing import Any, Optional

from res_core.app.envs.paper.actions import ACTION_ORDERS
from res_core.app.envs.paper.opponent_policies import PAPER_OPPONENT_NAMES
from res_core._core import SMAX_MAPS

__all__ = ["PARTICLE_TASKS", "SMAX_STATES", "SUITES", "Suite", "EnvOptions", "make_team_env", "env_label", "check_env_names"]

#: The four particle tasks of the paper, in the order the reports list them.
PARTICLE_TASKS: tuple[str, ...] = ("predator_prey", "physical_deception", "world", "covert_communication")
NO_OPPONENT = "none"
#: The smax suite's states: SMAX's world state on the scale of its observations ("smac", the
#: default) or as jaxmarl returns it ("world_state"); res_core.app.envs.smax.smac_scaled_state.
SMAX_STATES: tuple[str, ...] = ("smac", "world_state")


@dataclass(frozen=True)
class Suite:
    """One environment suite."""

    name: str
    tasks: Optional[tuple[str, ...]]  #: its task names; None: any importable PettingZoo module
    opponents: dict[str, tuple[str, ...]]  #: task -> opponent names, the default first ("*": every task)
    action_orders: tuple[str, ...]  #: the first is the default
    default_batch_size_run: int  #: episodes collected in lockstep unless batch_size_run says otherwise
    can_continue: bool  #: its episodes run past the limit (true_value's continuation)
    factory: str  #: "module:function" building its envs (imported on first use)
    masks_actions: bool = False  #: its envs may make actions unavailable (agents that leave, action masks)

    def opponent_names(self, task: str) -> tuple[str, ...]:
        return self.opponents.get(task, self.opponents.get("*", (NO_OPPONENT,)))


SUITES: dict[str, Suite] = {s.name: s for s in (
    Suite("paper", PARTICLE_TASKS, {"*": PAPER_OPPONENT_NAMES}, ACTION_ORDERS, 8, True,
          "res_core.app.envs.paper.team_env:make_paper_team_env"),
    Suite("mpe2", (*PARTICLE_TASKS, "cooperative_navigation"),
          {"*": ("scripted", "random"), "cooperative_navigation": (NO_OPPONENT,)}, ("by_role",), 1, False,
          "res_core.app.envs.mpe2:make_mpe2_team_env"),
    Suite("pettingzoo", None, {"*": (NO_OPPONENT,)}, ("by_role",), 1, False,
          "res_core.app.envs.pettingzoo:make_pettingzoo_team_env", masks_actions=True),
    Suite("smax", tuple(SMAX_MAPS), {"*": ("heuristic",)}, ("by_role",), 8, False,
          "res_core.app.envs.smax:make_smax_team_env", masks_actions=True),
)}


@dataclass(frozen=True)
class EnvOptions:
    """What a run asks of its environments (the TrainConfig fields an env reads)."""

    env_suite: str
    env: str
    opponent: str
    action_order: str = "by_role"
    sticky_prob: float = 0.0
    env_kwargs: str = "{}"  #: JSON object for a PettingZoo factory
    team_reward: str = "sum"  #: PettingZoo: how the agents' rewards make the team's
    episode_limit: Optional[int] = None  #: PettingZoo: the time limit (None: the env's max_cycles)
    reward_scale: float = 1.0  #: smax: the team reward is SMAX's ally reward times this
    smax_state: str = "smac"  #: smax: the state on its observations' scale ("smac") or jaxmarl's ("world_state")


def check_env_names(env_suite: str, env: str, opponent: Optional[str], action_order: str) -> list[str]:
    """Every problem with the names of a run's environment, as messages (empty: all valid)."""
    if env_suite not in SUITES:
        return [f"unknown env_suite {env_suite!r}; valid suites: {', '.join(SUITES)}"]
    suite = SUITES[env_suite]
    errs = []
    if suite.tasks is not None and env not in suite.tasks:
        errs.append(f"unknown env {env!r} for env_suite {env_suite!r}; valid envs: {', '.join(suite.tasks)}")
    elif suite.tasks is None and not re.fullmatch(r"[A-Za-z_][\w.]*(:[A-Za-z_]\w*)?", env or ""):
        errs.append(f"env {env!r}: expected a PettingZoo module path MODULE[:FACTORY], e.g. pettingzoo.sisl.pursuit_v6")
    valid = suite.opponent_names(env)
    if opponent is not None and opponent not in valid:
        errs.append(f"unknown opponent {opponent!r} for {env} on env_suite {env_suite!r}; valid opponents: {', '.join(valid)}")
    if action_order not in ACTION_ORDERS:
        errs.append(f"unknown action_order {action_order!r}; valid orders: {', '.join(ACTION_ORDERS)}")
    elif action_order not in suite.action_orders:
        errs.append(f"action_order {action_order!r} exists only on the paper suite ({env_suite} maps actions by role)")
    return errs


def env_label(env: str) -> str:
    """A file-name-safe short name of a task (a PettingZoo module path: its last part and factory)."""
    module, _, factory = env.partition(":")
    base = module.rsplit(".", 1)[-1]
    return f"{base}-{factory}" if factory else base


def make_team_env(options: EnvOptions, n_envs: int, *, horizon: Optional[int] = None, train: bool = True) -> Any:
    """The TeamVecEnv of ``options`` with ``n_envs`` episodes in lockstep.

    horizon: the most steps an episode may take (None: its episode limit; more than the limit only
    where the suite continues). train False: a test env (no sticky actions: test rounds measure
    the greedy policy on the task itself).
    """
    module, _, function = SUITES[options.env_suite].factory.partition(":")
    factory = getattr(importlib.import_module(module), function)
    return factory(options, n_envs, horizon=horizon, sticky_prob=options.sticky_prob if train else 0.0)
