"""The experiment app of res_core: a thin training loop over team environments, sweeps and reports.

    from res_core.app import TrainConfig, resolve, train
    train(resolve(TrainConfig(env="predator_prey", algo="res_qmix", t_max=20_000, out="runs/pp")))

The operator library (``res_core``: ops, reference, compat, nn) never imports this package; this
package imports the library. Its names are loaded on first use, so ``res-report`` or ``res-sweep``
do not pay for the training loop's imports.
"""
from __future__ import annotations

import importlib
from typing import Any

#: public name -> the module that owns it
_OWNERS = {
    "TrainConfig": "config", "resolve": "config", "validate": "config", "ConfigError": "config",
    "PRESETS": "config", "TASK_DEFAULTS": "config", "Preset": "config",
    "EpisodeBatch": "buffer", "EpisodeRecorder": "buffer", "ReplayBuffer": "buffer",
    "Learner": "learner", "NonFiniteLossError": "learner", "value_estimates": "evaluate",
    "TIMING_KEYS": "metrics", "RunDirError": "rundir",
    "train": "loop", "TrainResult": "loop", "StopTraining": "loop",
}

__all__ = sorted(_OWNERS)


def __getattr__(name: str) -> Any:
    if name in _OWNERS:
        return getattr(importlib.import_module(f"res_core.app.{_OWNERS[name]}"), name)
    raise AttributeError(f"module 'res_core.app' has no attribute {name!r}")
