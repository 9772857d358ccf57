"""Reading runs and aggregating them over seeds: curves aligned on t_env, final values, tables.

Runs are grouped by (task, arm) from their ``config.json``; the seeds of a group are the samples. A
task is the env, and on the pettingzoo suite the env's settings too (:func:`assign_tasks`: module,
env_kwargs, team_reward, episode_limit), so two reward scales of one module are two tasks. An arm is
a preset plus the settings in which the runs of that task and preset differ (:func:`assign_arms`),
so runs of one preset at two values of beta are two groups, never pooled.
Curves are aligned on ``t_env``: the grid is the union of the logged steps of the group's runs, each
run is linearly interpolated on it inside its own range and is missing (NaN) outside it (never
extrapolated), so runs of unequal length are averaged over the seeds present at each step. Test-round
metrics (test return, value estimates) are taken at the step of their test round (``test_t_env``).

Every file is read by :func:`read_dir_files` (metrics through ``res_core.app.rundir.read_metrics``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from res_core.app.config import upgrade_saved_config
from res_core.app.envs.registry import SUITES
from res_core.app.report.labels import arm_name, method_key
from res_core.app.envs.paper.vec_env import EPISODE_LIMIT as PARTICLE_EPISODE_LIMIT
from res_core.app.report.stats import mean_ci, t_quantile, two_sided_quantile
from res_core.app.metrics import (BATTLE_WON_KEY, CUT_RETURN_KEYS, NON_FINITE_KEY, TEST_ROUND_KEYS, TRUE_VALUE_KEYS,
                                  normalized_bias)
from res_core.app.rundir import CONFIG, RESUME_OVERRIDABLE, read_metrics
from res_core.app.rundir import SWEEP_SPEC as MANIFEST

#: Test-round metrics, taken at their ``test_t_env`` (res_core.app.rundir owns the list).
TEST_KEYS = TEST_ROUND_KEYS
#: The columns of :func:`final_table` (each a (mean, half-width, n) over seeds): the estimate against
#: the return cut at the limit (every test round) and against the continued true value (sparse).
#: ``return_mean`` is the training return (epsilon-greedy episodes, epsilon at its floor after the
#: anneal), logged every log_interval: the return the authors' MPE curves most likely show, since
#: their runner skips test runs on MPE. ``test_battle_won_mean`` is the test win rate of runs that fight
#: battles (the smax suite; n = 0 for the others).
TABLE_KEYS = ("test_return_mean", "return_mean", *CUT_RETURN_KEYS, *TRUE_VALUE_KEYS, BATTLE_WON_KEY)


#: The suites of the paper's particle tasks: the fixed 25-step limit, and the authors' MPE runner.
PARTICLE_SUITES = ("paper", "mpe2")


@dataclass
class Run:
    dir: Path
    env: str
    algo: str
    seed: int
    t_max: Optional[int]
    config: dict
    rows: list[dict]
    arm: str = ""  #: what the report pools seeds over (assign_arms); the preset's name until then
    task: str = ""  #: the task it is compared within (assign_tasks); the env's name until then

    def __post_init__(self) -> None:
        self.arm = self.arm or self.algo
        self.task = self.task or self.env

    @property
    def suite(self) -> str:
        """The run's env suite (a run from before env_suite was mpe2's: ``upgrade_saved_config``)."""
        return str(upgrade_saved_config(self.config).get("env_suite"))

    @property
    def episode_limit(self) -> Optional[int]:
        """T, the run's time limit, from its config.json (:func:`episode_limit_of`)."""
        return episode_limit_of(self.config)

    @property
    def t_env(self) -> int:
        return int(self.rows[-1]["t_env"]) if self.rows else 0

    @property
    def finished(self) -> bool:
        return self.t_max is not None and self.t_env >= self.t_max

    @property
    def has_true_value(self) -> bool:
        """Some row of the run has a finite ``true_value``."""
        return self.series("true_value")[1].size > 0

    def true_value_missing_reason(self) -> Optional[str]:
        """Why the run has no ``true_value`` (None when it has one), from its config.json:
        a run of a suite whose episodes cannot run past their limit (mpe2, pettingzoo, smax),
        ``true_value_horizon`` 0, a run written before res-train measured it (no
        ``true_value_horizon`` in its config), or no test round measured it yet."""
        if self.has_true_value:
            return None
        name = self.config.get("env_suite")
        if name in SUITES and not SUITES[name].can_continue:
            limit = f"{self.episode_limit}-step limit" if self.episode_limit else "episode limit"
            return f"{name}-suite run: its episodes cannot run past the {limit}"
        if "true_value_horizon" not in self.config:
            return "written before res-train measured true_value (no true_value_horizon in its config.json)"
        if self.config.get("true_value_horizon") == 0:
            return "run with true_value_horizon=0 (not measured)"
        return "no test round has measured true_value yet"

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


