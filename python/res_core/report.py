"""``res-report``: the paper's figures and a results table from a sweep (or any res-train run directories).

    res-report sweeps/NAME                       # writes sweeps/NAME/REPORT.md and sweeps/NAME/figures/*.png
    res-report sweeps/A sweeps/B runs/x --out docs/results/mine --log-scale --notes notes.md

Inputs: sweep directories written by ``res-sweep`` (their ``sweep.json`` lists the expected runs, so
missing ones are reported) and/or run directories of ``res-train`` (``config.json`` +
``metrics.jsonl``). Runs are grouped by (task, method) from their ``config.json``; the seeds of a
group are the samples.

Statistics. Curves are aligned on ``t_env``: the grid is the union of the logged steps of the
group's runs, each run is linearly interpolated on it inside its own range and is missing (NaN)
outside it (never extrapolated), so runs of unequal length are averaged over the seeds present at
each step (the number of seeds is reported). Test-round metrics (test return, value estimates) are
taken at the step of their test round (``test_t_env``). The band is the 95% Student-t confidence
interval of the mean over seeds, mean +- t_{0.975, n-1} s / sqrt(n) (s the sample standard
deviation, n the seeds at that step; no band for n = 1). "Final" values are each run's last test
round (``--final-window K``: the mean of its last K test rounds), then the t-interval over seeds.

Figures (PNG, in ``OUT/figures``):
- ``learning_curves.png``: greedy test return per task, one line per method, mean and 95% band;
- ``value_estimates.png`` (the paper's figure 9): per task and method, the mixer's estimate
  ``q_estimate`` (solid) against the true discounted return ``true_return`` (dashed);
  ``--log-scale`` also writes ``value_estimates_log.png`` (symmetric log axis);
- ``normalized_bias.png``: (q_estimate - true_return) / |true_return| per task and method;
- ``normalized_returns.png`` (figure 7): in each task the methods' mean test-return curves are
  min-max normalized with the task's minimum and maximum over all methods and steps, then averaged
  over tasks; the band combines the tasks' seed variances, t * sqrt(sum_k s_k^2 / n_k) / K with
  n - 1 = min_k n_k - 1 degrees of freedom;
- ``ablation.png`` (figure 10): RES / RE / S / QMIX (and RES-VDN / VDN when present): test return
  and bias per task.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from res_core.sweep import read_metrics

MANIFEST = "sweep.json"
REPORT = "REPORT.md"
FIG_DIR = "figures"
TEST_KEYS = ("test_return_mean", "test_return_std", "q_estimate", "true_return", "bias", "normalized_bias")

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
    return LABELS.get(algo, algo)


def task_label(env: str) -> str:
    return TASK_LABELS.get(env, env)


def _method_key(algo: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(algo) if algo in METHOD_ORDER else len(METHOD_ORDER), algo)


# ----------------------------------------------------------------------------- Student t
def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta function (Numerical Recipes, Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(lbt) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """CDF of Student's t with ``df`` (> 0, possibly fractional) degrees of freedom."""
    x = df / (df + t * t)
    tail = 0.5 * _betainc(df / 2.0, 0.5, x)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t (bisection on the CDF; accurate to ~1e-12)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if df <= 0:
        raise ValueError(f"df must be > 0, got {df}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, int]:
    """(mean, half-width of the Student-t confidence interval, n) of the finite values; half-width is
    NaN for n < 2, mean NaN for n = 0."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    n = int(v.size)
    if n == 0:
        return float("nan"), float("nan"), 0
    m = float(v.mean())
    if n < 2:
        return m, float("nan"), n
    s = float(v.std(ddof=1))
    return m, t_quantile(0.5 + confidence / 2.0, n - 1) * s / math.sqrt(n), n


def welch_diff_ci(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """mean(a) - mean(b) and the half-width of its Welch t-interval (NaN when a side has < 2 values)."""
    a = np.asarray([x for x in a if x is not None and np.isfinite(x)], float)
    b = np.asarray([x for x in b if x is not None and np.isfinite(x)], float)
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan")
    d = float(a.mean() - b.mean())
    if a.size < 2 or b.size < 2:
        return d, float("nan")
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0:
        return d, 0.0
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    return d, t_quantile(0.5 + confidence / 2.0, df) * se


# ----------------------------------------------------------------------------- loading
@dataclass
class Run:
    dir: Path
    env: str
    algo: str
    seed: int
    t_max: Optional[int]
    config: dict
    rows: list[dict]

    @property
    def t_env(self) -> int:
        return int(self.rows[-1]["t_env"]) if self.rows else 0

    @property
    def finished(self) -> bool:
        return self.t_max is not None and self.t_env >= self.t_max

    def series(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of one metric; test metrics at the step of their test round, repeats dropped."""
        xs: list[float] = []
        ys: list[float] = []
        for r in self.rows:
            v = r.get(key)
            if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
                continue
            x = r.get("test_t_env") if key in TEST_KEYS and r.get("test_t_env") is not None else r.get("t_env")
            if x is None:
                continue
            if xs and x == xs[-1]:
                ys[-1] = float(v)  # the same test round repeated on consecutive lines
                continue
            if xs and x < xs[-1]:
                continue  # not monotone (should not happen): keep the first pass
            xs.append(float(x))
            ys.append(float(v))
        return np.asarray(xs), np.asarray(ys)


def _read_rows(path: Path) -> list[dict]:
    """The metrics rows of `path` that carry a t_env (torn or foreign lines are skipped)."""
    return [r for r in read_metrics(path.parent) if isinstance(r.get("t_env"), (int, float))]


def load_run(run_dir: Path, expected_t_max: Optional[int] = None) -> Optional[Run]:
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        return None
    try:
        cfg = json.loads(cfg_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    t_max = expected_t_max if expected_t_max is not None else cfg.get("t_max")
    return Run(dir=run_dir, env=str(cfg.get("env")), algo=str(cfg.get("algo")), seed=int(cfg.get("seed", 0)),
               t_max=int(t_max) if t_max is not None else None, config=cfg, rows=_read_rows(run_dir / "metrics.jsonl"))


@dataclass
class Collection:
    runs: list[Run] = field(default_factory=list)
    missing: list[dict] = field(default_factory=list)  # expected runs with no data: {env, algo, seed, dir, why}
    sources: list[str] = field(default_factory=list)
    manifests: list[dict] = field(default_factory=list)


def _rel(p: Path) -> str:
    """``p`` relative to the working directory when it is below it (reports get committed)."""
    try:
        return str(Path(p).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def collect(paths: Sequence[str | Path]) -> Collection:
    """Runs from sweep directories (sweep.json + run dirs) and run directories."""
    col = Collection()
    seen: set[Path] = set()

    def add(run_dir: Path, t_max: Optional[int]) -> Optional[Run]:
        rd = run_dir.resolve()
        if rd in seen:
            return None
        seen.add(rd)
        run = load_run(rd, t_max)
        if run is not None:
            col.runs.append(run)
        return run

    for p in map(Path, paths):
        col.sources.append(str(p))
        if (p / "config.json").exists():  # a run directory
            add(p, None)
            continue
        if not p.is_dir():
            col.missing.append({"env": "?", "algo": "?", "seed": "?", "dir": str(p), "why": "path not found"})
            continue
        manifest = None
        if (p / MANIFEST).exists():
            try:
                manifest = json.loads((p / MANIFEST).read_text())
                col.manifests.append(manifest)
            except (OSError, json.JSONDecodeError):
                manifest = None
        expected = {}
        if manifest:
            for r in manifest.get("runs", []):
                expected[(p / r["dir"]).resolve()] = r
        for rd in sorted(p.iterdir()):
            if rd.is_dir() and (rd / "config.json").exists():
                spec = expected.get(rd.resolve())
                run = add(rd, spec.get("t_max") if spec else None)
                if run is not None and not run.rows and spec is not None:
                    pass  # reported as missing below (no metrics)
        for rd, spec in expected.items():
            run = next((r for r in col.runs if r.dir == rd), None)
            if run is None:
                why = "run directory not found" if not rd.exists() else "no config.json (never started?)"
                col.missing.append({**{k: spec.get(k) for k in ("env", "algo", "seed")}, "dir": _rel(rd), "why": why})
            elif not run.rows:
                col.missing.append({**{k: spec.get(k) for k in ("env", "algo", "seed")}, "dir": _rel(rd),
                                    "why": "no metrics yet"})
    col.runs = [r for r in col.runs if r.rows]
    col.runs.sort(key=lambda r: (r.env, _method_key(r.algo), r.seed))
    return col


# ----------------------------------------------------------------------------- aggregation
@dataclass
class Curve:
    x: np.ndarray  # (T,)
    mean: np.ndarray  # (T,)
    half: np.ndarray  # (T,) CI half-width, NaN where n < 2
    n: np.ndarray  # (T,) seeds present
    values: np.ndarray  # (R, T) per run, NaN outside a run's range


def smooth_series(y: np.ndarray, k: int) -> np.ndarray:
    """Centred moving average over ``k`` consecutive points (fewer at the ends); k <= 1: unchanged."""
    if k <= 1 or y.size == 0:
        return y
    lo, hi = (k - 1) // 2, k // 2
    c = np.concatenate([[0.0], np.cumsum(y)])
    idx = np.arange(y.size)
    a, b = np.maximum(idx - lo, 0), np.minimum(idx + hi + 1, y.size)
    return (c[b] - c[a]) / (b - a)


def align(runs: Sequence[Run], key: str, grid: Optional[np.ndarray] = None, smooth: int = 1
          ) -> tuple[np.ndarray, np.ndarray]:
    """(grid, values (R, T)): each run's series (moving-averaged over ``smooth`` points first)
    linearly interpolated on the grid inside its range."""
    series = [(x, smooth_series(y, smooth)) for x, y in (r.series(key) for r in runs)]
    if grid is None:
        xs = [x for x, _ in series if x.size]
        grid = np.unique(np.concatenate(xs)) if xs else np.zeros(0)
    vals = np.full((len(runs), grid.size), np.nan)
    for i, (x, y) in enumerate(series):
        if x.size == 0:
            continue
        inside = (grid >= x[0]) & (grid <= x[-1])
        vals[i, inside] = np.interp(grid[inside], x, y)
    return grid, vals


def curve(runs: Sequence[Run], key: str, confidence: float = 0.95, grid: Optional[np.ndarray] = None,
          smooth: int = 1) -> Curve:
    grid, vals = align(runs, key, grid, smooth)
    means, halves, ns = [], [], []
    for j in range(grid.size):
        m, h, n = mean_ci(vals[:, j], confidence)
        means.append(m)
        halves.append(h)
        ns.append(n)
    return Curve(grid, np.asarray(means), np.asarray(halves), np.asarray(ns, int), vals)


def final_values(runs: Sequence[Run], key: str, window: int = 1) -> list[float]:
    """Per run: the mean of its last ``window`` values of ``key`` (NaN if it has none)."""
    out = []
    for r in runs:
        _, y = r.series(key)
        out.append(float(np.mean(y[-window:])) if y.size else float("nan"))
    return out


def second_half_values(runs: Sequence[Run], key: str) -> list[float]:
    """Per run: the mean of ``key`` over its test rounds at t_env >= t_max / 2.

    For ``normalized_bias`` the ratio of the means, (mean q_estimate - mean true_return) /
    |mean true_return|: a per-round ratio explodes when a round's true return is near 0.
    """
    if key == "normalized_bias":
        q, tr = second_half_values(runs, "q_estimate"), second_half_values(runs, "true_return")
        return [(a - b) / abs(b) if np.isfinite(a) and np.isfinite(b) and b != 0 else float("nan") for a, b in zip(q, tr)]
    out = []
    for r in runs:
        x, y = r.series(key)
        half = (r.t_max or r.t_env) / 2
        sel = y[x >= half]
        out.append(float(sel.mean()) if sel.size else float("nan"))
    return out


def groups(runs: Sequence[Run]) -> dict[str, dict[str, list[Run]]]:
    """{env: {algo: [runs]}} in a stable order."""
    g: dict[str, dict[str, list[Run]]] = {}
    for r in runs:
        g.setdefault(r.env, {}).setdefault(r.algo, []).append(r)
    return {e: dict(sorted(m.items(), key=lambda kv: _method_key(kv[0]))) for e, m in sorted(g.items())}


def normalized_return_curves(runs: Sequence[Run], confidence: float = 0.95, key: str = "test_return_mean",
                             smooth: int = 1) -> tuple[np.ndarray, dict[str, Curve], dict[str, tuple[float, float]]]:
    """The paper's figure 7. For every task, min and max of the methods' mean curves (over all methods
    and steps); each run normalized with its task's (min, max); per method, the mean over tasks of the
    per-task mean normalized curve, with the half-width t * sqrt(sum_k s_k^2 / n_k) / K.

    Returns (grid, {algo: Curve (values = per-task means, (K, T))}, {env: (min, max)}).
    """
    g = groups(runs)
    xs = [r.series(key)[0] for r in runs]
    xs = [x for x in xs if x.size]
    grid = np.unique(np.concatenate(xs)) if xs else np.zeros(0)
    bounds: dict[str, tuple[float, float]] = {}
    per_task: dict[str, dict[str, np.ndarray]] = {}  # algo -> env -> normalized values (R, T)
    for env, methods in g.items():
        curves = {a: curve(rs, key, confidence, grid, smooth) for a, rs in methods.items()}
        allm = np.concatenate([c.mean for c in curves.values()])
        allm = allm[np.isfinite(allm)]
        if allm.size == 0:
            continue
        lo, hi = float(allm.min()), float(allm.max())
        bounds[env] = (lo, hi)
        span = hi - lo
        for a, c in curves.items():
            norm = (c.values - lo) / span if span > 0 else np.where(np.isfinite(c.values), 0.5, np.nan)
            per_task.setdefault(a, {})[env] = norm
    out: dict[str, Curve] = {}
    for a in sorted(per_task, key=_method_key):
        envs = per_task[a]
        K = len(envs)
        means = np.full((K, grid.size), np.nan)
        var_over_n = np.full((K, grid.size), np.nan)
        ns = np.zeros((K, grid.size), int)
        for k, vals in enumerate(envs.values()):
            for j in range(grid.size):
                col = vals[:, j]
                col = col[np.isfinite(col)]
                ns[k, j] = col.size
                if col.size:
                    means[k, j] = col.mean()
                if col.size >= 2:
                    var_over_n[k, j] = col.var(ddof=1) / col.size
        mean = np.full(grid.size, np.nan)
        half = np.full(grid.size, np.nan)
        for j in range(grid.size):
            if np.all(np.isfinite(means[:, j])):  # every task of this method has data at this step
                mean[j] = means[:, j].mean()
                if np.all(np.isfinite(var_over_n[:, j])):
                    df = int(ns[:, j].min()) - 1
                    half[j] = t_quantile(0.5 + confidence / 2.0, df) * math.sqrt(var_over_n[:, j].sum()) / K
        out[a] = Curve(grid, mean, half, ns.min(axis=0) if K else np.zeros(grid.size, int), means)
    return grid, out, bounds


# ----------------------------------------------------------------------------- figures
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


def _band(ax, c: Curve, color, lab: Optional[str], ls: str = "-", lw: float = 1.6) -> None:
    ok = np.isfinite(c.mean)
    if not ok.any():
        return
    ax.plot(c.x[ok], c.mean[ok], ls, color=color, label=lab, lw=lw)
    okb = ok & np.isfinite(c.half)
    if okb.any():
        ax.fill_between(c.x, np.where(okb, c.mean - c.half, np.nan), np.where(okb, c.mean + c.half, np.nan),
                        color=color, alpha=0.18, lw=0)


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
                     title: Callable[[str, dict], str], log_scale: bool = False, zero_line: bool = False) -> Path:
    """One panel per task, one band (mean and CI of metric `key`) per method."""
    plt = _plt()
    g = groups(col.runs)
    colors = _colors(sorted({r.algo for r in col.runs}, key=_method_key))
    fig, axes = _grid_axes(plt, len(g))
    for ax, (env, methods) in zip(axes, g.items()):
        for a, rs in methods.items():
            _band(ax, curve(rs, key, confidence, smooth=smooth), colors[a], f"{label(a)} (n={len(rs)})")
        if zero_line:
            ax.axhline(0.0, color="black", lw=0.8)
        ax.set_title(title(env, methods))
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel)
        if log_scale:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(plt, fig, path)


def fig_learning_curves(col: Collection, path: Path, confidence: float, key: str = "test_return_mean",
                        ylabel: str = "test return", smooth: int = 1) -> Path:
    return _per_task_curves(col, path, key, confidence, smooth, ylabel,
                            lambda env, methods: f"{task_label(env)} ({_seeds_note(methods)}, {int(confidence * 100)}% CI)")


def fig_value_estimates(col: Collection, path: Path, confidence: float, log_scale: bool = False, smooth: int = 1) -> Path:
    """The paper's figure 9: estimate (solid) vs true return (dashed), one panel per task and method."""
    plt = _plt()
    g = groups(col.runs)
    algos = sorted({r.algo for r in col.runs}, key=_method_key)
    colors = _colors(algos)
    nrows, ncols = len(g), len(algos)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.0 * ncols, 3.3 * nrows), squeeze=False, sharex=True)
    for i, (env, methods) in enumerate(g.items()):
        # shared y range per task so the methods compare at a glance
        for j, a in enumerate(algos):
            ax = axes[i][j]
            rs = methods.get(a)
            if not rs:
                ax.set_visible(False)
                continue
            q = curve(rs, "q_estimate", confidence, smooth=smooth)
            tr = curve(rs, "true_return", confidence, smooth=smooth)
            _band(ax, q, colors[a], "estimate Q_tot")
            _band(ax, tr, "black", "true return", ls="--", lw=1.3)
            ax.set_title(f"{label(a)}, {task_label(env)} (n={len(rs)})", fontsize=9)
            ax.set_xlabel("environment steps")
            if j == 0:
                ax.set_ylabel("value")
            if log_scale:
                ax.set_yscale("symlog", linthresh=1.0)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        row = [axes[i][j] for j in range(ncols) if axes[i][j].get_visible()]
        if row:
            lo = min(ax.get_ylim()[0] for ax in row)
            hi = max(ax.get_ylim()[1] for ax in row)
            for ax in row:
                ax.set_ylim(lo, hi)
    return _save(plt, fig, path)


