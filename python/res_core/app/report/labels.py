"""Names of the report: the order of the presets and the ablation families. The display labels
of presets and tasks belong to ``res_core.app.metrics`` and are re-exported here.
"""
from __future__ import annotations

from res_core.app.metrics import PRESET_LABELS as LABELS  # noqa: F401 - re-exported
from res_core.app.metrics import TASK_LABELS, task_label  # noqa: F401 - re-exported
from res_core.app.metrics import preset_label as label  # noqa: F401 - re-exported

METHOD_ORDER = ["res_qmix", "re_qmix", "s_qmix", "qmix", "res_vdn", "vdn", "re_plus_qmix", "res_plus_qmix",
                "re_qmix_agentwise", "res_qmix_single", "qmix_single", "res_qmix_full"]
ABLATION = [("res_qmix", "re_qmix", "s_qmix", "qmix"), ("res_vdn", "vdn")]


def method_key(algo: str) -> tuple[int, str]:
    """Sort key of presets: the paper's order (METHOD_ORDER), then unknown ones by name."""
    return (METHOD_ORDER.index(algo) if algo in METHOD_ORDER else len(METHOD_ORDER), algo)
