"""The Rust kernels in a fork()ed child after the parent has used the thread pool.

fork() copies only the calling thread: the parent's pool workers do not exist in the child, so
a job shared with them (>= 1024 states) waited forever before the bindings rebuilt the pool in
the child (a pthread_atfork handler). PyMARL's parallel runner and multiprocessing on Linux
fork by default. Each child is joined with a generous timeout and killed if it is still
running, so a regression fails instead of hanging the suite (a hang detector, not a timing).

The children make no tensors of their own: they use the parent's (fork shares them) and only
call the Rust kernels. torch's own CPU kernels may hang in a child forked after they ran
multi-threaded (GNU OpenMP is not fork-safe), which is torch's behaviour, not res_core's.
"""

from __future__ import annotations

import multiprocessing as mp
import os

import pytest
import torch

import res_core
from conftest import assert_close, make_problem

# a batch the bindings share between threads (2560 states: 40 tasks of 64, above the 16 tasks
# below which a job stays on the calling thread)
LEAD = (64, 40)
HANG_SECONDS = int(os.environ.get("RES_CORE_FORK_TEST_TIMEOUT", "120"))

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork() on this platform")


def _problem(dtype):
    return make_problem(7, LEAD, 3, 5, 8, dtype, avail=True)


def _rust_target(pr):
    return res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 0.5, avail_actions=pr["avail"],
                                         backend="rust")


def _child(pr, threads_after, queue):
    """In the child: the target, the inherited thread count, then the target again after
    set_num_threads(threads_after) (a second rebuild, of the child's own pool)."""
    values, greedy = _rust_target(pr)
    inherited = res_core.get_num_threads()
    res_core.set_num_threads(threads_after)
    again, _ = _rust_target(pr)
    queue.put((values.tolist(), greedy.tolist(), inherited, again.tolist()))


def _run_forked(*args):
    """Runs `_child(*args, queue)` in a forked process; its payload, or a failure on a hang."""
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_child, args=(*args, queue))
    child.start()
    try:
        # read before join: a child blocks on exit until its queued payload is read
        return queue.get(timeout=HANG_SECONDS)
    except Exception:
        pytest.fail(f"the forked child gave no result in {HANG_SECONDS} s (exit code {child.exitcode}): "
                    "the kernels hang after fork()")
    finally:
        child.join(10)
        if child.is_alive():
            child.kill()
            child.join()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forked_child_computes_what_the_parent_computes(dtype, restore_threads):
    res_core.set_num_threads(2)
    pr = _problem(dtype)
    parent_values, parent_greedy = _rust_target(pr)  # starts the pool's workers in the parent
    # the torch reference as the independent check of the parent's values
    ref_values, ref_greedy = res_core.qmix_subspace_target(pr["q"], pr["tq"], pr["mix"], pr["tmix"], 0.5,
                                                           avail_actions=pr["avail"], backend="torch")
    assert_close(parent_values, ref_values.to(torch.float64).numpy(), dtype, what="parent vs torch")
    assert torch.equal(parent_greedy, ref_greedy)

    values, greedy, inherited, again = _run_forked(pr, 1)
    values = torch.tensor(values, dtype=dtype)
    # the kernels give the same bits on any thread count, so the child's are the parent's
    assert torch.equal(values, parent_values)
    assert torch.equal(torch.tensor(greedy), parent_greedy)
    assert inherited == 2, "the child keeps the parent's thread count"
    assert torch.equal(torch.tensor(again, dtype=dtype), parent_values)


def test_parent_pool_still_works_after_fork(restore_threads):
    res_core.set_num_threads(2)
    pr = _problem(torch.float32)
    before, _ = _rust_target(pr)
    _run_forked(pr, 2)
    after, _ = _rust_target(pr)  # the parent's pool is the one it had: its workers are alive
    assert torch.equal(before, after)
    assert res_core.get_num_threads() == 2
