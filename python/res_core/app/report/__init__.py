"""``res-report``: the paper's figures and a results table from a sweep (or any res-train run directories).

    res-report sweeps/NAME                       # writes sweeps/NAME/REPORT.md and sweeps/NAME/figures/*.png
    res-report sweeps/A sweeps/B runs/x --out docs/results/mine --log-scale --notes notes.md

Inputs: sweep directories written by ``res-sweep`` (their ``sweep.json`` lists the expected runs, so
missing ones are reported) and/or run directories of ``res-train`` (``config.json`` +
``metrics.jsonl``); a run directory without a metrics row is listed as missing, and when no run
has one, res-report exits 2 with one line and writes nothing. Runs are grouped by (task, arm) from
their ``config.json``; the seeds of a group are the samples. A task is the env, and on the
pettingzoo suite its env_kwargs, team_reward and episode_limit too (two reward scales of one module
are never compared). An arm is a preset plus the settings in which that task's runs of the preset
differ, so runs at two values of beta are two arms (``RES-QMIX [res_beta=0.5]``), never pooled; the
measurement cadence, t_max and the thread count do not define arms (``ARM_NEUTRAL_SETTINGS``).
The text names each run's own episode limit and γ, and lists every run's starts and resumes
(t_env and commit of each segment).

Statistics. Curves are aligned on ``t_env``: the grid is the union of the logged steps of the
group's runs, each run is linearly interpolated on it inside its own range and is missing (NaN)
outside it (never extrapolated), so runs of unequal length are averaged over the seeds present at
each step (the number of seeds is reported). Test-round metrics (test return, value estimates) are
taken at the step of their test round (``test_t_env``). The band is the Student-t confidence
interval of the mean over seeds at level c = ``--confidence`` (default 0.95),
mean +- t_{(1+c)/2, n-1} s / sqrt(n) (s the sample standard deviation, n the seeds at that step; no
band for n = 1; quantiles from scipy.stats.t), and every text and figure title names that level.
"Final" values are each run's last test round (``--final-window K``: the mean of its last K test
rounds), then the t-interval over seeds; for the value-based columns (true_value, bias_value,
normalized_bias_value) the latest rounds that measured true_value, "n/a" (with the reason, from
config.json) for groups whose runs have none.

Figures (PNG, in ``OUT/figures``):
- ``learning_curves.png``: greedy test return per task, one line per method, mean and confidence band;
- ``value_estimates.png`` (the paper's figure 9): per task and method, the mixer's estimate
  ``q_estimate`` (solid) against its two baselines, each in its own panel (the second is often an
  order of magnitude larger): ``true_return`` (dashed; the discounted return cut at the episode
  limit, the paper's section 4) and below it ``true_value`` (dotted with markers; the same greedy
  episodes continued past the limit, what Q_tot estimates since the learner bootstraps through it;
  sparse: measured every ``true_value_interval``-th test round; absent on mpe2-suite and older runs);
  ``--log-scale`` also writes ``value_estimates_log.png`` (symmetric log axis);
- ``normalized_bias.png``: per task and method, top row (q_estimate - true_return) / |true_return|
  (the bias vs the cut return, which includes the time-limit bootstrapping effect), bottom row
  (q_estimate - true_value) / |true_value| (the bias vs the continued value: the overestimation itself);
- ``normalized_returns.png`` (figure 7): in each task the methods' mean test-return curves are
  min-max normalized with the task's minimum and maximum over all methods and steps, then averaged
  over tasks; the band combines the tasks' seed variances, t * sqrt(sum_k s_k^2 / n_k) / K with
  n - 1 = min_k n_k - 1 degrees of freedom;
- ``ablation.png`` (figure 10): RES / RE / S / QMIX (and RES-VDN / VDN when present): test return
  and bias per task.

The package: ``stats`` (t-intervals and the one verdict rule, ``interval_side``), ``labels``
(display names), ``aggregate`` (reading run directories, alignment over seeds, tables), ``claims``
(the Claims list: one row per comparison, which docs scripts print too), ``figures``, ``markdown``
(REPORT.md) and here the CLI.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Optional, Sequence

from res_core.app.report.aggregate import (Collection, Curve, DirFiles, ReportInputError, Run, align, collect, curve, final_table,
                                       final_values, groups, load_run, normalized_return_curves, read_dir_files,
                                       second_half_values, smooth_series, window_values)
from res_core.app.report.labels import label, task_label
from res_core.app.report.markdown import FIG_DIR, REPORT, write_report
from res_core.app.report.stats import (diff_ci_text, interval_side, level_text, mean_ci, mean_ci_text, quantile_text,
                                     t_cdf, t_quantile, welch_diff_ci)

__all__ = ["Collection", "Curve", "DirFiles", "ReportInputError", "Run", "align", "collect", "curve", "diff_ci_text", "final_table",
           "final_values", "groups", "interval_side", "label", "level_text", "load_run", "mean_ci", "mean_ci_text",
           "normalized_return_curves", "quantile_text",
           "read_dir_files", "res_report_main", "second_half_values", "smooth_series", "t_cdf", "t_quantile",
           "task_label", "welch_diff_ci", "window_values", "write_report", "FIG_DIR", "REPORT"]


def res_report_main(argv: Optional[Sequence[str]] = None) -> int:
    """The ``res-report`` console script; returns the exit code (0 ok, 2 bad input, 3 no matplotlib)."""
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
    try:
        path = write_report(args.paths, Path(args.out) if args.out else None, log_scale=args.log_scale,
                            confidence=args.confidence, final_window=args.final_window, notes=notes,
                            title=args.title, command=cmd, smooth=args.smooth)
    except ReportInputError as e:
        print(f"res-report: {e}", file=sys.stderr)
        return 2
    col = collect(args.paths)
    print(f"res-report: {len(col.runs)} runs, {len(col.missing)} missing; wrote {path} and {path.parent / FIG_DIR}/")
    return 0
