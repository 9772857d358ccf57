"""The report's figures (PNG, matplotlib Agg): learning curves, value estimates against both true
baselines (the paper's figure 9: the return cut at the 25-step limit, and the true value of the
episode continued past it), normalized bias against both, mean normalized return across tasks
(figure 7) and the RES / RE / S / QMIX ablation (figure 10). Bands are the ``confidence`` Student-t intervals of
:mod:`res_core.app.report.stats`, and every title that names the level says it (``level_text``).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from res_core.app.report.aggregate import (Collection, Curve, Run, curve, groups, measured_true_value,
                                           normalized_return_curves)
from res_core.app.report.labels import ABLATION, arm_preset, label, method_key, task_label
from res_core.app.report.stats import level_text
from res_core.app.metrics import TRUE_RETURN_LABEL, TRUE_VALUE_LABEL


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colors(algos: Sequence[str]) -> dict[str, Any]:
    fixed = {"res_qmix": "tab:red", "re_qmix": "tab:orange", "s_qmix": "tab:green", "qmix": "tab:blue",
             "res_vdn": "tab:purple", "vdn": "tab:cyan"}
    spare = iter(["tab:brown", "tab:pink", "tab:olive", "tab:gray", "gold", "navy", "teal", "maroon"])
    return {a: fixed.get(a) or next(spare, "black") for a in algos}


def _band(ax, c: Curve, color, lab: Optional[str], ls: str = "-", lw: float = 1.6, marker: Optional[str] = None,
          bounds: Optional[tuple[float, float]] = None) -> bool:
    """Mean line (with ``marker`` at each grid point) and CI band of ``c``, the band cut to
    ``bounds`` (the quantity's range: a rate's interval past [0, 1] holds no values); False if it
    has no data."""
    ok = np.isfinite(c.mean)
    if not ok.any():
        return False
    ax.plot(c.x[ok], c.mean[ok], ls, color=color, label=lab, lw=lw, marker=marker, ms=3.5 if marker else None)
    okb = ok & np.isfinite(c.half)
    if okb.any():
        lo, hi = np.where(okb, c.mean - c.half, np.nan), np.where(okb, c.mean + c.half, np.nan)
        if bounds is not None:
            lo, hi = np.clip(lo, *bounds), np.clip(hi, *bounds)
        ax.fill_between(c.x, lo, hi, color=color, alpha=0.18, lw=0)
    return True


def _legend(ax, fontsize: int) -> None:
    """The panel's legend, if anything in it is labelled (matplotlib warns on an empty one)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=fontsize)


def _no_data_note(ax, text: str) -> None:
    """A grey note in the corner of a panel (a baseline that was not measured)."""
    ax.text(0.02, 0.02, text, transform=ax.transAxes, fontsize=7, color="0.35", va="bottom", ha="left")