def episode_limit_of(config: dict) -> Optional[int]:
    """T, the time limit of a run, from its config.json: the limit its env reported, where
    ``"_meta"`` records it (``env.info.episode_limit``); else the particle suites' (paper, mpe2, and
    runs from before env_suite) fixed limit; on the pettingzoo suite its ``episode_limit`` setting,
    else the ``max_cycles`` of its ``env_kwargs`` (what the adapter takes first), else None: the
    env's own default, which older config.json files do not record (and on any other suite)."""
    meta = config.get("_meta")
    env = meta.get("env") if isinstance(meta, dict) else None
    info = env.get("info") if isinstance(env, dict) else None
    recorded = info.get("episode_limit") if isinstance(info, dict) else None
    if isinstance(recorded, int) and not isinstance(recorded, bool) and recorded >= 1:
        return recorded
    cfg = upgrade_saved_config(config)
    if cfg.get("env_suite") in PARTICLE_SUITES:
        return PARTICLE_EPISODE_LIMIT
    if cfg.get("env_suite") != "pettingzoo":
        return None  # another suite's limit is what its env reported, and this run did not record it
    limit = cfg.get("episode_limit")
    if isinstance(limit, int) and not isinstance(limit, bool):
        return limit
    kwargs = _env_kwargs(cfg)
    cycles = kwargs.get("max_cycles") if isinstance(kwargs, dict) else None
    return cycles if isinstance(cycles, int) and not isinstance(cycles, bool) else None


def _env_kwargs(config: dict) -> Any:
    """The env_kwargs setting as a JSON value (a dict for a valid run); the raw text if it is not JSON."""
    raw = config.get("env_kwargs", "{}")
    try:
        return json.loads(raw) if isinstance(raw, str) else raw
    except ValueError:
        return raw


@dataclass
class DirFiles:
    """What res-report reads of one directory (a run directory, a sweep directory or neither)."""
    path: Path
    has_config: bool  # config.json exists: the directory is a run directory
    config: Optional[dict]  # parsed config.json; None when missing, unreadable or not a JSON object
    rows: list[dict]  # metrics.jsonl rows carrying a numeric t_env (torn or foreign lines skipped)
    manifest: Optional[dict]  # parsed sweep.json; None when missing, unreadable or not a JSON object


def read_dir_files(directory: str | Path) -> DirFiles:
    """The one place res-report reads run-directory files: config.json, metrics.jsonl (through
    ``res_core.app.sweep.read_metrics``) and sweep.json of ``directory``. Missing or malformed files read
    as None / no rows; nothing raises."""
    directory = Path(directory)

    def json_object(name: str) -> Optional[dict]:
        try:
            obj = json.loads((directory / name).read_text())
        except (OSError, ValueError):  # missing, unreadable, not UTF-8, not JSON
            return None
        return obj if isinstance(obj, dict) else None

    has_config = (directory / CONFIG).exists()
    config = json_object(CONFIG) if has_config else None
    rows = [r for r in read_metrics(directory) if isinstance(r.get("t_env"), (int, float))] if has_config else []
    manifest = json_object(MANIFEST) if (directory / MANIFEST).exists() else None
    return DirFiles(path=directory, has_config=has_config, config=config, rows=rows, manifest=manifest)


# The normalized biases and the (bias, baseline) they are the ratio of.
_RATIO_OF = {"normalized_bias": ("bias", "true_return"), "normalized_bias_value": ("bias_value", "true_value")}


def _renormalized(row: dict) -> dict:
    """``row`` with its normalized biases recomputed by today's rule (metrics.normalized_bias), so
    that runs logged before it (a float-residue baseline made a ratio of 1e15) read the same."""
    out = dict(row)
    for key, (bias, baseline) in _RATIO_OF.items():
        if key in row:
            out[key] = normalized_bias(row.get(bias), row.get(baseline))
    return out


def _run_from_files(files: DirFiles, expected_t_max: Optional[int] = None) -> Optional[Run]:
    """The Run of a run directory's files (None if its config.json is missing or unreadable)."""
    cfg = files.config
    if cfg is None:
        return None
    if cfg.get("true_value_horizon"):  # a paper-suite run that measured true_value: name how (upgrade_saved_config)
        cfg = upgrade_saved_config(cfg)
    t_max = expected_t_max if expected_t_max is not None else cfg.get("t_max")
    rows = [_renormalized(row) for row in files.rows]
    return Run(dir=files.path, env=str(cfg.get("env")), algo=str(cfg.get("algo")), seed=int(cfg.get("seed", 0)),
               t_max=int(t_max) if t_max is not None else None, config=cfg, rows=rows)


