"""The random-team baseline: its returns are what the env gives for its recorded actions (checked
through the independent replay path), its opponents act as the published networks do on those
episodes, and its team is uniform."""
from __future__ import annotations

import numpy as np
import pytest

from res_core.app.envs.paper import get_task, load_opponents, random_team_episodes, replay

TASKS = ["predator_prey", "physical_deception", "world", "covert_communication"]


@pytest.mark.parametrize("task", TASKS)
def test_returns_are_the_replayed_team_rewards_and_the_opponents_are_maddpg(task):
    seeds = np.arange(40, 52)
    ep = random_team_episodes(task, seeds)
    rep = replay(task, seeds, ep.world_actions)
    np.testing.assert_allclose(ep.returns, rep["team_reward"].sum(axis=1), rtol=0, atol=1e-9)
    spec = get_task(task)
    opp = load_opponents(task)
    states = np.concatenate([rep["init_state"][:, None], rep["state"][:, :-1]], axis=1)  # (E, T, S): s_t before step t
    for k, j in enumerate(spec.opponent_world_idx):
        lo, hi = spec.obs_slices[j]
        obs = states[..., lo:hi].astype(np.float32)[:, :, None, :]  # (E, T, 1, dO)
        want = opp.act(np.concatenate([obs] * len(spec.opponent_world_idx), axis=2))[..., k]  # (E, T)
        np.testing.assert_array_equal(ep.world_actions[..., j], want)


def test_team_actions_are_uniform_and_seeded():
    ep = random_team_episodes("predator_prey", np.arange(400))
    team = ep.world_actions[..., :3].ravel()  # predators 0..2
    counts = np.bincount(team, minlength=5)
    expected = team.size / 5
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))  # 5 sigma
    again = random_team_episodes("predator_prey", np.arange(400))
    np.testing.assert_array_equal(ep.world_actions, again.world_actions)
    mean, se = ep.summary()
    assert se > 0 and np.isfinite(mean)


def test_bad_seeds():
    with pytest.raises(ValueError, match="seeds"):
        random_team_episodes("predator_prey", np.zeros((2, 2), np.int64))
    with pytest.raises(ValueError, match="seeds"):
        random_team_episodes("predator_prey", np.array([0.5]))