def _grid_axes(plt, n: int, ncols: int = 2, w: float = 5.2, h: float = 3.6):
    ncols = max(1, min(ncols, n))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(w * ncols, h * nrows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _seeds_note(runs_by_algo: dict[str, list[Run]]) -> str:
    ns = sorted({len(v) for v in runs_by_algo.values()})
    return f"{'/'.join(map(str, ns))} seeds"


def _save(plt, fig, path: Path) -> Path:
    """Lays out, writes (110 dpi) and closes a figure; returns its path."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _per_task_curves(col: Collection, path: Path, key: str, confidence: float, smooth: int, ylabel: str,
                     title: Callable[[str, dict], str], log_scale: bool = False, zero_line: bool = False,
                     bounds: Optional[tuple[float, float]] = None) -> Path:
    """One panel per task, one band (mean and CI of metric `key`) per method; with ``bounds`` (the
    metric's range) the bands are cut to it and the y axis spans it."""
    plt = _plt()
    g = groups(col.runs)
    colors = _colors(sorted({r.arm for r in col.runs}, key=method_key))
    fig, axes = _grid_axes(plt, len(g))
    for ax, (env, methods) in zip(axes, g.items()):
        for a, rs in methods.items():
            _band(ax, curve(rs, key, confidence, smooth=smooth), colors[a], f"{label(a)} (n={len(rs)})", bounds=bounds)
        if bounds is not None:
            pad = 0.03 * (bounds[1] - bounds[0])
            ax.set_ylim(bounds[0] - pad, bounds[1] + pad)
        if zero_line:
            ax.axhline(0.0, color="black", lw=0.8)
        ax.set_title(title(env, methods))
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel)
        if log_scale:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(alpha=0.3)
        _legend(ax, 8)
    return _save(plt, fig, path)


def fig_learning_curves(col: Collection, path: Path, confidence: float, key: str = "test_return_mean",
                        ylabel: str = "test return", smooth: int = 1, bounds: Optional[tuple[float, float]] = None) -> Path:
    """One panel per task: metric ``key`` over environment steps, a band per method (``bounds``: the
    metric's range, e.g. (0, 1) for a win rate)."""
    return _per_task_curves(col, path, key, confidence, smooth, ylabel,
                            lambda env, methods: f"{task_label(env)} ({_seeds_note(methods)}, {level_text(confidence)} CI)",
                            bounds=bounds)


def fig_value_estimates(col: Collection, path: Path, confidence: float, log_scale: bool = False, smooth: int = 1) -> Path:
    """The paper's figure 9, two rows per task and a column per method. Top row: the estimate
    ``q_estimate`` (solid, method colour) against the true return cut at the episode limit
    ``true_return`` (black dashed), on their own axis. Bottom row: the true value of the episode
    continued past the limit ``true_value`` (black dotted, a marker at each step where it was
    measured: it is sparse), with the estimate faint for reference; it is often an order of
    magnitude larger, so it would flatten the top row's curves. Mean and ``confidence`` band over
    seeds; a bottom panel whose runs have no true_value says so, and when no run has one there is
    no bottom row. Each row shares its y range."""
    plt = _plt()
    g = groups(col.runs)
    algos = sorted({r.arm for r in col.runs}, key=method_key)
    colors = _colors(algos)
    per_task = 2 if measured_true_value(col.runs) else 1
    nrows, ncols = per_task * len(g), len(algos)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.0 * ncols, 3.0 * nrows), squeeze=False, sharex=True)
    for i, (env, methods) in enumerate(g.items()):
        task_rows = [axes[per_task * i + k] for k in range(per_task)]
        for j, a in enumerate(algos):
            panels = [row[j] for row in task_rows]  # (cut, continued) or (cut,)
            rs = methods.get(a)
            if not rs:
                for ax in panels:
                    ax.set_visible(False)
                continue
            q = curve(rs, "q_estimate", confidence, smooth=smooth)
            _band(panels[0], q, colors[a], "estimate Q_tot")
            _band(panels[0], curve(rs, "true_return", confidence, smooth=smooth), "black", TRUE_RETURN_LABEL, ls="--", lw=1.3)
            sep = ", " if arm_preset(a) == a else "\n"  # an arm's settings make its label long: the task below it
            head = f"{label(a)}{sep}{task_label(env)}"
            panels[0].set_title(f"{head} (n={len(rs)}, {level_text(confidence)} CI)", fontsize=9)
            if per_task == 2:
                _continued_panel(panels[1], rs, q, colors[a], confidence, smooth)
                panels[1].set_title(f"{head}, continued past the limit", fontsize=9)
            for ax in panels:
                if j == 0:
                    ax.set_ylabel("value (discounted)")
                if log_scale:
                    ax.set_yscale("symlog", linthresh=1.0)
                ax.grid(alpha=0.3)
                _legend(ax, 7)
            panels[-1].set_xlabel("environment steps")
        for row in task_rows:
            _share_ylim([ax for ax in row if ax.get_visible()])
    return _save(plt, fig, path)


def _continued_panel(ax, rs, q: Curve, color, confidence: float, smooth: int) -> None:
    """The bottom panel of figure 9: the continued value (sparse) and, faint, the estimate."""
    k = sum(r.has_true_value for r in rs)
    tv_label = TRUE_VALUE_LABEL + (f" ({k} of {len(rs)} seeds)" if k < len(rs) else "")
    if not _band(ax, curve(rs, "true_value", confidence, smooth=smooth), "black", tv_label, ls=":", lw=1.3, marker="o"):
        _no_data_note(ax, "true value: n/a (not logged)")
    _band(ax, q, color, "estimate Q_tot", lw=1.0)


def _share_ylim(row: list) -> None:
    """One y range for a row of panels, so the methods compare at a glance."""
    if row:
        lo = min(ax.get_ylim()[0] for ax in row)
        hi = max(ax.get_ylim()[1] for ax in row)
        for ax in row:
            ax.set_ylim(lo, hi)