def load_run(run_dir: str | Path, expected_t_max: Optional[int] = None) -> Optional[Run]:
    """The Run of ``run_dir`` (None if it has no readable config.json); ``expected_t_max`` (from the
    sweep manifest) overrides the config's t_max to tell finished from incomplete runs."""
    return _run_from_files(read_dir_files(run_dir), expected_t_max)


class ReportInputError(ValueError):
    """Nothing to report on: no run found in the paths given has a metrics row (the message says
    what was found instead, in one line)."""


@dataclass
class Collection:
    runs: list[Run] = field(default_factory=list)  # the runs with at least one metrics row
    #: runs expected (sweep.json) or found (a config.json) without data: {env, algo, seed, dir, why}
    missing: list[dict] = field(default_factory=list)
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

    def add(files: DirFiles, t_max: Optional[int]) -> Optional[Run]:
        rd = files.path.resolve()
        if rd in seen:
            return None
        seen.add(rd)
        run = _run_from_files(replace(files, path=rd), t_max)
        if run is not None:
            col.runs.append(run)
        else:
            col.missing.append({"env": "?", "algo": "?", "seed": "?", "dir": _rel(rd),
                                "why": "config.json unreadable (not a JSON object)"})
        return run

    for p in map(Path, paths):
        col.sources.append(str(p))
        top = read_dir_files(p)
        if top.has_config:  # a run directory
            add(top, None)
            continue
        if not p.is_dir():
            col.missing.append({"env": "?", "algo": "?", "seed": "?", "dir": str(p), "why": "path not found"})
            continue
        manifest = top.manifest
        if manifest is not None:
            col.manifests.append(manifest)
        expected = {}
        if manifest:
            for r in manifest.get("runs", []):
                expected[(p / r["dir"]).resolve()] = r
        for rd in sorted(p.iterdir()):
            if not rd.is_dir():
                continue
            files = read_dir_files(rd)
            if files.has_config:
                spec = expected.get(rd.resolve())
                add(files, spec.get("t_max") if spec else None)  # one without metrics is reported below
        for rd, spec in expected.items():
            if not any(r.dir == rd for r in col.runs) and not any(m["dir"] == _rel(rd) for m in col.missing):
                why = "run directory not found" if not rd.exists() else "no config.json (never started?)"
                col.missing.append({**{k: spec.get(k) for k in ("env", "algo", "seed")}, "dir": _rel(rd), "why": why})
    for run in col.runs:  # found (given, in a sweep or expected by it) but nothing logged: listed, never dropped
        if not run.rows:
            col.missing.append({"env": run.env, "algo": run.algo, "seed": run.seed, "dir": _rel(run.dir),
                                "why": "no metrics yet (config.json but no metrics row)"})
    col.runs = [r for r in col.runs if r.rows]
    assign_tasks(col.runs)
    assign_arms(col.runs)
    col.runs.sort(key=lambda r: (r.task, method_key(r.arm), r.seed))
    return col


def no_runs_message(col: Collection) -> str:
    """Why ``col`` has nothing to report, in one line: the paths, and what was found in them."""
    where = ", ".join(col.sources)
    if not col.missing:
        return f"no run directories (config.json) in {where}"
    shown = "; ".join(f"{m['dir']}: {m['why']}" for m in col.missing[:3])
    more = f"; and {len(col.missing) - 3} more" if len(col.missing) > 3 else ""
    return f"no run in {where} has a metrics row ({shown}{more})"


#: The settings of a pettingzoo-suite run that are part of its task (its env, as the adapter builds
#: it): runs of one module that differ in one of them are never compared as one task.
TASK_SETTINGS = ("env_kwargs", "team_reward", "episode_limit")


def assign_tasks(runs: Sequence[Run]) -> None:
    """Set every run's ``task``: its env, plus, on the pettingzoo suite, each of TASK_SETTINGS
    whose value differs among the pettingzoo runs of that env (``env_kwargs`` compared as JSON, so
    spacing and key order do not split a task): ``pettingzoo.sisl.pursuit_v6[env_kwargs={...}]``."""
    by_env: dict[str, list[tuple[Run, dict[str, Any]]]] = {}
    for r in runs:
        cfg = upgrade_saved_config(r.config)
        if cfg.get("env_suite") == "pettingzoo":
            settings = {k: cfg.get(k) for k in TASK_SETTINGS}
            settings["env_kwargs"] = _env_kwargs(cfg)
            by_env.setdefault(r.env, []).append((r, settings))
    for env, members in by_env.items():
        varying = [k for k in TASK_SETTINGS if len({json.dumps(s[k], sort_keys=True) for _, s in members}) > 1]
        for r, s in members:
            r.task = arm_name(env, {k: s[k] for k in varying})


