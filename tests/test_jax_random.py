"""jax.random's partitionable threefry streams in the kernels (rust/kernels/src/jax_random.rs)
against draws recorded from jax 0.10.2 itself (tests/data/smax/jax_random.npz, written by
tools/record_smax.py): keys, splits, bits and uniforms bit for bit, choices equal."""
import json
from pathlib import Path

import numpy as np
import pytest

from res_core import _core

DATA = Path(__file__).parent / "data" / "smax" / "jax_random.npz"


@pytest.fixture(scope="module")
def ref():
    return np.load(DATA)


def test_recorded_with_partitionable_threefry(ref):
    versions = json.loads(str(ref["versions"]))
    assert versions["jax_threefry_partitionable"] is True
    assert versions["jax"].startswith("0.10.")


def test_keys_splits_and_bits_are_bit_identical(ref):
    for i, seed in enumerate(ref["seeds"]):
        key = _core.jax_prng_key(int(seed))
        np.testing.assert_array_equal(key, ref["keys"][i])
        np.testing.assert_array_equal(_core.jax_split(key, 5), ref["split5"][i])
        np.testing.assert_array_equal(_core.jax_bits(key, 7), ref["bits7"][i])


def test_uniforms_are_bit_identical(ref):
    for i, key in enumerate(ref["keys"]):
        got = _core.jax_uniform(np.ascontiguousarray(key), 6, -2.0, 2.0)
        np.testing.assert_array_equal(got.view(np.uint32), ref["uniform_noise"][i].reshape(-1).view(np.uint32))
    dt = np.float32(1 / 16)
    got = np.array([_core.jax_uniform(np.ascontiguousarray(k), 1, -dt, 2 * dt)[0] for k in ref["many_keys"]])
    np.testing.assert_array_equal(got.view(np.uint32), ref["uniform_cooldown"].view(np.uint32))


def test_the_multiply_add_is_fused_as_jax_does():
    """Somewhere among these 256 draws the twice-rounded u*(hi - lo) + lo differs from jax's."""
    ref = np.load(DATA)
    dt = np.float32(1 / 16)
    twice = []
    for k in ref["many_keys"]:
        u = _core.jax_uniform(np.ascontiguousarray(k), 1, 0.0, 1.0)[0]
        twice.append(np.float32(np.float32(u * np.float32(3 * dt)) - dt))
    assert np.any(np.array(twice, np.float32) != ref["uniform_cooldown"])


def test_choices_are_equal(ref):
    for i, w in enumerate(json.loads(str(ref["choice_p"]))):
        w = np.array(w, np.float32)
        p = (w / w.sum()).astype(np.float32)
        got = np.array([_core.jax_choice(np.ascontiguousarray(k), p) for k in ref["many_keys"]])
        np.testing.assert_array_equal(got, ref[f"choice_{i}"], err_msg=f"weights {w}")


def test_categorical_agrees_except_on_near_ties(ref):
    logits = ref["categorical_logits"]
    got = np.array([_core.jax_categorical(np.ascontiguousarray(k), logits) for k in ref["many_keys"]])
    assert np.mean(got == ref["categorical"]) >= 0.99


def test_bad_keys_are_errors():
    with pytest.raises(TypeError, match="key: expected dtype uint32"):
        _core.jax_split(np.zeros(2, np.int64), 2)
    with pytest.raises(ValueError, match=r"key: expected shape \[2\]"):
        _core.jax_split(np.zeros(3, np.uint32), 2)
    with pytest.raises(ValueError, match="p: expected at least one weight"):
        _core.jax_choice(np.zeros(2, np.uint32), np.zeros(0, np.float32))
