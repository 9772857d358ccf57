"""Names of the report: the order of the presets, the ablation families and the names of arms.
The display labels of presets and tasks belong to ``res_core.app.metrics`` (re-exported here).

An arm is what the report pools seeds over: a preset, plus the settings in which the runs of that
task and preset differ (``res_qmix[res_beta=0.5]``); without such settings it is the preset's name.
A task is named alike: an env, plus the env settings in which its runs differ
(``pettingzoo.sisl.pursuit_v6[env_kwargs={"max_cycles": 100}]``).
"""
from __future__ import annotations

import json
from typing import Any, Mapping

from res_core.app.metrics import PRESET_LABELS as LABELS  # noqa: F401 - re-exported
from res_core.app.metrics import TASK_LABELS  # noqa: F401 - re-exported
from res_core.app.metrics import preset_label
from res_core.app.metrics import task_label as env_label

METHOD_ORDER = ["res_qmix", "re_qmix", "s_qmix", "qmix", "res_vdn", "vdn", "re_plus_qmix", "res_plus_qmix",
                "re_qmix_agentwise", "res_qmix_single", "qmix_single", "res_qmix_full"]
ABLATION = [("res_qmix", "re_qmix", "s_qmix", "qmix"), ("res_vdn", "vdn")]


def arm_name(algo: str, settings: Mapping[str, Any]) -> str:
    """The arm of preset ``algo`` run with ``settings`` ({name: value}, the settings that tell it from
    the other arms of its preset): ``algo`` alone when there are none, else
    ``algo[name=value, ...]`` with the values as JSON, names sorted."""
    if not settings:
        return algo
    return f"{algo}[" + ", ".join(f"{k}={json.dumps(settings[k], sort_keys=True)}" for k in sorted(settings)) + "]"


def arm_preset(arm: str) -> str:
    """The preset of an arm name (``res_qmix[res_beta=0.5]`` -> ``res_qmix``)."""
    return arm.split("[", 1)[0]


def label(arm: str) -> str:
    """Display name of an arm: the preset's label, then its settings (``RES-QMIX [res_beta=0.5]``)."""
    preset = arm_preset(arm)
    rest = arm[len(preset):]
    return preset_label(preset) + (f" {rest}" if rest else "")


def task_label(task: str) -> str:
    """Display name of a task: the env's label, then its settings (``pursuit_v6 [env_kwargs=...]``
    keeps the module path: ``pettingzoo.sisl.pursuit_v6 [env_kwargs={"max_cycles": 100}]``)."""
    env = arm_preset(task)
    rest = task[len(env):]
    return env_label(env) + (f" {rest}" if rest else "")


def method_key(arm: str) -> tuple[int, str]:
    """Sort key of arms: their presets in the paper's order (METHOD_ORDER), unknown presets after
    them; the arms of one preset by name."""
    preset = arm_preset(arm)
    return (METHOD_ORDER.index(preset) if preset in METHOD_ORDER else len(METHOD_ORDER), arm)