#: Settings that do not define an arm: a run's identity, its thread count, the settings a resume may
#: change (res_core.app.rundir.RESUME_OVERRIDABLE: t_max, progress, checkpoint and TensorBoard
#: intervals), and how often and whether the same quantities are measured (a run that does not
#: measure true_value is shown as "n of N seeds"). Runs of one task and preset that differ in any
#: other setting (beta, lambda, the continuation's recurrent state...) are different arms.
ARM_NEUTRAL_SETTINGS = frozenset({"env", "algo", "seed", "out", "_meta", "threads", *RESUME_OVERRIDABLE,
                                  "log_interval", "test_interval", "test_nepisode", "true_value_horizon",
                                  "true_value_interval"})


def assign_arms(runs: Sequence[Run]) -> None:
    """Set every run's ``arm``: its preset, plus each setting (outside ARM_NEUTRAL_SETTINGS) whose
    value differs among the runs of its (task, preset), so that no group pools seeds run with
    different settings. A setting a run does not record (written before it existed, and not filled
    in by upgrade_saved_config) or that computes nothing in it does not split its group."""
    by_preset: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        by_preset.setdefault((r.task, r.algo), []).append(r)
    for rs in by_preset.values():
        settings = [_arm_settings(r) for r in rs]
        keys = sorted(set().union(*settings))
        varying = [k for k in keys if len({json.dumps(s[k], sort_keys=True) for s in settings if k in s}) > 1]
        for r, s in zip(rs, settings):
            r.arm = arm_name(r.algo, {k: s[k] for k in varying if k in s})


def _arm_settings(run: Run) -> dict[str, Any]:
    """The settings of ``run`` that define its arm: its config (with the settings it predates filled
    in as that run used them, upgrade_saved_config) outside ARM_NEUTRAL_SETTINGS, without the
    continuation's settings when it does not measure true_value (they then compute nothing)."""
    config = upgrade_saved_config(run.config)
    settings = {k: v for k, v in config.items() if k not in ARM_NEUTRAL_SETTINGS}
    if not config.get("true_value_horizon"):
        settings.pop("true_value_recurrent", None)
    return settings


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


def _ratio(bias: float, baseline: float) -> float:
    v = normalized_bias(bias, baseline)
    return float("nan") if v is None else v


def _rounds(run: Run, key: str) -> list[tuple[float, dict]]:
    """(step, row) of every round that carries ``key``, in order: for test metrics the test rounds
    (the first row of each ``test_t_env``; the sparse ``TRUE_VALUE_KEYS`` only the rounds that
    measured true_value), for the others every logged row. All of a round's values come from its row."""
    sparse = key in TRUE_VALUE_KEYS or key == "normalized_bias_value"
    if key not in TEST_KEYS and not sparse:
        return [(float(r["t_env"]), r) for r in run.rows]
    out: list[tuple[float, dict]] = []
    for r in run.rows:
        x = r.get("test_t_env")
        if not isinstance(x, (int, float)) or (out and x <= out[-1][0]):
            continue  # no test round yet, or the same round repeated on the next line
        if sparse and r.get("true_value") is None and "true_value" not in r.get(NON_FINITE_KEY, ()):
            continue  # a round that did not measure true_value
        out.append((float(x), r))
    return out


def _value(row: dict, key: str) -> float:
    """A round's value of ``key``: the number, inf when it was non-finite (logged null and named in
    the row's ``non_finite``), NaN when the round has none."""
    v = row.get(key)
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    return math.inf if key in row.get(NON_FINITE_KEY, ()) else math.nan


def _mean_of_rounds(rows: list[dict], key: str) -> float:
    """The mean of ``key`` over these rounds: inf if one of them was non-finite, NaN if none has it."""
    if key in _RATIO_OF:
        num, den = (_mean_of_rounds(rows, k) for k in _RATIO_OF[key])
        return math.inf if math.isinf(num) or math.isinf(den) else _ratio(num, den)
    values = np.array([_value(r, key) for r in rows], float)
    if np.isinf(values).any():
        return math.inf
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else math.nan


def measured_true_value(runs: Sequence[Run]) -> bool:
    """Whether any run logged the continued value ``true_value`` (the tables and figures show its
    columns and panels only then)."""
    return any(r.has_true_value for r in runs)


