"""Short paper-suite runs whose metrics are pinned to committed values (tests/data/paper_pin/).

The paper suite's trajectories must not change when the loop around them is rewritten: the same
settings on the same machine write the same metrics.jsonl values (timings aside). Each pin is one
short res-train run through the public API; ``python tests/_paper_pin.py --write`` records them
(only when a change is meant to alter the trajectories, and with the reason in the commit).

Floating-point results depend on the instruction set the kernels and torch pick, so a pin file
records the platform it was written on; on that platform the test compares exactly, on another it
compares to a tolerance (see test_paper_pin.py).
"""
from __future__ import annotations

import json
import platform
import sys
from pathlib import Path
from typing import Any

PIN_DIR = Path(__file__).resolve().parent / "data" / "paper_pin"

_SHORT = dict(batch_size=8, buffer_size=64, target_update_interval=40, epsilon_anneal_time=1500,
              test_interval=500, test_nepisode=4, log_interval=500, save_interval=50, progress=False)

#: name -> res-train settings. Between them: every paper task, the three opponents, both action
#: orders, sticky actions, both runners, both true_value_recurrent modes, the max / subspace /
#: agentwise targets, VDN and QMIX, single and double estimators.
PIN_CONFIGS: dict[str, dict[str, Any]] = {
    "predator_prey_res_qmix": dict(env="predator_prey", algo="res_qmix", t_max=2500, true_value_interval=2,
                                   true_value_horizon=40, **_SHORT),
    "covert_communication_qmix_authors_sticky": dict(
        env="covert_communication", algo="qmix", opponent="scripted", action_order="authors", sticky_prob=0.3,
        runner="parallel", batch_size_run=4, t_max=2000, true_value_horizon=30, **_SHORT),
    "world_res_vdn_random_carry": dict(env="world", algo="res_vdn", opponent="random", batch_size_run=3,
                                       true_value_recurrent="carry", true_value_horizon=30, t_max=1500, **_SHORT),
    "physical_deception_agentwise_single": dict(env="physical_deception", algo="re_qmix_agentwise", double_q=False,
                                                t_max=1500, true_value_horizon=20, seed=7, **_SHORT),
}


def platform_key() -> dict[str, Any]:
    """What decides the floating-point rounding of a run besides the code: CPU, ISA, libraries."""
    import numpy as np
    import torch

    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = line
                    break
    except OSError:
        pass
    vendor = ""
    try:
        with open("/proc/cpuinfo") as f:
            vendor = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("vendor_id")), "")
    except OSError:
        pass
    return {"machine": platform.machine(), "vendor": vendor, "avx512f": " avx512f" in flags,
            "avx2": " avx2" in flags, "torch": torch.__version__, "numpy": np.__version__}


def run_pin(name: str, out: Path) -> list[dict[str, Any]]:
    """Train pin ``name`` into ``out``; its metrics rows without the timing keys."""
    from res_core.app import TIMING_KEYS, TrainConfig, resolve, train

    cfg = resolve(TrainConfig(**{**PIN_CONFIGS[name], "out": str(out)}))
    train(cfg, plots=False)
    rows = [json.loads(line) for line in (Path(out) / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def write_pins() -> None:
    import tempfile

    PIN_DIR.mkdir(parents=True, exist_ok=True)
    for name in PIN_CONFIGS:
        with tempfile.TemporaryDirectory() as tmp:
            rows = run_pin(name, Path(tmp) / name)
        (PIN_DIR / f"{name}.json").write_text(json.dumps(
            {"settings": PIN_CONFIGS[name], "platform": platform_key(), "rows": rows}, indent=1) + "\n")
        print(f"wrote {PIN_DIR / name}.json ({len(rows)} rows)")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/_paper_pin.py --write")
    write_pins()
