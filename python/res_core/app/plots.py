"""Plots of training runs from their metrics.jsonl (matplotlib, Agg backend: no display needed).

- returns.png: training return (mean over the episodes of each log interval, thin) and greedy test
  return (thick) against environment steps;
- value_estimates.png: q_estimate (solid: the mixer's Q_tot of the taken joint actions in greedy test
  episodes) against its two baselines: true_return (dashed: the discounted return collected from each
  step, cut at the 25-step limit, the paper's section-4 measure) and true_value (dotted, a marker at
  each test round that measured it, every ``true_value_interval``-th one and the last: the same
  episodes continued past the limit with the same greedy policy, which is what Q_tot estimates since
  the learner bootstraps through the limit). Runs without true_value (mpe2 suite, older runs) show
  the first two only. ``log_scale`` uses a symmetric log axis (values may be negative);
- win_rate.png, for runs whose test rounds count won battles (smax suite): test_battle_won_mean,
  the share of greedy test episodes won, against environment steps.

Several runs overlay in one figure, one colour each, labelled ``algo env sN`` from their config.json.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional

from res_core.app import metrics, rundir


def read_metrics(run_dir: Path) -> list[dict]:
    """The rows of RUN_DIR/metrics.jsonl (res_core.app.rundir.read_metrics; RunDirError if missing)."""
    return rundir.read_metrics(run_dir, missing_ok=False)


def run_label(run_dir: Path) -> str:
    """``algo env sSEED`` from RUN_DIR/config.json (the directory name without one); RunDirError if
    config.json exists but is malformed."""
    if not (Path(run_dir) / rundir.CONFIG).exists():
        return Path(run_dir).name
    cfg = rundir.read_config(run_dir)
    try:
        return f"{cfg['algo']} {cfg['env']} s{cfg['seed']}"
    except KeyError as e:
        raise rundir.RunDirError(f"run config {Path(run_dir) / rundir.CONFIG} has no {e.args[0]!r}") from None


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=120, bbox_inches="tight")  # legends below the axes stay in the picture
    except OSError as e:
        Path(path).unlink(missing_ok=True)
        raise rundir.RunDirError(f"cannot write {path}: {e.strerror}") from None
    finally:
        plt.close(fig)


def _series(rows: list[dict], key: str) -> tuple[list, list]:
    """(steps, values) of metric ``key``: rows where it is null (a true_value not measured in that
    round, a non-finite value) are skipped; test-round metrics (metrics.TEST_ROUND_KEYS) are placed at
    their ``test_t_env`` and a round repeated on consecutive rows counts once."""
    xs, ys = [], []
    for r in rows:
        v = r.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):  # null (non-finite) or foreign: skipped
            x = r.get("test_t_env") if key in metrics.TEST_ROUND_KEYS and r.get("test_t_env") is not None else r["t_env"]
            if xs and x == xs[-1]:
                continue  # the same test round repeated on consecutive lines
            xs.append(x)
            ys.append(v)
    return xs, ys


def plot_runs(run_dirs: Iterable[Path], out_dir: Path, *, log_scale: bool = False, labels: Optional[list[str]] = None) -> list[Path]:
    """Write returns.png and value_estimates.png for one or more runs into ``out_dir``, and
    win_rate.png if any of them measured test_battle_won_mean; return the paths written
    [returns.png, value_estimates.png(, win_rate.png)].

    returns.png: the training return (ε-greedy episodes, thin) and the greedy test return (ε = 0,
    markers) per run. value_estimates.png: top, the estimate Q_tot of the taken joint actions and the
    return cut at the limit on one axis (the bias the paper measures is the gap between them);
    below, where some run measured it, the continued value on its own axis with Q_tot again for
    reference (it is usually an order of magnitude larger and would flatten the top panel).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dirs = [Path(d) for d in run_dirs]
    labels = labels or [run_label(d) for d in run_dirs]
    data = [read_metrics(d) for d in run_dirs]
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise rundir.RunDirError(f"cannot create plot directory {out_dir}: {e.strerror}") from None
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    returns_png, values_png = out_dir / "returns.png", out_dir / "value_estimates.png"
    _save(_returns_figure(plt, data, labels, colors), returns_png)
    _save(_values_figure(plt, data, labels, colors, log_scale), values_png)
    if any(_series(rows, metrics.BATTLE_WON_KEY)[0] for rows in data):
        win_png = out_dir / "win_rate.png"
        _save(_win_rate_figure(plt, data, labels, colors), win_png)
        return [returns_png, values_png, win_png]
    return [returns_png, values_png]


