"""Fixed opponent policies for the four multi-agent particle tasks.

The paper's released code plays against pre-trained MADDPG opponents that are
not distributed; this module replaces them with small hand-written policies
(``"scripted"``, the default) and a uniformly random policy (``"random"``).

Every policy is decentralised: it acts on the *raw mpe2 observation* of each
opponent agent only (never on hidden simulator state), and all of its
randomness comes from the ``numpy.random.Generator`` handed to
:meth:`OpponentPolicy.reset`, which :class:`res_core.app.envs.TeamEnv` derives from
the episode seed.

Movement actions follow mpe2's discrete convention::

    0 = no-op, 1 = -x (left), 2 = +x (right), 3 = -y (down), 4 = +y (up)

Scripted policies (see the module-level constants for the exact numbers):

* ``predator_prey`` -- :class:`FleeingPrey`: with probability
  ``PREY_FLEE_PROB`` the prey moves straight away from the nearest predator
  (steering back into the arena when it is close to the edge); otherwise it
  takes a uniformly random movement action.
* ``physical_deception`` -- :class:`GoalInferringAdversary`: the adversary does
  not observe which landmark is the goal, so it guesses that the goal is the
  landmark closest to any good agent and moves onto it.
* ``world`` -- :class:`ForagingEvaders`: each good agent flees the nearest
  *visible* adversary when one is within ``EVADER_DANGER_RADIUS``, otherwise it
  moves to the nearest food; with probability ``1 - EVADER_SCRIPTED_PROB`` it
  takes a uniformly random movement action instead.
* ``covert_communication`` -- :class:`PlaintextEve`: Eve assumes Alice sends
  the goal bit in the clear and reads Alice's symbol ``j`` as bit ``j mod 2``;
  before Alice has said anything she guesses uniformly among the two bits.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Mapping, Sequence

import numpy as np

__all__ = [
    "OPPONENT_NAMES",
    "MOVE_DIRECTIONS",
    "PREY_FLEE_PROB",
    "EVADER_SCRIPTED_PROB",
    "EVADER_DANGER_RADIUS",
    "ARENA_SOFT_EDGE",
    "OpponentPolicy",
    "RandomOpponent",
    "FleeingPrey",
    "GoalInferringAdversary",
    "ForagingEvaders",
    "PlaintextEve",
    "move_toward",
    "make_opponent",
]

OPPONENT_NAMES: tuple[str, ...] = ("scripted", "random")

#: (5, 2) float64 unit force direction of each discrete movement action.
MOVE_DIRECTIONS: np.ndarray = np.array(
    [[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]
)

#: Probability that the scripted prey flees (else it moves uniformly at random).
#: A prey that always flees is faster (max speed 1.3 vs 1.0) than the predators
#: and is almost never caught by a hand-written chasing team; see the README.
PREY_FLEE_PROB: float = 0.5
#: Probability that a world good agent follows its script (else random move).
EVADER_SCRIPTED_PROB: float = 0.5
#: A world good agent flees only adversaries closer than this.
EVADER_DANGER_RADIUS: float = 0.5
#: Beyond this |x| or |y| a scripted agent is pushed back toward the centre.
ARENA_SOFT_EDGE: float = 0.8


def move_toward(direction: np.ndarray) -> int:
    """Discrete movement action best aligned with ``direction``.

    Args:
        direction: (2,) float array, desired direction (need not be unit).

    Returns:
        The action in ``1..4`` maximising ``MOVE_DIRECTIONS[a] @ direction``,
        or ``0`` (no-op) when ``direction`` is (numerically) zero.
    """
    d = np.asarray(direction, dtype=np.float64)
    if float(np.abs(d).max()) < 1e-9:
        return 0
    return int(np.argmax(MOVE_DIRECTIONS[1:] @ d)) + 1


def _edge_push(pos: np.ndarray) -> np.ndarray:
    """(2,) push back toward the arena for a position beyond ARENA_SOFT_EDGE."""
    excess = np.abs(pos) - ARENA_SOFT_EDGE
    return -np.sign(pos) * np.clip(excess, 0.0, None) * 10.0


def _flee_direction(pos: np.ndarray, threats_rel: np.ndarray) -> np.ndarray:
    """(2,) unit direction away from the nearest threat plus the edge push.

    Args:
        pos: (2,) own absolute position.
        threats_rel: (m, 2) threat positions relative to the agent, m >= 1.
    """
    dists = np.linalg.norm(threats_rel, axis=1)
    nearest = threats_rel[int(np.argmin(dists))]
    away = -nearest / max(float(np.linalg.norm(nearest)), 1e-9)
    return away + _edge_push(pos)


class OpponentPolicy(ABC):
    """A fixed policy for all opponent agents of one task.

    Subclasses map each opponent's raw mpe2 observation to a raw mpe2 action.
    """

    def __init__(self, agent_names: Sequence[str], n_actions: Mapping[str, int]) -> None:
        """Args:
        agent_names: the opponent agents' mpe2 names, in env order.
        n_actions: size of each opponent's (Discrete) mpe2 action space.
        """
        self.agent_names: tuple[str, ...] = tuple(agent_names)
        self.n_actions: dict[str, int] = {a: int(n_actions[a]) for a in self.agent_names}
        self._rng: np.random.Generator = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode; all later randomness is drawn from ``rng``."""
        self._rng = rng

    @abstractmethod
    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, int]:
        """Actions for this step.

        Args:
            observations: opponent name -> (obs_dim_of_that_agent,) float32 raw
                mpe2 observation.

        Returns:
            opponent name -> int action in ``[0, n_actions[name])``.
        """


