"""Names of the report: display labels of the presets and tasks, their order, the ablation families.

These are the preset labels the run-directory owner (``res_core.rundir``) is to hold; until then the
report keeps them here, in one place, and every other report module imports them from here.
"""
from __future__ import annotations


LABELS = {
    "qmix": "QMIX", "vdn": "VDN", "s_qmix": "S-QMIX", "re_qmix": "RE-QMIX", "res_qmix": "RES-QMIX",
    "res_vdn": "RES-VDN", "re_plus_qmix": "RE+-QMIX", "res_plus_qmix": "RES+-QMIX",
    "re_qmix_agentwise": "RE-QMIX (softmax on Q_a)", "res_qmix_single": "RES-QMIX (single)",
    "qmix_single": "QMIX (single)", "res_qmix_full": "RES-QMIX (full space)",
}
METHOD_ORDER = ["res_qmix", "re_qmix", "s_qmix", "qmix", "res_vdn", "vdn", "re_plus_qmix", "res_plus_qmix",
                "re_qmix_agentwise", "res_qmix_single", "qmix_single", "res_qmix_full"]
ABLATION = [("res_qmix", "re_qmix", "s_qmix", "qmix"), ("res_vdn", "vdn")]
TASK_LABELS = {"predator_prey": "predator-prey", "physical_deception": "physical deception",
               "world": "world", "covert_communication": "covert communication"}


def label(algo: str) -> str:
    """The display name of preset ``algo`` (the name itself when it has none)."""
    return LABELS.get(algo, algo)


def task_label(env: str) -> str:
    """The display name of task ``env`` (the name itself when it has none)."""
    return TASK_LABELS.get(env, env)


def method_key(algo: str) -> tuple[int, str]:
    """Sort key of presets: the paper's order (METHOD_ORDER), then unknown ones by name."""
    return (METHOD_ORDER.index(algo) if algo in METHOD_ORDER else len(METHOD_ORDER), algo)

