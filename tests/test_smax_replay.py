"""The replay contract of the native SMAX suite: ``res_core.app.envs.smax.replay(map, seed,
actions)`` equals jaxmarl 0.2.0's episode (HeuristicEnemySMAX, jax 0.10.2), recorded by
tools/record_smax.py into tests/data/smax/: discrete values (avail, alive, done, won, the number of
steps) equal, floats to 1e-4, at every step of every episode; no jaxmarl needed here. The
kernel follows XLA's float32 operations (rust/kernels/src/smax.rs), so on the recorded episodes
the floats are in fact equal bit for bit, which is tested too."""
import json
from pathlib import Path

import numpy as np
import pytest

from res_core.app.envs.smax import MAPS, replay

DATA = Path(__file__).parent / "data" / "smax"
EPISODES = sorted(p for p in DATA.glob("*.npz") if p.name != "jax_random.npz")
FLOATS = ("obs", "world_state", "unit_positions", "unit_health", "unit_weapon_cooldowns", "reward")
DISCRETE = ("avail", "unit_alive", "done")


@pytest.fixture(scope="module", params=EPISODES, ids=[p.stem for p in EPISODES])
def episode(request):
    ref = dict(np.load(request.param))
    return ref, replay(str(ref["map"]), int(ref["seed"]), ref["actions"])


def test_every_map_and_ending_is_recorded():
    eps = [np.load(p) for p in EPISODES]
    assert {str(e["map"]) for e in eps} == set(MAPS)
    for m in MAPS:
        assert {"random", "attack"} <= {str(e["policy"]) for e in eps if str(e["map"]) == m}, m
    endings = {str(e["ending"]) for e in eps}
    assert {"won", "lost", "time_limit"} <= {e.split("+")[0] for e in endings}
    assert any(e.endswith("+wall") for e in endings)
    versions = json.loads(str(eps[0]["versions"]))
    assert versions["jaxmarl"] == "0.2.0" and versions["jax"].startswith("0.10.")


def test_the_episode_is_jaxmarls(episode):
    ref, out = episode
    assert out["done"].shape == ref["done"].shape, "the episode ends on the same step"
    for name in DISCRETE:
        np.testing.assert_array_equal(out[name], ref[name], err_msg=name)
    assert out["won"] == bool(ref["won"])
    for name in FLOATS:
        assert out[name].shape == ref[name].shape, name
        np.testing.assert_allclose(out[name], ref[name], rtol=0, atol=1e-4, err_msg=name)


def test_the_episode_is_jaxmarls_bit_for_bit(episode):
    """Every float equal, not only to 1e-4: XLA's operations, fused multiply-adds included."""
    ref, out = episode
    for name in FLOATS:
        np.testing.assert_array_equal(out[name], ref[name], err_msg=name)


def test_the_time_limit_is_step_101():
    eps = [np.load(p) for p in EPISODES]
    limited = [e for e in eps if str(e["ending"]).startswith("time_limit")]
    assert limited and all(len(e["done"]) == 101 for e in limited)


def test_replay_rejects_bad_input():
    acts = np.zeros((3, 3), np.int64)
    with pytest.raises(ValueError, match="map_name: unknown SMAX map 'MMM2'; valid maps: 3m"):
        replay("MMM2", 0, acts)
    with pytest.raises(ValueError, match=r"actions: expected shape \(T>=1, n_allies=3\)"):
        replay("3m", 0, np.zeros((3, 4), np.int64))
    with pytest.raises(ValueError, match=r"actions: action indices must be in \[0, 8\), got 8"):
        replay("3m", 0, np.full((2, 3), 8))
    with pytest.raises(ValueError, match="seed"):
        replay("3m", -1, acts)
    with pytest.raises(ValueError, match="action 5 of agent 0 in env 0 is not available"):
        replay("3m", 0, np.full((2, 3), 5), check_avail=True)
