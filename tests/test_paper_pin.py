"""Short paper-suite runs write the committed metrics (tests/data/paper_pin, see _paper_pin.py).

On the platform a pin was recorded on (CPU vendor, AVX-512 or not, torch and numpy versions) the
values must be equal bit for bit. Elsewhere the kernels and torch may round differently, so the
values are compared to a tolerance that a float32 rounding difference stays inside over these few
hundred updates but a change of what the loop computes does not.
"""
from __future__ import annotations

import json
import math

import pytest

from _paper_pin import PIN_CONFIGS, PIN_DIR, platform_key, run_pin


@pytest.mark.parametrize("name", sorted(PIN_CONFIGS))
def test_paper_run_writes_the_pinned_metrics(name, tmp_path):
    pin = json.loads((PIN_DIR / f"{name}.json").read_text())
    assert pin["settings"] == PIN_CONFIGS[name], "the pin's settings changed: rewrite it with _paper_pin.py --write"
    rows = run_pin(name, tmp_path / name)
    want = pin["rows"]
    assert [r["t_env"] for r in rows] == [r["t_env"] for r in want]
    if pin["platform"] == platform_key():
        assert rows == want
        return
    for got, exp in zip(rows, want):
        assert set(got) == set(exp)
        for k, v in exp.items():
            if isinstance(v, float) and isinstance(got[k], float):
                assert math.isclose(got[k], v, rel_tol=2e-3, abs_tol=2e-3), (got["t_env"], k, got[k], v)
            else:
                assert got[k] == v, (got["t_env"], k)
