"""The seeds of a run: every random stream is derived from (run seed, purpose, index...) only.

Each episode's streams (its world, its opponents, its sticky actions, its exploration) come from
its own index, so N episodes in lockstep equal N runs of one, and a resumed run continues exactly.
The replay buffer's sampling is one generator for the whole run (saved in the checkpoint).
"""
from __future__ import annotations

import numpy as np

from res_core.app.envs.base import EpisodeSeeds

__all__ = ["derive_seed", "train_episode_seeds", "eval_episode_seeds", "sample_generator"]

# Purposes (never renumber: they are what makes runs reproducible across versions).
SEED_TRAIN_ENV, SEED_TEST_ENV, SEED_EXPLORE, SEED_SAMPLE = 0, 1, 2, 3
SEED_OPPONENT, SEED_STICKY, SEED_TEST_OPPONENT, SEED_TEST_STICKY = 4, 5, 6, 7


def derive_seed(seed: int, purpose: int, *index: int) -> int:
    """A 31-bit seed that depends on (run seed, purpose, index...) only."""
    return int(np.random.SeedSequence([seed, purpose, *index]).generate_state(1, np.uint32)[0] >> 1)


def _seeds(seed: int, purpose: int, indices) -> np.ndarray:
    return np.array([derive_seed(seed, purpose, *i) for i in indices], np.int64)


def train_episode_seeds(seed: int, first_episode: int, n: int) -> tuple[EpisodeSeeds, np.ndarray]:
    """(EpisodeSeeds, explore seeds (n,)) of training episodes first_episode .. first_episode + n - 1."""
    idx = [(e,) for e in range(first_episode, first_episode + n)]
    env_seeds = EpisodeSeeds(_seeds(seed, SEED_TRAIN_ENV, idx), _seeds(seed, SEED_OPPONENT, idx), _seeds(seed, SEED_STICKY, idx))
    return env_seeds, _seeds(seed, SEED_EXPLORE, idx)


def eval_episode_seeds(seed: int, test_round: int, n: int) -> EpisodeSeeds:
    """EpisodeSeeds of the n greedy episodes of test round ``test_round`` (0-based)."""
    idx = [(test_round, i) for i in range(n)]
    return EpisodeSeeds(_seeds(seed, SEED_TEST_ENV, idx), _seeds(seed, SEED_TEST_OPPONENT, idx),
                        _seeds(seed, SEED_TEST_STICKY, idx))


def sample_generator(seed: int) -> np.random.Generator:
    """The replay buffer's sampling generator of a run."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, SEED_SAMPLE])))
