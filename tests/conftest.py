"""Shared settings and helpers for the res_core operator-core test suite.

Hypothesis profiles:
  * ``ci`` (default): modest, derandomised, no deadline -- the suite must stay
    well under a minute on two cores.
  * ``dev``: random exploration with many more examples, for bug hunting:
    ``HYPOTHESIS_PROFILE=dev python -m pytest tests``.
"""

from __future__ import annotations

import inspect
import os
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, settings

sys.path.insert(0, os.path.dirname(__file__))

settings.register_profile(
    "ci",
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "dev",
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

BACKENDS = ["rust", "torch"]
DTYPES = [torch.float32, torch.float64]
# machine epsilon of each dtype, used by the oracle's rounding-error model
EPS = {torch.float32: 2.0**-23, torch.float64: 2.0**-52}
# the tolerances: |got - ref| <= RTOL * (1 + |ref|)
RTOL = {torch.float32: 1e-4, torch.float64: 1e-10}


def _has_backend_kw(fn) -> bool:
    try:
        return "backend" in inspect.signature(fn).parameters
    except (TypeError, ValueError):  # builtins without signature
        return False


def call(name, backend, *args, **kwargs):
    """Call ``res_core.<name>`` on the given backend.

    Functions with a ``backend`` keyword get it; for functions without one,
    backend "torch" means ``res_core.reference.<name>`` and "rust" means the
    public ``res_core.<name>``.
    """
    import res_core
    import res_core.reference

    fn = getattr(res_core, name)
    if _has_backend_kw(fn):
        return fn(*args, backend=backend, **kwargs)
    if backend == "torch":
        return getattr(res_core.reference, name)(*args, **kwargs)
    return fn(*args, **kwargs)


def to_np(t) -> np.ndarray:
    """float tensors -> float64 numpy, bool/int kept."""
    t = t.detach().cpu()
    if t.is_floating_point():
        return t.to(torch.float64).numpy()
    return t.numpy()


def noncontig(t: torch.Tensor) -> torch.Tensor:
    """Same values, non-contiguous storage (stride 2 in the last dim)."""
    big = torch.zeros(t.shape + (2,), dtype=t.dtype)
    big[..., 0] = t
    out = big[..., 0]
    assert t.dim() == 0 or not out.is_contiguous() or t.numel() <= 1
    return out


def random_avail(rng, shape, p=0.6):
    """bool (..., n, K) with at least one available action per agent."""
    av = rng.random(shape) < p
    pick = rng.integers(shape[-1], size=shape[:-1])
    empty = np.nonzero(~av.any(-1))
    av[empty + (pick[empty],)] = True
    return av


def make_problem(seed, lead, n, K, E, dtype, *, scale=1.0, ties=False,
                 avail=False, non_contiguous=False, double=True):
    """Random (agent_qs, target_agent_qs, mix, target_mix, avail) as torch
    tensors plus their float64 numpy images (for the oracle).

    Mixing weights w1, w2 are non-negative (QMIX monotonicity).  With ``ties``
    utilities are drawn from a few integers (many exact ties) and weights from
    {0, 0.5, 1, 2}.
    """
    import res_core

    rng = np.random.default_rng(seed)
    lead = tuple(lead)

    def qvals():
        if ties:
            x = rng.integers(-2, 3, size=lead + (n, K)).astype(np.float64)
        else:
            x = rng.standard_normal(lead + (n, K))
        return x * scale

    def weights():
        if ties:
            w1 = rng.choice([0.0, 0.5, 1.0, 2.0], size=lead + (n, E))
            w2 = rng.choice([0.5, 1.0, 2.0], size=lead + (E,))
        else:
            w1 = np.abs(rng.standard_normal(lead + (n, E)))
            w2 = np.abs(rng.standard_normal(lead + (E,)))
        b1 = rng.standard_normal(lead + (E,))
        b2 = rng.standard_normal(lead)
        return w1, b1, w2, b2

    q = qvals()
    tq = qvals() if double else q
    mix = weights()
    tmix = weights() if double else mix
    av = random_avail(rng, lead + (n, K)) if avail else None

    def T(x):
        t = torch.tensor(x, dtype=dtype)
        return noncontig(t) if non_contiguous else t

    tq_t = T(tq)
    q_t = T(q) if double else tq_t
    mix_t = res_core.QMixWeights(*(T(x) for x in mix))
    tmix_t = res_core.QMixWeights(*(T(x) for x in tmix)) if double else mix_t
    av_t = None
    if av is not None:
        av_t = torch.tensor(av)
        if non_contiguous:
            av_t = noncontig(av_t)
    # numpy images of the *rounded* inputs
    np_q = to_np(q_t)
    np_tq = to_np(tq_t)
    np_mix = tuple(to_np(x) for x in mix_t)
    np_tmix = tuple(to_np(x) for x in tmix_t)
    return dict(
        q=q_t, tq=tq_t, mix=mix_t, tmix=tmix_t, avail=av_t,
        np_q=np_q, np_tq=np_tq, np_mix=np_mix, np_tmix=np_tmix, np_avail=av,
    )


def assert_close(got, ref, dtype, extra=None, what=""):
    """|got - ref| <= RTOL[dtype] * (1 + |ref|) + extra, elementwise."""
    got = to_np(got)
    ref = np.asarray(ref, dtype=np.float64)
    assert got.shape == ref.shape, f"{what}: shape {got.shape} != {ref.shape}"
    tol = RTOL[dtype] * (1.0 + np.abs(ref))
    if extra is not None:
        tol = tol + np.asarray(extra)
    err = np.abs(got - ref)
    bad = ~(err <= tol)
    if bad.any():
        i = tuple(np.argwhere(bad)[0])
        raise AssertionError(
            f"{what}: {int(bad.sum())}/{bad.size} entries off; first at {i}: "
            f"got {got[i]!r}, oracle {ref[i]!r}, |err| {err[i]:.3e} > tol {tol[i]:.3e}"
        )


@pytest.fixture
def restore_threads():
    """Restore res_core's thread count after a test that changes it."""
    import res_core

    before = res_core.get_num_threads()
    yield before
    res_core.set_num_threads(before)
