"""Plots of training runs from their metrics.jsonl (matplotlib, Agg backend: no display needed).

- returns.png: training return (mean over the episodes of each log interval, thin) and greedy test
  return (thick) against environment steps;
- value_estimates.png: q_estimate (solid: the mixer's Q_tot of the taken joint actions in greedy test
  episodes) against true_return (dashed: the discounted return actually collected from each step),
  the paper's section-4 measure. ``log_scale`` uses a symmetric log axis (values may be negative).

Several runs overlay in one figure, one colour each, labelled ``algo env sN`` from their config.json.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Optional


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    rows = []
    if not path.exists():
        raise FileNotFoundError(f"{path} not found (is {run_dir} a res-train run directory?)")
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a kill: ignore it
    return rows


def run_label(run_dir: Path) -> str:
    try:
        cfg = json.loads((Path(run_dir) / "config.json").read_text())
        return f"{cfg['algo']} {cfg['env']} s{cfg['seed']}"
    except (OSError, KeyError, json.JSONDecodeError):
        return Path(run_dir).name


def _series(rows: list[dict], key: str) -> tuple[list, list]:
    xs, ys = [], []
    for r in rows:
        v = r.get(key)
        if v is not None:
            x = r.get("test_t_env") if key in ("test_return_mean", "q_estimate", "true_return") and r.get("test_t_env") is not None else r["t_env"]
            if xs and x == xs[-1]:
                continue  # the same test round repeated on consecutive lines
            xs.append(x)
            ys.append(v)
    return xs, ys


def plot_runs(run_dirs: Iterable[Path], out_dir: Path, *, log_scale: bool = False, labels: Optional[list[str]] = None) -> list[Path]:
    """Write returns.png and value_estimates.png for one or more runs into ``out_dir``; return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dirs = [Path(d) for d in run_dirs]
    labels = labels or [run_label(d) for d in run_dirs]
    data = [read_metrics(d) for d in run_dirs]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (rows, label) in enumerate(zip(data, labels)):
        col = colors[i % len(colors)]
        x, y = _series(rows, "return_mean")
        ax.plot(x, y, color=col, alpha=0.35, lw=1, label=f"{label} (train)")
        x, y = _series(rows, "test_return_mean")
        ax.plot(x, y, color=col, lw=2, marker="o", ms=3, label=f"{label} (test, greedy)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title("Returns")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    returns_png = out_dir / "returns.png"
    fig.savefig(returns_png, dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (rows, label) in enumerate(zip(data, labels)):
        col = colors[i % len(colors)]
        x, y = _series(rows, "q_estimate")
        ax.plot(x, y, color=col, lw=2, label=f"{label} estimate")
        x, y = _series(rows, "true_return")
        ax.plot(x, y, color=col, lw=2, ls="--", label=f"{label} true")
    if log_scale:
        ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("value (discounted)" + (" [symlog]" if log_scale else ""))
    ax.set_title("Value estimates (Q_tot of taken actions) vs true discounted returns")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    values_png = out_dir / "value_estimates.png"
    fig.savefig(values_png, dpi=120)
    plt.close(fig)
    return [returns_png, values_png]
