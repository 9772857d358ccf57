"""Joint action assembly: learner and opponent actions -> world order (spec §6)."""

from __future__ import annotations

import numpy as np

from res_core.app.envs.paper.tasks import get_task
from res_core.app.envs.paper.vec_env import check_actions

__all__ = ["ACTION_ORDERS", "world_actions"]

#: ``by_role``: every agent is driven by its own policy; ``authors``: the published runner's
#: ``concat(learners, opponents)`` applied to world agents 0..Na−1 (§6).
ACTION_ORDERS: tuple[str, ...] = ("by_role", "authors")


def world_actions(
    task: str,
    learner_actions: np.ndarray,
    opponent_actions: np.ndarray,
    action_order: str = "by_role",
) -> np.ndarray:
    """The (N, Na) int64 world-order action vector fed to :meth:`PaperVecEnv.step_world` (§6).

    Args:
        task: our task name.
        learner_actions: (N, nL) integer; slot k is the action chosen from the observation of
            world agent ``learner_world_idx[k]``.
        opponent_actions: (N, nO) integer; slot k is opponent ``opponent_world_idx[k]``'s action.
        action_order: ``"by_role"``: ``A[:, learner_world_idx] = learner_actions`` and
            ``A[:, opponent_world_idx] = opponent_actions``. ``"authors"``:
            ``A = concat(learner_actions, opponent_actions)`` -- identical for predator_prey and
            world; in physical_deception and covert_communication it hands the adversary / Eve to
            learner slot 0 and good agent 2 / Alice to the opponent.

    Raises:
        ValueError/TypeError naming the argument: unknown task or order, wrong shapes or dtypes,
        action indices outside [0, K).
    """
    spec = get_task(task)
    if action_order not in ACTION_ORDERS:
        raise ValueError(
            f"action_order: unknown order {action_order!r}; valid orders: {', '.join(ACTION_ORDERS)}"
        )
    la = np.asarray(learner_actions)
    if la.ndim != 2:
        raise ValueError(f"learner_actions: expected shape (N, {spec.learner_world_idx.size}), got {la.shape}")
    n = la.shape[0]
    la = check_actions(la, "learner_actions", (n, spec.learner_world_idx.size), spec.n_actions)
    oa = check_actions(opponent_actions, "opponent_actions", (n, spec.opponent_world_idx.size),
                       spec.n_actions)
    if action_order == "authors":
        return np.concatenate([la, oa], axis=1)  # (N, Na)
    out = np.empty((n, spec.n_agents_world), dtype=np.int64)  # (N, Na)
    out[:, spec.learner_world_idx] = la
    out[:, spec.opponent_world_idx] = oa
    return out