def _returns_figure(plt, data: list[list[dict]], labels: list[str], colors: list[str]):
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (rows, label) in enumerate(zip(data, labels)):
        col = colors[i % len(colors)]
        x, y = _series(rows, "return_mean")
        ax.plot(x, y, color=col, alpha=0.35, lw=1, label=f"{label}: training return (ε-greedy)")
        x, y = _series(rows, "test_return_mean")
        ax.plot(x, y, color=col, lw=2, marker="o", ms=3, label=f"{label}: greedy test return (ε = 0)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("undiscounted episode return")
    ax.set_title("Returns: greedy test episodes and ε-greedy training episodes", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _win_rate_figure(plt, data: list[list[dict]], labels: list[str], colors: list[str]):
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (rows, label) in enumerate(zip(data, labels)):
        x, y = _series(rows, metrics.BATTLE_WON_KEY)
        ax.plot(x, y, color=colors[i % len(colors)], lw=2, marker="o", ms=3, label=f"{label}: greedy test win rate")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("battles won (share of test episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Test win rate: greedy test episodes whose battle the team won", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _values_figure(plt, data: list[list[dict]], labels: list[str], colors: list[str], log_scale: bool):
    continued = any(_series(rows, "true_value")[0] for rows in data)
    fig, axes = plt.subplots(2 if continued else 1, 1, figsize=(8, (8.5 if continued else 4.5) + 0.5 * len(data)),
                             sharex=True, squeeze=False)
    top = axes[0, 0]
    for i, (rows, label) in enumerate(zip(data, labels)):
        col = colors[i % len(colors)]
        top.plot(*_series(rows, "q_estimate"), color=col, lw=2, label=f"{label}: estimate Q_tot")
        top.plot(*_series(rows, "true_return"), color=col, lw=2, ls="--", label=f"{label}: {metrics.TRUE_RETURN_LABEL}")
    top.set_title("Greedy test episodes: Q_tot of the taken joint actions vs the return cut at the limit", fontsize=10)
    top.set_ylabel("discounted value" + (" [symlog]" if log_scale else ""))
    panels = [top]
    if continued:  # sparse: every true_value_interval-th test round; absent where episodes cannot continue
        low = axes[1, 0]
        for i, (rows, label) in enumerate(zip(data, labels)):
            x, y = _series(rows, "true_value")
            if not x:  # this run never measured it
                continue
            col = colors[i % len(colors)]
            low.plot(x, y, color=col, lw=1.5, ls=":", marker="o", ms=4, label=f"{label}: {metrics.TRUE_VALUE_LABEL}")
            low.plot(*_series(rows, "q_estimate"), color=col, lw=1, alpha=0.5, label=f"{label}: estimate Q_tot")
        low.set_title("The same episodes continued past the limit (the value Q_tot bootstraps towards)", fontsize=10)
        low.set_ylabel("discounted value" + (" [symlog]" if log_scale else ""))
        panels.append(low)
    for ax in panels:
        if log_scale:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(alpha=0.3)
        ax.tick_params(labelbottom=True)
        below = -0.17 if ax is panels[-1] else -0.1  # under the x label of the last panel
        ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, below))  # 2 lines per run
    panels[-1].set_xlabel("environment steps")
    fig.tight_layout()
    return fig
