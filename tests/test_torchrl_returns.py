"""res_core.torchrl.EpisodeReturns against a whole-stream computation: each env's stream of
frames, with episode ends at random steps, is cut into batches at random points; every
transition of an ended episode comes out once, in the call holding its episode's end, with the
return the whole stream gives; a checkpoint of the pending state resumes exactly."""
from __future__ import annotations

import io

import pytest
import torch

pytest.importorskip("torchrl")
from tensordict import TensorDict  # noqa: E402

from res_core.torchrl import EpisodeReturns, sequence_returns  # noqa: E402

GAMMA = 0.9


def _stream(n_envs, length, seed):
    g = torch.Generator().manual_seed(seed)
    reward = torch.randn(n_envs, length, 1, generator=g, dtype=torch.float64)
    done = torch.rand(n_envs, length, 1, generator=g) < 0.15
    done[1, :] = False  # one env whose episode never ends
    done[1, 5] = True
    ids = torch.arange(n_envs * length).reshape(n_envs, length)
    return TensorDict({"id": ids, "next": TensorDict({"reward": reward, "done": done}, [n_envs, length])}, [n_envs, length])


def _whole_stream_returns(stream):
    """Per env, a plain loop from the stream's end: {id: (R_t, index of the step ending its episode)}
    for every transition whose episode ended within the stream."""
    out = {}
    n_envs, length = stream.batch_size
    for e in range(n_envs):
        ret, end = None, None
        for t in reversed(range(length)):
            r, d = float(stream["next", "reward"][e, t]), bool(stream["next", "done"][e, t])
            if d:
                ret, end = r, t
            elif ret is not None:
                ret = r + GAMMA * ret
            if ret is not None:
                out[int(stream["id"][e, t])] = (ret, end)
    return out


def _cuts(length, seed):
    g = torch.Generator().manual_seed(seed)
    inner = torch.randperm(length - 1, generator=g)[:7].add(1).sort().values.tolist()
    return [0, *inner, length]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_released_returns_equal_the_whole_stream(seed):
    stream = _stream(4, 60, seed)
    want = _whole_stream_returns(stream)
    cuts = _cuts(60, seed)
    returns = EpisodeReturns(GAMMA)
    got = {}
    for a, b in zip(cuts[:-1], cuts[1:]):
        out = returns(stream[:, a:b])
        for i, r in zip(out["id"].tolist(), out["discounted_return"].reshape(-1).tolist()):
            assert i not in got, f"transition {i} released twice"
            env, t = divmod(i, 60)
            assert a <= want[i][1] < b, f"transition {i} released in batch [{a}, {b}), its episode ends at {want[i][1]}"
            got[i] = r
    assert got.keys() == want.keys()
    for i in want:
        assert got[i] == pytest.approx(want[i][0], rel=1e-12, abs=1e-12)
    assert returns.n_pending == 4 * 60 - len(want)  # the running episodes, nothing else


def test_a_checkpoint_of_the_pending_state_resumes_exactly():
    stream = _stream(3, 40, 5)
    cuts = _cuts(40, 5)
    whole = EpisodeReturns(GAMMA)
    split = EpisodeReturns(GAMMA)
    for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        if k == 3:  # save to bytes, then a fresh object resumes from what torch.load(weights_only=True) reads
            assert split.n_pending > 0
            blob = io.BytesIO()
            torch.save(split.state_dict(), blob)
            blob.seek(0)
            split = EpisodeReturns(GAMMA)
            split.load_state_dict(torch.load(blob, weights_only=True))
        one, two = whole(stream[:, a:b]), split(stream[:, a:b])
        assert one["id"].tolist() == two["id"].tolist()
        torch.testing.assert_close(one["discounted_return"], two["discounted_return"], rtol=0, atol=0)


def test_truncate_running_ends_the_running_episodes_at_the_cut():
    """After truncate_running at a cut, every release is the whole stream's with done set at the
    cut's last step where an episode was running there (a truncation), and the pending
    transitions come out in the next call."""
    stream = _stream(4, 30, 3)
    running = ~stream["next", "done"][:, 11, 0]  # (n_envs,) an episode runs across the cut
    assert bool(running.any())
    cut = stream.clone()
    cut["next", "done"][running, 11] = True
    want = _whole_stream_returns(cut)
    returns = EpisodeReturns(GAMMA)
    out = returns(stream[:, :12])
    got = dict(zip(out["id"].tolist(), out["discounted_return"].reshape(-1).tolist()))
    pending = returns.n_pending
    assert returns.truncate_running() == pending > 0
    out = returns(stream[:, 12:20])
    assert {int(i) for i in stream["id"][:, :12].reshape(-1)} <= got.keys() | set(out["id"].tolist())
    got.update(zip(out["id"].tolist(), out["discounted_return"].reshape(-1).tolist()))
    out = returns(stream[:, 20:])
    got.update(zip(out["id"].tolist(), out["discounted_return"].reshape(-1).tolist()))
    assert got.keys() == want.keys()
    for i in want:
        assert got[i] == pytest.approx(want[i][0], rel=1e-12, abs=1e-12), i


@pytest.mark.parametrize("seed", [0, 1])
def test_sequence_returns_know_exactly_the_episodes_that_end_in_the_row(seed):
    """Rows of T frames cut from the stream: R_t is the whole stream's wherever the row holds the
    end of t's episode (known), and unknown (0) for an episode running at the row's end."""
    t_len = 7
    stream = _stream(4, t_len * 6, seed)
    want = _whole_stream_returns(stream)
    for k in range(6):
        rows = sequence_returns(stream[:, k * t_len:(k + 1) * t_len].clone(), GAMMA)
        for i, r, known in zip(rows["id"].reshape(-1).tolist(), rows["discounted_return"].reshape(-1).tolist(),
                               rows["discounted_return_known"].reshape(-1).tolist()):
            ends_here = i in want and want[i][1] // t_len == k
            assert known == ends_here, i
            assert r == (pytest.approx(want[i][0], rel=1e-12, abs=1e-12) if known else 0.0)
    with pytest.raises(ValueError, match="frames"):
        sequence_returns(stream[0], GAMMA)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="gamma"):
        EpisodeReturns(1.5)
    returns = EpisodeReturns(GAMMA)
    with pytest.raises(ValueError, match="frames"):
        returns(_stream(3, 10, 0)[0])
    returns(_stream(3, 10, 0))
    with pytest.raises(ValueError, match="frames: 2 envs"):
        returns(_stream(2, 10, 0))