def fig_normalized_bias(col: Collection, path: Path, confidence: float, log_scale: bool = False, smooth: int = 1) -> Path:
    """Normalized bias per task (columns) and method (bands): top row against the cut return,
    (q_estimate - true_return) / |true_return| (includes the time-limit bootstrapping effect); bottom
    row against the continued value, (q_estimate - true_value) / |true_value| (the overestimation
    itself), with markers at the sparse rounds that measured it, and no bottom row when no run
    measured it. Mean and ``confidence`` band."""
    plt = _plt()
    g = groups(col.runs)
    colors = _colors(sorted({r.arm for r in col.runs}, key=method_key))
    envs = list(g)
    rows = (("normalized_bias", None, "vs the return cut at the limit", "(Q_tot - true return) / |true return|"),
            ("normalized_bias_value", "o", "vs the value continued past the limit", "(Q_tot - true value) / |true value|"))
    rows = rows if measured_true_value(col.runs) else rows[:1]
    fig, axes = plt.subplots(len(rows), max(1, len(envs)), figsize=(5.2 * max(1, len(envs)), 3.5 * len(rows)), squeeze=False)
    for j, env in enumerate(envs):
        for i, (key, marker, what, ylabel) in enumerate(rows):
            ax = axes[i][j]
            drawn = [_band(ax, curve(rs, key, confidence, smooth=smooth), colors[a],
                           f"{label(a)} (n={sum(r.series(key)[1].size > 0 for r in rs)})", marker=marker)
                     for a, rs in g[env].items()]  # n: the seeds that logged the key
            if not any(drawn):
                _no_data_note(ax, "n/a: no run of this task logged it")
            ax.axhline(0.0, color="black", lw=0.8)
            ax.set_title(f"{task_label(env)}: normalized bias {what}, {level_text(confidence)} CI", fontsize=9)
            ax.set_xlabel("environment steps")
            ax.set_ylabel(ylabel)
            if log_scale:
                ax.set_yscale("symlog", linthresh=1.0)
            ax.grid(alpha=0.3)
            _legend(ax, 8)
    return _save(plt, fig, path)


def fig_normalized_returns(col: Collection, path: Path, confidence: float, smooth: int = 1) -> Path:
    plt = _plt()
    _, curves, bounds = normalized_return_curves(col.runs, confidence, smooth=smooth)
    colors = _colors(list(curves))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for a, c in curves.items():
        _band(ax, c, colors[a], label(a))
    ax.set_title(f"mean normalized test return over {len(bounds)} task(s), {level_text(confidence)} CI")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("normalized return")
    ax.grid(alpha=0.3)
    _legend(ax, 8)
    return _save(plt, fig, path)


def fig_ablation(col: Collection, path: Path, confidence: float, smooth: int = 1) -> Optional[Path]:
    """The paper's figure 10: RES / RE / S / QMIX (and RES-VDN / VDN): per task, the test return and
    the bias vs the cut return, and vs the continued value when some run measured it."""
    present = {r.arm for r in col.runs}
    families = [[a for a in fam if a in present] for fam in ABLATION]
    families = [f for f in families if len(f) >= 2]
    if not families:
        return None
    plt = _plt()
    g = groups(col.runs)
    algos = [a for f in families for a in f]
    colors = _colors(algos)
    envs = list(g)
    # (metric, y label, marker): true_value is sparse (every true_value_interval-th round), so
    # markers and no smoothing
    rows = [("test_return_mean", "greedy test return", None), ("bias", "bias vs the cut return: Q_tot - true return", None)]
    if measured_true_value(col.runs):
        rows.append(("bias_value", "bias vs the continued value: Q_tot - true value", "o"))
    fig, axes = plt.subplots(len(rows), len(envs), figsize=(5.2 * len(envs), 3.2 * len(rows)), squeeze=False)
    for j, env in enumerate(envs):
        for a in algos:
            rs = g[env].get(a)
            for i, (key, _, marker) in enumerate(rows if rs else ()):
                lab = f"{label(a)} (n={len(rs)})" if i == 0 else label(a)
                _band(axes[i][j], curve(rs, key, confidence, smooth=1 if marker else smooth), colors[a], lab, marker=marker)
        axes[0][j].set_title(f"ablation, {task_label(env)}")
        for i, (key, ylabel, _) in enumerate(rows):
            ax = axes[i][j]
            ax.set_ylabel(ylabel)
            if key != "test_return_mean":
                ax.axhline(0.0, color="black", lw=0.8)
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            _legend(ax, 8)
    return _save(plt, fig, path)