def fig_normalized_bias(col: Collection, path: Path, confidence: float, log_scale: bool = False, smooth: int = 1) -> Path:
    return _per_task_curves(col, path, "normalized_bias", confidence, smooth, "normalized bias",
                            lambda env, _: f"{task_label(env)}: (estimate - true) / |true|",
                            log_scale=log_scale, zero_line=True)


def fig_normalized_returns(col: Collection, path: Path, confidence: float, smooth: int = 1) -> Path:
    plt = _plt()
    _, curves, bounds = normalized_return_curves(col.runs, confidence, smooth=smooth)
    colors = _colors(list(curves))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for a, c in curves.items():
        _band(ax, c, colors[a], label(a))
    ax.set_title(f"mean normalized test return over {len(bounds)} task(s), {int(confidence * 100)}% CI")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("normalized return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, path)


def fig_ablation(col: Collection, path: Path, confidence: float, smooth: int = 1) -> Optional[Path]:
    """The paper's figure 10: RES / RE / S / QMIX (and RES-VDN / VDN): test return and bias per task."""
    present = {r.algo for r in col.runs}
    families = [[a for a in fam if a in present] for fam in ABLATION]
    families = [f for f in families if len(f) >= 2]
    if not families:
        return None
    plt = _plt()
    g = groups(col.runs)
    algos = [a for f in families for a in f]
    colors = _colors(algos)
    envs = list(g)
    fig, axes = plt.subplots(2, len(envs), figsize=(5.2 * len(envs), 6.6), squeeze=False)
    for j, env in enumerate(envs):
        for a in algos:
            rs = g[env].get(a)
            if not rs:
                continue
            _band(axes[0][j], curve(rs, "test_return_mean", confidence, smooth=smooth), colors[a], f"{label(a)} (n={len(rs)})")
            _band(axes[1][j], curve(rs, "bias", confidence, smooth=smooth), colors[a], label(a))
        axes[0][j].set_title(f"ablation, {task_label(env)}")
        axes[0][j].set_ylabel("test return")
        axes[1][j].set_ylabel("bias: estimate - true return")
        axes[1][j].axhline(0.0, color="black", lw=0.8)
        for ax in (axes[0][j], axes[1][j]):
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    return _save(plt, fig, path)


# ----------------------------------------------------------------------------- the report
def _pm(m: float, h: float, nd: int = 2) -> str:
    if not np.isfinite(m):
        return "-"
    if not np.isfinite(h):
        return f"{m:.{nd}f}"
    return f"{m:.{nd}f} ± {h:.{nd}f}"


def final_table(col: Collection, confidence: float, window: int = 1) -> list[dict[str, Any]]:
    rows = []
    for env, methods in groups(col.runs).items():
        for a, rs in methods.items():
            row: dict[str, Any] = {"env": env, "algo": a, "n": len(rs), "t_env_min": min(r.t_env for r in rs),
                                   "t_env_max": max(r.t_env for r in rs), "seeds": [r.seed for r in rs]}
            for k in ("test_return_mean", "q_estimate", "true_return", "bias", "normalized_bias"):
                m, h, n = mean_ci(final_values(rs, k, window), confidence)
                row[k] = (m, h, n)
                m2, h2, n2 = mean_ci(second_half_values(rs, k), confidence)
                row[k + "_2nd_half"] = (m2, h2, n2)
            rows.append(row)
    return rows


def _common_settings(runs: Sequence[Run]) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Settings shared by every run, and per method the ones that differ between methods."""
    skip = {"out", "seed", "_meta", "progress"}
    cfgs = [{k: v for k, v in r.config.items() if k not in skip} for r in runs]
    if not cfgs:
        return {}, {}
    keys = set().union(*cfgs)
    common = {k: cfgs[0].get(k) for k in sorted(keys) if all(c.get(k) == cfgs[0].get(k) for c in cfgs)}
    per_method: dict[str, dict[str, Any]] = {}
    for r, c in zip(runs, cfgs):
        per_method.setdefault(r.algo, {}).update({k: v for k, v in c.items() if k not in common})
    return common, dict(sorted(per_method.items(), key=lambda kv: _method_key(kv[0])))


def _claims(col: Collection, confidence: float, window: int) -> list[str]:
    """Plain statements of the paper's claims against the data, per task (QMIX vs RES-QMIX)."""
    out = []
    pct = int(confidence * 100)
    for env, methods in groups(col.runs).items():
        q, res = methods.get("qmix"), methods.get("res_qmix")
        lines = [f"**{task_label(env)}**"]
        if not q:
            lines.append("- no QMIX runs: the claims cannot be checked.")
            out.append("\n".join(lines))
            continue
        for a in [x for x in ("qmix", "res_qmix", "re_qmix", "s_qmix") if x in methods]:
            rs = methods[a]
            b_fin = mean_ci(final_values(rs, "bias", window), confidence)
            b_half = mean_ci(second_half_values(rs, "bias"), confidence)
            nb_half = mean_ci(second_half_values(rs, "normalized_bias"), confidence)
            lines.append(f"- {label(a)} ({len(rs)} seeds): bias (estimate - true return) over the 2nd half of training "
                         f"{_pm(*b_half[:2])}, {_sign_verdict(*b_half[:2])} (normalized {_pm(*nb_half[:2])}); "
                         f"at the last test round {_pm(*b_fin[:2])}, {_sign_verdict(*b_fin[:2])}.")
        if res:
            d, h = welch_diff_ci(second_half_values(res, "bias"), second_half_values(q, "bias"), confidence)
            lines.append(f"- RES-QMIX bias minus QMIX bias (2nd half): {_pm(d, h)} ({_diff_verdict(d, h, 'RES-QMIX higher', 'RES-QMIX lower')}).")
            for k, name in (("test_return_mean", "test return"),):
                d1, h1 = welch_diff_ci(final_values(res, k, window), final_values(q, k, window), confidence)
                d2, h2 = welch_diff_ci(second_half_values(res, k), second_half_values(q, k), confidence)
                lines.append(f"- RES-QMIX {name} minus QMIX {name}: final {_pm(d1, h1)} "
                             f"({_diff_verdict(d1, h1, 'RES-QMIX higher', 'RES-QMIX lower')}), "
                             f"2nd-half mean {_pm(d2, h2)} ({_diff_verdict(d2, h2, 'RES-QMIX higher', 'RES-QMIX lower')}).")
        out.append("\n".join(lines))
    return out


def _sign_verdict(m: float, h: float) -> str:
    if not np.isfinite(m):
        return "no data"
    if not np.isfinite(h):
        return "over (one seed, no interval)" if m > 0 else "under (one seed, no interval)"
    if m - h > 0:
        return "overestimation (interval above 0)"
    if m + h < 0:
        return "underestimation (interval below 0)"
    return "not distinguishable from 0 (interval contains 0)"


def _diff_verdict(d: float, h: float, pos: str, neg: str) -> str:
    if not np.isfinite(d):
        return "no data"
    if not np.isfinite(h):
        return f"{pos if d > 0 else neg}, no interval"
    if d - h > 0:
        return f"{pos}, interval excludes 0"
    if d + h < 0:
        return f"{neg}, interval excludes 0"
    return "not distinguishable: the interval contains 0"


def write_report(paths: Sequence[str | Path], out: Optional[Path] = None, *, log_scale: bool = False,
                 confidence: float = 0.95, final_window: int = 1, notes: Optional[str] = None,
                 title: Optional[str] = None, command: Optional[str] = None, smooth: int = 1) -> Path:
    """Write OUT/REPORT.md and OUT/figures/*.png; return the REPORT.md path."""
    col = collect(paths)
    out = Path(out) if out is not None else Path(paths[0])
    fig_dir = out / FIG_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    figs: list[tuple[str, Path, str]] = []
    if col.runs:
        figs.append(("Learning curves (greedy test return)", fig_learning_curves(col, fig_dir / "learning_curves.png", confidence, smooth=smooth),
                     "Mean test return over seeds with the 95% confidence band, per task and method."))
        figs.append(("Value estimates against true returns (paper's figure 9)",
                     fig_value_estimates(col, fig_dir / "value_estimates.png", confidence, smooth=smooth),
                     "Solid: the mixer's Q_tot of the joint actions taken in greedy test episodes; dashed: the "
                     "discounted return actually collected from the same steps. Above the dashed line = overestimation."))
        if log_scale:
            figs.append(("Value estimates, symmetric log scale",
                         fig_value_estimates(col, fig_dir / "value_estimates_log.png", confidence, log_scale=True, smooth=smooth), ""))
        figs.append(("Normalized bias", fig_normalized_bias(col, fig_dir / "normalized_bias.png", confidence, log_scale, smooth),
                     "(q_estimate - true_return) / |true_return| at each test round (undefined, so absent, when the true return is 0)."))
        figs.append(("Mean normalized return across tasks (paper's figure 7)",
                     fig_normalized_returns(col, fig_dir / "normalized_returns.png", confidence, smooth),
                     "Each task's test returns min-max normalized with the minimum and maximum of the methods' mean "
                     "curves in that task, then averaged over tasks."))
        abl = fig_ablation(col, fig_dir / "ablation.png", confidence, smooth)
        if abl is not None:
            figs.append(("Ablation RES / RE / S / QMIX (paper's figure 10)", abl,
                         "Top: test return; bottom: bias of the value estimate."))

    pct = int(confidence * 100)
    L: list[str] = []
    L.append(f"# {title or 'Results'}")
    L.append("")
    L.append(f"Generated by `res-report` on {_dt.datetime.now().isoformat(timespec='seconds')} from "
             + ", ".join(f"`{s}`" for s in col.sources) + ".")
    if command:
        L.append(f"Regenerate with `{command}`.")
    L.append("")
    if notes:
        L.append(notes.rstrip())
        L.append("")
    g = groups(col.runs)
    L.append("## Runs")
    L.append("")
    if not col.runs:
        L.append("No runs with metrics found.")
    for env, methods in g.items():
        L.append(f"- {task_label(env)} (`{env}`): " + "; ".join(
            f"{label(a)} seeds {','.join(str(r.seed) for r in rs)} (t_env {min(r.t_env for r in rs)}"
            + (f"-{max(r.t_env for r in rs)}" if min(r.t_env for r in rs) != max(r.t_env for r in rs) else "") + ")"
            for a, rs in methods.items()))
    incomplete = [r for r in col.runs if not r.finished]
    if col.missing:
        L.append("")
        L.append(f"**Missing runs ({len(col.missing)})**, expected but without data:")
        for m in col.missing:
            L.append(f"- {m.get('env')} / {m.get('algo')} / seed {m.get('seed')}: {m['why']} (`{m['dir']}`)")
    if incomplete:
        L.append("")
        L.append(f"**Incomplete runs ({len(incomplete)})**, included up to the step they reached "
                 "(curves average the seeds present at each step):")
        for r in incomplete:
            L.append(f"- {r.env} / {r.algo} / seed {r.seed}: t_env {r.t_env} of {r.t_max}")
    if not col.missing and not incomplete and col.runs:
        L.append("")
        L.append("All expected runs are present and finished.")
    L.append("")

    common, per_method = _common_settings(col.runs)
    if common:
        L.append("## Settings")
        L.append("")
        L.append("Shared by every run: " + ", ".join(f"`{k}={json.dumps(v)}`" for k, v in common.items()) + ".")
        L.append("")
        if per_method:
            L.append("Per method: ")
            for a, d in per_method.items():
                L.append(f"- {label(a)} (`{a}`): " + ", ".join(f"`{k}={json.dumps(v)}`" for k, v in sorted(d.items())))
            L.append("")
        metas = [r.config.get("_meta", {}) for r in col.runs]
        if metas and metas[0]:
            v = metas[0].get("versions", {})
            L.append("Versions: " + ", ".join(f"{k} {val}" for k, val in v.items())
                     + f"; torch threads per run {metas[0].get('torch_threads')}; {metas[0].get('platform', '')}.")
            L.append("")

    if col.runs:
        table = final_table(col, confidence, final_window)
        which = "last test round" if final_window == 1 else f"mean of the last {final_window} test rounds"
        L.append("## Final values")
        L.append("")
        L.append(f"Per run the {which}; mean ± half-width of the {pct}% Student-t confidence interval over seeds.")
        L.append("")
        L.append("| task | method | seeds | t_env | test return | estimate Q_tot | true return | bias | normalized bias |")
        L.append("|---|---|---|---|---|---|---|---|---|")
        for row in table:
            t_env = str(row["t_env_min"]) if row["t_env_min"] == row["t_env_max"] else f"{row['t_env_min']}-{row['t_env_max']}"
            L.append(f"| {task_label(row['env'])} | {label(row['algo'])} | {row['n']} | {t_env} | "
                     + " | ".join(_pm(*row[k][:2]) for k in ("test_return_mean", "q_estimate", "true_return", "bias", "normalized_bias"))
                     + " |")
        L.append("")
        L.append(f"Averaged over each run's test rounds in the second half of training (t_env >= t_max / 2), less noisy "
                 f"than a single round (normalized bias here: (mean estimate - mean true return) / |mean true return| "
                 f"per run); same {pct}% intervals:")
        L.append("")
        L.append("| task | method | test return | estimate Q_tot | true return | bias | normalized bias |")
        L.append("|---|---|---|---|---|---|---|")
        for row in table:
            L.append(f"| {task_label(row['env'])} | {label(row['algo'])} | "
                     + " | ".join(_pm(*row[k + "_2nd_half"][:2]) for k in ("test_return_mean", "q_estimate", "true_return", "bias", "normalized_bias"))
                     + " |")
        L.append("")
        L.append("## The paper's claims against these runs")
        L.append("")
        L.append("Computed from the tables above (differences: Welch t-intervals over seeds).")
        L.append("")
        L.extend(c + "\n" for c in _claims(col, confidence, final_window))

    if figs:
        L.append("## Figures")
        L.append("")
        if smooth > 1:
            L.append(f"Every run's curve is a centred moving average over {smooth} logged points before the seeds are "
                     "aggregated (`--smooth`); the tables are not smoothed.")
            L.append("")
        for name, path, caption in figs:
            L.append(f"### {name}")
            L.append("")
            L.append(f"![{name}]({FIG_DIR}/{path.name})")
            L.append("")
            if caption:
                L.append(caption)
                L.append("")
    L.append("## How the numbers are computed")
    L.append("")
    L.append("Curves are aligned on `t_env` (each run linearly interpolated on the union of logged steps, inside its own "
             "range only), averaged over the seeds present at each step, with the Student-t interval "
             "mean ± t(0.975, n-1)·s/√n. `q_estimate` / `true_return` come from the greedy test episodes of "
             "`res-train`: the mixer's Q_tot of each taken joint action against the discounted return collected "
             "from that step (the paper's section 4 measure).")
    L.append("")
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPORT
    path.write_text("\n".join(L))
    return path


def res_report_main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="res-report",
                                description="REPORT.md and the paper's figures from res-sweep directories or res-train run directories.")
    p.add_argument("paths", nargs="+", metavar="SWEEP_OR_RUN_DIR")
    p.add_argument("--out", help="where REPORT.md and figures/ go (default: the first path)")
    p.add_argument("--log-scale", action="store_true", help="also draw the value estimates on a symmetric log axis")
    p.add_argument("--confidence", type=float, default=0.95, help="confidence level of the intervals (default 0.95)")
    p.add_argument("--final-window", type=int, default=1, help="final value = mean of each run's last K test rounds (default 1)")
    p.add_argument("--notes", help="a Markdown file inserted at the top of REPORT.md (kept across regenerations)")
    p.add_argument("--title", help="the report's title")
    p.add_argument("--smooth", type=int, default=1,
                   help="figures only: centred moving average of each run over K logged points (default 1: none)")
    args = p.parse_args(argv)
    if not 0.0 < args.confidence < 1.0:
        p.error("--confidence must be in (0, 1)")
    if args.final_window < 1:
        p.error("--final-window must be >= 1")
    if args.smooth < 1:
        p.error("--smooth must be >= 1")
    notes = None
    if args.notes:
        try:
            notes = Path(args.notes).read_text()
        except OSError as e:
            print(f"res-report: cannot read --notes: {e}", file=sys.stderr)
            return 2
    missing = [x for x in args.paths if not Path(x).exists()]
    if missing:
        print("res-report: not found: " + ", ".join(missing), file=sys.stderr)
        return 2
    cmd = "res-report " + shlex.join(sys.argv[1:] if argv is None else list(argv))
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("res-report needs matplotlib: pip install res_core[train]", file=sys.stderr)
        return 3
    path = write_report(args.paths, Path(args.out) if args.out else None, log_scale=args.log_scale,
                        confidence=args.confidence, final_window=args.final_window, notes=notes,
                        title=args.title, command=cmd, smooth=args.smooth)
    col = collect(args.paths)
    print(f"res-report: {len(col.runs)} runs, {len(col.missing)} missing; wrote {path} and {path.parent / FIG_DIR}/")
    return 0


if __name__ == "__main__":
    sys.exit(res_report_main())