class RandomOpponent(OpponentPolicy):
    """Every opponent picks a uniformly random action of its own action space."""

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, int]:
        return {a: int(self._rng.integers(self.n_actions[a])) for a in self.agent_names}


class FleeingPrey(OpponentPolicy):
    """simple_tag prey: flee the nearest predator with prob ``flee_prob``.

    Prey observation (14,): ``[vel(2), pos(2), landmark_rel(2*2),
    predator_rel(3*2)]`` (there are no other good agents, so no velocities).
    When fleeing, the prey moves along the direction away from the nearest
    predator plus a push back toward the arena when ``|x|`` or ``|y|`` exceeds
    ``ARENA_SOFT_EDGE`` (simple_tag has no walls; a prey that ran off would
    never be caught). Otherwise it takes a uniformly random movement action.
    """

    def __init__(
        self,
        agent_names: Sequence[str],
        n_actions: Mapping[str, int],
        n_predators: int = 3,
        n_landmarks: int = 2,
        flee_prob: float = PREY_FLEE_PROB,
    ) -> None:
        super().__init__(agent_names, n_actions)
        self.n_predators = n_predators
        self.n_landmarks = n_landmarks
        self.flee_prob = flee_prob

    def flee_action(self, obs: np.ndarray) -> int:
        """The deterministic fleeing action for one (14,) prey observation."""
        pos = obs[2:4].astype(np.float64)
        start = 4 + 2 * self.n_landmarks
        preds = obs[start : start + 2 * self.n_predators].astype(np.float64).reshape(-1, 2)
        return move_toward(_flee_direction(pos, preds))

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, int]:
        out: dict[str, int] = {}
        for a in self.agent_names:
            if self._rng.random() < self.flee_prob:
                out[a] = self.flee_action(observations[a])
            else:
                out[a] = int(self._rng.integers(self.n_actions[a]))
        return out


class GoalInferringAdversary(OpponentPolicy):
    """simple_adversary adversary: go to the landmark nearest to a good agent.

    Adversary observation (8,): ``[landmark_rel(2*2), good_agent_rel(2*2)]``.
    It cannot see the goal, so it assumes the good agents head for it: the
    target is the landmark with the smallest distance to any good agent, and
    the adversary moves toward it (no-op once within ``stop_radius``). Good
    agents that cover both landmarks therefore fool it about half the time.
    Deterministic.
    """

    def __init__(
        self,
        agent_names: Sequence[str],
        n_actions: Mapping[str, int],
        n_landmarks: int = 2,
        stop_radius: float = 0.05,
    ) -> None:
        super().__init__(agent_names, n_actions)
        self.n_landmarks = n_landmarks
        self.stop_radius = stop_radius

    def target_landmark(self, obs: np.ndarray) -> int:
        """Index of the landmark this adversary believes is the goal."""
        lms = obs[: 2 * self.n_landmarks].astype(np.float64).reshape(-1, 2)
        goods = obs[2 * self.n_landmarks :].astype(np.float64).reshape(-1, 2)
        # distance between every landmark and every good agent, (L, G)
        d = np.linalg.norm(lms[:, None, :] - goods[None, :, :], axis=2)
        return int(np.argmin(d.min(axis=1)))

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, int]:
        out: dict[str, int] = {}
        for a in self.agent_names:
            obs = observations[a]
            rel = obs[2 * self.target_landmark(obs) :][:2].astype(np.float64)
            out[a] = 0 if float(np.linalg.norm(rel)) < self.stop_radius else move_toward(rel)
        return out


