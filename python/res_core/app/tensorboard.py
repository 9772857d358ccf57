"""TensorBoard event files of a run (``--use-tensorboard``): every metrics row as scalars.

RUN_DIR/tensorboard/ holds the events, written through ``torch.utils.tensorboard`` (the
``tensorboard`` extra). Each numeric entry of a metrics row becomes the scalar ``GROUP/KEY`` at
global step ``t_env``: ``test/`` for the test-round metrics, ``time/`` for the timings, ``learner/``
for the update statistics, ``train/`` for the rest. A resumed run opens the writer with
``purge_step`` one past the last row it kept (the checkpoint's t_env if it kept none), so what the
stopped process logged after its checkpoint is purged and no step appears twice.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Optional

from res_core.app.errors import ConfigError
from res_core.app.metrics import NON_FINITE_KEY, TEST_ROUND_KEYS, TIMING_KEYS

__all__ = ["TENSORBOARD_DIR", "TensorBoardWriter", "scalar_tag"]

TENSORBOARD_DIR = "tensorboard"
_LEARNER_KEYS = ("loss", "td_error_abs", "reg_loss", "q_taken_mean", "target_mean", "grad_norm", "n_updates")
_NOT_SCALARS = ("t_env", "test_t_env", "final", NON_FINITE_KEY)


def scalar_tag(key: str) -> str:
    """The TensorBoard tag of a metrics key."""
    if key in TEST_ROUND_KEYS:
        return f"test/{key}"
    if key in TIMING_KEYS:
        return f"time/{key}"
    if key in _LEARNER_KEYS:
        return f"learner/{key}"
    return f"train/{key}"


class TensorBoardWriter:
    """Mirrors metrics rows into RUN_DIR/tensorboard (flushed after every row)."""

    def __init__(self, run_dir: Path, purge_step: Optional[int] = None):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ConfigError("use_tensorboard needs the tensorboard package: pip install 'res_core[tensorboard]'") from None
        self._writer = SummaryWriter(log_dir=str(Path(run_dir) / TENSORBOARD_DIR), purge_step=purge_step)

    def write(self, row: Mapping[str, Any]) -> None:
        step = int(row["t_env"])
        for key, value in row.items():
            if key in _NOT_SCALARS or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if math.isfinite(value):
                self._writer.add_scalar(scalar_tag(key), value, global_step=step)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