def final_values(runs: Sequence[Run], key: str, window: int = 1) -> list[float]:
    """Per run: ``key`` over its last ``window`` rounds (``_rounds``: for the sparse true_value keys
    the last rounds that measured it), every value from those rounds' own rows; inf when one of them
    was non-finite (never an older round's value in its place), NaN when the run has none. The
    normalized biases are the ratio of the means (as in :func:`second_half_values`), so a last round
    whose baseline is 0 gives NaN, not an older round's ratio."""
    return [_mean_of_rounds([row for _, row in _rounds(r, key)][-window:], key) for r in runs]


def second_half_values(runs: Sequence[Run], key: str) -> list[float]:
    """Per run: the mean of ``key`` over its rounds at t_env >= t_max / 2 (inf if one was non-finite).

    For ``normalized_bias`` the ratio of the means, (mean q_estimate - mean true_return) /
    |mean true_return| = mean bias / |mean true_return|: a per-round ratio explodes when a round's
    true return is near 0. Likewise ``normalized_bias_value`` = mean bias_value / |mean true_value|,
    both over the rounds that measured true_value, so the estimate and the value are averaged over
    the same rounds.
    """
    return [window_values([r], key, (r.t_max or r.t_env) / 2)[0] for r in runs]


def window_values(runs: Sequence[Run], key: str, start: float, stop: float = math.inf) -> list[float]:
    """Per run: the mean of ``key`` over its rounds at ``start`` <= t_env < ``stop`` (a test
    metric's round at its ``test_t_env``; inf if one was non-finite, NaN if the window has none),
    with the normalized biases as ratios of the means (see :func:`second_half_values`). The windows
    [k T / 5, (k + 1) T / 5), the last one with ``stop`` = inf, give a run's fifths."""
    return [_mean_of_rounds([row for x, row in _rounds(r, key) if start <= x < stop], key) for r in runs]


def non_finite_seeds(runs: Sequence[Run], values: Sequence[float]) -> list[int]:
    """The seeds of ``runs`` whose value (of final_values / second_half_values) is non-finite."""
    return [r.seed for r, v in zip(runs, values) if math.isinf(v)]


def groups(runs: Sequence[Run]) -> dict[str, dict[str, list[Run]]]:
    """{task: {arm: [runs]}} in a stable order (the tasks of :func:`assign_tasks`, the arms of
    :func:`assign_arms`)."""
    g: dict[str, dict[str, list[Run]]] = {}
    for r in runs:
        g.setdefault(r.task, {}).setdefault(r.arm, []).append(r)
    return {e: dict(sorted(m.items(), key=lambda kv: method_key(kv[0]))) for e, m in sorted(g.items())}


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
    for a in sorted(per_task, key=method_key):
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
                    half[j] = t_quantile(two_sided_quantile(confidence), df) * math.sqrt(var_over_n[:, j].sum()) / K
        out[a] = Curve(grid, mean, half, ns.min(axis=0) if K else np.zeros(grid.size, int), means)
    return grid, out, bounds


def final_table(col: Collection, confidence: float, window: int = 1) -> list[dict[str, Any]]:
    """One row per (task, arm), naming the arm (``arm``) and its preset (``algo``): for every key of
    :data:`TABLE_KEYS`, ``row[key]`` = (mean, half-width, n) of :func:`final_values` over the seeds
    and ``row[key + "_2nd_half"]`` the same of :func:`second_half_values` (``mean_ci`` at
    ``confidence``; runs without the key are left out, so
    n counts the seeds that have it: 0 when no run of the group logged ``true_value``; the seeds
    whose value was non-finite are in ``row[key + "_non_finite"]``), plus
    ``n_true_value`` (seeds with a true_value) and ``no_true_value`` ({seed: why} for the others)."""
    rows = []
    for env, methods in groups(col.runs).items():
        for a, rs in methods.items():
            row: dict[str, Any] = {"env": env, "arm": a, "algo": rs[0].algo, "n": len(rs), "t_env_min": min(r.t_env for r in rs),
                                   "t_env_max": max(r.t_env for r in rs), "seeds": [r.seed for r in rs]}
            no_value = {r.seed: r.true_value_missing_reason() for r in rs if not r.has_true_value}
            row["n_true_value"] = len(rs) - len(no_value)
            row["no_true_value"] = no_value
            for k in TABLE_KEYS:
                for suffix, values in (("", final_values(rs, k, window)), ("_2nd_half", second_half_values(rs, k))):
                    row[k + suffix] = mean_ci(values, confidence)  # (mean, half-width, n) of the finite ones
                    row[k + suffix + "_non_finite"] = non_finite_seeds(rs, values)
            rows.append(row)
    return rows
