"""The paper suite's opponents: the published MADDPG networks against the reference data recorded
with the authors' code (both action orders), Eve's constant output, the random and scripted
policies on hand-built observations, the shipped license files, and bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from res_core.app.envs.paper import PaperVecEnv, get_task, load_opponents, make_paper_opponent
from res_core.app.envs.paper.opponent_policies import OPPONENT_DATA_DIR, PAPER_TASKS

DATA = Path(__file__).resolve().parent / "data" / "paper_mpe"
SETS = [(task, f"{PAPER_TASKS[task]}_opponent.npz") for task in PAPER_TASKS] + [
    ("physical_deception", "simple_adversary_opponent_byrole.npz"),
    ("covert_communication", "simple_crypto_opponent_byrole.npz"),
]


@pytest.mark.parametrize("task,fname", SETS)
def test_maddpg_logits_and_actions_match_the_authors_networks(task, fname):
    """opp_logits / opp_actions were computed by the authors' own loader (one sample at a time)."""
    z = np.load(DATA / fname)
    opp = load_opponents(task)
    assert list(z["opp_param_idx"]) == list(get_task(task).opponent_world_idx) == list(z["opponent_world_idx"])
    logits = opp.logits(z["opp_obs"])  # (E, T, nO, K)
    assert logits.dtype == np.float32 and logits.shape == z["opp_logits"].shape
    np.testing.assert_allclose(logits, z["opp_logits"], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(opp.act(z["opp_obs"]), z["opp_actions"])
    # torch in, torch out; any leading shape
    flat = torch.from_numpy(z["opp_obs"].reshape(-1, *z["opp_obs"].shape[2:]))  # (E*T, nO, dO)
    np.testing.assert_array_equal(opp.logits(flat).numpy(), logits.reshape(-1, *logits.shape[2:]))
    np.testing.assert_array_equal(opp.act(z["opp_obs"][0, 0]), z["opp_actions"][0, 0])


@pytest.mark.parametrize("task,fname", SETS)
def test_opponents_in_the_env_reproduce_the_recorded_episodes(task, fname):
    """Step PaperVecEnv with the recorded learner actions, the opponents acting on the env's own obs
    and world_actions placing them in the set's action order: the opponent inputs, actions and the
    team rewards are the recorded ones."""
    from res_core.app.envs.paper import world_actions
    z = np.load(DATA / fname)
    order = "authors" if str(z["mode"]) == "opp_authors" else "by_role"
    E, T = z["learner_actions"].shape[:2]
    env, opp = PaperVecEnv(task, E), load_opponents(task)
    env.reset(z["seeds"])
    for t in range(T):
        world_obs = env.world_obs()
        opp_obs = np.stack([world_obs[j] for j in env.opponent_world_idx], axis=1).astype(np.float32)  # (E, nO, dO)
        np.testing.assert_array_equal(opp_obs, z["opp_obs"][:, t])
        acts = opp.act(opp_obs)  # (E, nO)
        np.testing.assert_array_equal(acts, z["opp_actions"][:, t])
        wa = world_actions(task, z["learner_actions"][:, t], acts, action_order=order)
        np.testing.assert_array_equal(wa, z["actions"][:, t])
        team_reward, _, _ = env.step_world(wa)
        np.testing.assert_allclose(team_reward, z["team_reward"][:, t], rtol=0, atol=1e-9)


def test_eve_always_says_symbol_1():
    """Spec 5.5: for every possible input (silence or a one-hot) Eve's logits are fc3.bias."""
    eve = load_opponents("covert_communication")
    inputs = np.vstack([np.zeros(4), np.eye(4)]).astype(np.float32)[:, None, :]  # (5, 1, 4)
    np.testing.assert_array_equal(eve.act(inputs), np.ones((5, 1), np.int64))
    bias = torch.load(OPPONENT_DATA_DIR / "simple_crypto_maddpg_episode_10000.pt", map_location="cpu",
                      weights_only=True)["agent_params"][0]["policy"]["fc3.bias"].numpy()
    np.testing.assert_allclose(eve.logits(inputs)[:, 0], np.tile(bias, (5, 1)), atol=1e-6)
    np.testing.assert_allclose(bias, [-1.9604, 3.5025, -1.2841, -0.7431], atol=1e-4)


def test_license_and_notice_ship_with_the_weights():
    names = {p.name for p in OPPONENT_DATA_DIR.iterdir()}
    assert {"LICENSE", "NOTICE"} <= names and {f"{s}_maddpg_episode_10000.pt" for s in PAPER_TASKS.values()} <= names
    assert "Apache License" in (OPPONENT_DATA_DIR / "LICENSE").read_text()
    assert "ling-pan/RES" in (OPPONENT_DATA_DIR / "NOTICE").read_text()


def test_maddpg_bad_input():
    opp = load_opponents("predator_prey")
    with pytest.raises(ValueError, match=r"unknown task 'tag'.*predator_prey"):
        load_opponents("tag")
    with pytest.raises(ValueError, match=r"obs must have shape \(\.\.\., 1, 14\).*got \(4, 1, 16\)"):
        opp.logits(np.zeros((4, 1, 16), np.float32))
    with pytest.raises(ValueError, match="obs must have shape"):
        opp.act(np.zeros((14,), np.float32))
    with pytest.raises(TypeError, match="obs must be float32.*float64"):
        opp.logits(np.zeros((4, 1, 14)))
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        opp.logits([[0.0] * 14])
    with pytest.raises(ValueError, match=r"unknown opponent 'mappo'.*maddpg, scripted, random"):
        make_paper_opponent("world", "mappo")


def test_random_opponents_per_episode_streams():
    """Uniform over [0, K); an episode's actions depend on its own stream seed only (not on the other
    episodes in the batch, nor on how many steps were drawn)."""
    opp = make_paper_opponent("world", "random")
    obs = np.zeros((3, 2, 32), np.float32)
    opp.reset(np.array([7, 8, 9]), n_steps=25)
    batch = np.stack([opp.act(obs, t) for t in range(25)], axis=1)  # (3, 25, 2)
    alone = make_paper_opponent("world", "random")
    alone.reset(np.array([8]), n_steps=40)
    single = np.stack([alone.act(obs[:1], t) for t in range(25)], axis=1)  # (1, 25, 2)
    np.testing.assert_array_equal(batch[1:2], single)
    assert not np.array_equal(batch[0], batch[1])
    big = make_paper_opponent("covert_communication", "random")
    big.reset(np.arange(4000), n_steps=1)
    counts = np.bincount(big.act(np.zeros((4000, 1, 4), np.float32), 0).ravel(), minlength=4)
    assert counts.sum() == 4000 and (np.abs(counts - 1000) < 4 * np.sqrt(1000 * 0.75)).all()  # 4 sigma
    with pytest.raises(ValueError, match="t=25"):
        opp.act(obs, 25)


def test_scripted_opponents_on_hand_built_observations():
    """Fork encoding 1 +x, 2 -x, 3 +y, 4 -y (the reverse of mpe2's)."""
    # physical deception adversary: landmark 1 at (-0.3, 0) is next to good agent 1 -> go -x (2);
    # landmark 0 at (0, 0.02) is within the stop radius and nearest to a good agent -> no-op (0).
    adv = make_paper_opponent("physical_deception", "scripted")
    obs = np.array([[[0.5, 0.0, -0.3, 0.0, -0.35, 0.0, 0.9, 0.9]],
                    [[0.0, 0.02, 0.7, 0.7, 0.05, 0.05, -0.9, 0.4]],
                    [[0.0, 0.6, 0.5, 0.5, 0.1, 0.8, -0.5, -0.5]]], np.float32)  # (3, 1, 8)
    adv.reset(np.arange(3), n_steps=1)
    np.testing.assert_array_equal(adv.act(obs, 0)[:, 0], [2, 0, 3])
    # crypto Eve: Alice's symbol j -> bit j mod 2; silence -> a random bit
    eve = make_paper_opponent("covert_communication", "scripted")
    comm = np.vstack([np.eye(4), np.zeros((200, 4))]).astype(np.float32)[:, None, :]  # (204, 1, 4)
    eve.reset(np.arange(204), n_steps=1)
    acts = eve.act(comm, 0)[:, 0]
    np.testing.assert_array_equal(acts[:4], [0, 1, 0, 1])
    assert set(acts[4:]) == {0, 1}
    # tag prey at the centre, nearest predator at +x (0.1, 0.02) -> flee -x (action 2) when it flees
    prey = make_paper_opponent("predator_prey", "scripted")
    o = np.zeros((2000, 1, 14), np.float32)
    o[:, 0, 8:14] = [0.1, 0.02, 0.0, 0.9, -0.5, -0.8]
    prey.reset(np.arange(2000), n_steps=1)
    a = prey.act(o, 0)[:, 0]
    flee_share = np.mean(a == 2)  # fled (prob 0.5) or picked 2 at random (prob 0.5 / 5)
    assert abs(flee_share - 0.6) < 4 * np.sqrt(0.24 / 2000)
    # world prey: a predator at (0, -0.2) is within 0.5 -> flee +y (3); none near -> nearest food (-0.3, 0) -> 2
    evader = make_paper_opponent("world", "scripted")
    w = np.zeros((2000, 2, 32), np.float32)
    w[:, :, 6:10] = [-0.3, 0.0, 0.6, 0.6]
    w[:, 0, 14:22] = [0.0, -0.2, 0.9, 0.9, -0.9, 0.9, 0.9, -0.9]
    w[:, 1, 14:22] = [0.9, 0.9, -0.9, 0.9, 0.9, -0.9, -0.9, -0.9]
    evader.reset(np.arange(2000), n_steps=1)
    a = evader.act(w, 0)  # (2000, 2)
    assert abs(np.mean(a[:, 0] == 3) - 0.6) < 4 * np.sqrt(0.24 / 2000)
    assert abs(np.mean(a[:, 1] == 2) - 0.6) < 4 * np.sqrt(0.24 / 2000)


@pytest.mark.parametrize("name", ["maddpg", "scripted", "random"])
def test_non_finite_opponent_observations_are_refused(name):
    """An argmax over NaN logits (or a script over NaN positions) would silently pick action 0."""
    opp = make_paper_opponent("predator_prey", name)
    opp.reset(np.arange(2), 25)
    obs = np.zeros((2, 1, 14), np.float32)
    obs[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="obs: the predator_prey opponents' observations hold NaN or inf"):
        opp.act(obs, 0)
    obs[1, 0, 3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        opp.act(obs, 0)