class ForagingEvaders(OpponentPolicy):
    """simple_world_comm good agents: flee close adversaries, else forage.

    Good-agent observation (28,) with the default world (1 obstacle, 2 food,
    2 forests, 4 adversaries, 2 good agents)::

        [vel(2), pos(2), obstacle_rel(2), food_rel(2*2), forest_rel(2*2),
         adversary_rel(4*2), other_good_rel(2), in_forest(2), other_good_vel(2)]

    Adversaries hidden by forests appear at relative position (0, 0) and are
    ignored. With prob ``scripted_prob``: if the nearest visible adversary is
    within ``danger_radius`` flee it (with the arena edge push), else move to
    the nearest food. Otherwise a uniformly random movement action.
    """

    def __init__(
        self,
        agent_names: Sequence[str],
        n_actions: Mapping[str, int],
        n_obstacles: int = 1,
        n_food: int = 2,
        n_forests: int = 2,
        n_adversaries: int = 4,
        scripted_prob: float = EVADER_SCRIPTED_PROB,
        danger_radius: float = EVADER_DANGER_RADIUS,
    ) -> None:
        super().__init__(agent_names, n_actions)
        self.food_slice = slice(4 + 2 * n_obstacles, 4 + 2 * (n_obstacles + n_food))
        adv_start = 4 + 2 * (n_obstacles + n_food + n_forests)
        self.adv_slice = slice(adv_start, adv_start + 2 * n_adversaries)
        self.scripted_prob = scripted_prob
        self.danger_radius = danger_radius

    def script_action(self, obs: np.ndarray) -> int:
        """The deterministic scripted action for one (28,) good-agent obs."""
        pos = obs[2:4].astype(np.float64)
        advs = obs[self.adv_slice].astype(np.float64).reshape(-1, 2)
        visible = advs[np.abs(advs).sum(axis=1) > 0.0]
        if len(visible) > 0:
            dists = np.linalg.norm(visible, axis=1)
            if float(dists.min()) < self.danger_radius:
                return move_toward(_flee_direction(pos, visible))
        food = obs[self.food_slice].astype(np.float64).reshape(-1, 2)
        nearest = food[int(np.argmin(np.linalg.norm(food, axis=1)))]
        return move_toward(nearest + _edge_push(pos))

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, int]:
        out: dict[str, int] = {}
        for a in self.agent_names:
            if self._rng.random() < self.scripted_prob:
                out[a] = self.script_action(observations[a])
            else:
                out[a] = int(self._rng.integers(self.n_actions[a]))
        return out


class PlaintextEve(OpponentPolicy):
    """simple_crypto Eve: decode Alice's symbol as if it were unencrypted.

    Eve's observation (4,) is Alice's last utterance (one-hot over 4 symbols,
    all zeros before Alice's first message). Eve says bit ``j mod 2`` for
    symbol ``j``; with no message yet she guesses uniformly in ``{0, 1}``
    (the goal is always symbol 0 or 1). A team that encrypts with the key
    (e.g. Alice says ``goal XOR key``) fools her half the time.
    """

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, int]:
        out: dict[str, int] = {}
        for a in self.agent_names:
            comm = observations[a]
            if float(np.abs(comm).max()) == 0.0:
                out[a] = int(self._rng.integers(2))
            else:
                out[a] = int(np.argmax(comm)) % 2
        return out


_SCRIPTED: dict[str, type[OpponentPolicy]] = {
    "predator_prey": FleeingPrey,
    "physical_deception": GoalInferringAdversary,
    "world": ForagingEvaders,
    "covert_communication": PlaintextEve,
}


def make_opponent(
    env_name: str, opponent: str, agent_names: Sequence[str], n_actions: Mapping[str, int]
) -> OpponentPolicy:
    """Build the opponent policy ``opponent`` for task ``env_name``.

    Args:
        env_name: one of ``res_core.app.envs.ENV_NAMES``.
        opponent: one of ``OPPONENT_NAMES``.
        agent_names: the opponent agents' mpe2 names.
        n_actions: mpe2 action-space size of each opponent agent.

    Raises:
        ValueError: unknown ``opponent`` or ``env_name`` (message lists the valid names).
    """
    if opponent not in OPPONENT_NAMES:
        raise ValueError(
            f"unknown opponent {opponent!r}; valid opponents: {', '.join(OPPONENT_NAMES)}"
        )
    if env_name not in _SCRIPTED:
        raise ValueError(
            f"unknown environment {env_name!r}; valid environments: {', '.join(_SCRIPTED)}"
        )
    if opponent == "random":
        return RandomOpponent(agent_names, n_actions)
    return _SCRIPTED[env_name](agent_names, n_actions)
