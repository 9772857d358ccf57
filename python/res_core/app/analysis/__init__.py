"""``res-analyze``: what the results reports measure on runs, as markdown tables.

    res-analyze SWEEP_OR_RUN_DIR [...] [--softmax] [--continuation] [--horizon]
                [--episodes 64] [--extra 200] [--beta B] [--out FILE.md]

* ``--softmax`` (needs checkpoints): on greedy probe episodes, how far the RES softmax over the
  greedy subspace is from the max (``softmax.subspace_softmax_stats``).
* ``--continuation`` (needs checkpoints, a suite that runs past its limit): what the greedy policy
  earns past the limit, per block of one episode length (``continuation.continuation_blocks``).
* ``--horizon`` (metrics only): Q_tot against the k-step value that k target updates can have
  backed up (``horizon.target_horizon``).

Without a selection, every analysis whose inputs the runs have. Each path is a run directory, or a
directory of them (a sweep, a directory of snapshots). Probe episodes use seeds 5000.. (world),
7000.. (opponents), other than any run's test seeds. A table skips a run it cannot serve (an
unreadable checkpoint, an env that no longer builds, no metrics) with a line saying why. Exit
codes: 0 written, 2 bad input (one line).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Optional, Sequence

from res_core.app.metrics import preset_label, task_label
from res_core.app.report.labels import label
from res_core.app.rundir import RunDirError

__all__ = ["res_analyze_main", "softmax_table", "continuation_table", "horizon_table"]


def _run_name(row: dict, arm: Optional[str] = None) -> str:
    """'RES-QMIX [res_beta=0.5] s0 (predator-prey, t_env 1000000)': the run's arm among the runs
    analysed together (res-report's arms), else its preset."""
    name = label(arm) if arm else preset_label(row["algo"])
    return f"{name} s{row['seed']} ({task_label(row['env'])}, t_env {row.get('t_env', '?')})"


def _arms(run_dirs: Sequence[Path]) -> dict[Path, str]:
    """{resolved run directory: its arm} over the runs analysed together, so that runs of one preset
    with different settings (two betas) are told apart; runs without metrics have none."""
    from res_core.app.report.aggregate import collect

    return {r.dir: r.arm for r in collect(list(run_dirs)).runs}


def _skip_line(run_dir: Path, e: BaseException) -> str:
    """'Skipped: RUN_DIR: why' (the first line of the error, the run directory named once)."""
    why = (str(e).splitlines() or [type(e).__name__])[0]
    return f"Skipped: {why}" if why.startswith(str(run_dir)) else f"Skipped: {run_dir}: {why}"


def _f(v: float, nd: int = 2) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def softmax_table(run_dirs: Sequence[Path], n_episodes: int, beta: Optional[float],
                  arms: Optional[dict[Path, str]] = None) -> list[str]:
    """Markdown lines: one row per run of ``softmax.softmax_weights``; ``arms`` as from ``_arms``
    (default: the arms among ``run_dirs``)."""
    from res_core.app.analysis.softmax import softmax_weights

    lines = ["| run | beta | joint actions n·K | Q_tot spread (max − min) | largest weight | effective joint actions "
             "| max Q_tot − softmax mean |", "|---|---|---|---|---|---|---|"]
    arms = _arms(run_dirs) if arms is None else arms
    skipped = []
    for d in run_dirs:
        try:
            s = softmax_weights(d, n_episodes, beta)
        except (RunDirError, ValueError) as e:  # its checkpoint or its env (ConfigError is a ValueError)
            skipped.append(_skip_line(d, e))
            continue
        lines.append(f"| {_run_name(s, arms.get(Path(d).resolve()))} | {s['beta']:g} | {s['joint']} | {_f(s['spread'])} | {s['w_max']:.3f} "
                     f"| {_f(s['effective'])} | {_f(s['taken_off'])} |")
    if len(lines) == 2:
        lines = [f"No run here could be analysed ({len(skipped)} skipped)."]
    return lines + [f"\n{s}" for s in skipped]


def continuation_table(run_dirs: Sequence[Path], n_episodes: int, extra_steps: int,
                       arms: Optional[dict[Path, str]] = None) -> list[str]:
    """Markdown lines: the blocks of ``continuation.continuation_blocks`` for every run; ``arms`` as
    in ``softmax_table``."""
    from res_core.app.analysis.continuation import continuation_blocks

    rows, skipped = [], []
    arms = _arms(run_dirs) if arms is None else arms
    for d in run_dirs:
        try:
            rows.extend({**row, "arm": arms.get(Path(d).resolve())} for row in continuation_blocks(d, n_episodes, extra_steps))
        except (RunDirError, ValueError) as e:  # a suite whose episodes stop at the limit, a checkpoint or env unusable
            skipped.append(_skip_line(d, e))
    if not rows:
        return [f"No run here continues past its limit ({len(skipped)} skipped)."] + [f"\n{s}" for s in skipped]
    n = max(len(r["blocks"]) for r in rows)
    lines = [f"| run | recurrent state | quantity | {' | '.join(f'block {k}' for k in range(n))} |",
             "|---|---|---|" + "---|" * n]
    for r in rows:
        lines.append(f"| {_run_name(r, r['arm'])} | {r['recurrent']} | {r['quantity']} | " + " | ".join(_f(v) for v in r["blocks"]) + " |")
    return lines + [f"\n{s}" for s in skipped]


def _horizon_unservable(run) -> str:
    """Why ``target_horizon`` cannot measure ``run`` ('' when it can): the settings and the episode
    count it reads."""
    bad = [k for k in ("gamma", "target_update_interval")
           if not isinstance(run.config.get(k), (int, float)) or isinstance(run.config.get(k), bool)]
    if bad:
        return f"config.json has no numeric {' or '.join(bad)}"
    if not isinstance(run.rows[-1].get("episode"), (int, float)):
        return "its last metrics row has no episode count"
    return ""


def horizon_table(run_dirs: Sequence[Path]) -> list[str]:
    """Markdown lines: ``horizon.target_horizon`` of every run directory; a run without metrics, or
    whose config.json lacks what it needs (gamma, target_update_interval), is skipped with a line."""
    from res_core.app.analysis.horizon import target_horizon
    from res_core.app.report.aggregate import collect

    lines = ["| run | target updates by t_max | Q_tot | k-step value | cut return | continued value |",
             "|---|---|---|---|---|---|"]
    col = collect(list(run_dirs))
    skipped = [f"Skipped: {m['dir']}: {m['why']}" for m in col.missing]
    for run in sorted(col.runs, key=lambda r: (r.env, r.arm, r.seed)):
        why = _horizon_unservable(run)
        if why:
            skipped.append(f"Skipped: {run.dir}: {why}")
            continue
        h = target_horizon(run)
        lines.append(f"| {_run_name({**h, 't_env': run.t_env}, run.arm)} | {h['updates_by_t_max']} | {_f(h['q_tot'], 1)} "
                     f"| {_f(h['k_step'], 1)} | {_f(h['cut_return'], 1)} | {_f(h['continued_value'], 1)} |")
    if len(lines) == 2:
        lines = [f"No run here has metrics to analyse ({len(skipped)} skipped)."]
    return lines + [f"\n{s}" for s in skipped]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="res-analyze", description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", type=Path, metavar="SWEEP_OR_RUN_DIR")
    p.add_argument("--softmax", action="store_true", help="the softmax weights over the greedy subspace (checkpoints)")
    p.add_argument("--continuation", action="store_true", help="rewards past the limit, per block (checkpoints)")
    p.add_argument("--horizon", action="store_true", help="Q_tot against the k-step value (metrics)")
    p.add_argument("--episodes", type=int, default=64, help="probe episodes per run (default 64)")
    p.add_argument("--extra", type=int, default=200, help="steps past the limit for --continuation (default 200)")
    p.add_argument("--beta", type=float, default=None, help="beta of --softmax (default: each run's res_beta)")
    p.add_argument("--out", type=Path, default=None, help="write the tables to this markdown file (default: stdout)")
    return p


def res_analyze_main(argv: Optional[Sequence[str]] = None) -> int:
    """res-analyze (module docstring). Exit 0, or 2 with one line for bad input."""
    from res_core.app.analysis.runs import run_dirs

    p = _parser()
    a = p.parse_args(argv)
    if a.episodes < 1 or a.extra < 0 or (a.beta is not None and not (a.beta >= 0 and math.isfinite(a.beta))):
        print("res-analyze: --episodes must be >= 1, --extra >= 0 and --beta a finite number >= 0", file=sys.stderr)
        return 2
    every = not (a.softmax or a.continuation or a.horizon)
    lines: list[str] = []
    try:
        runs = run_dirs(a.paths)
        with_ckpt = run_dirs(a.paths, need_checkpoint=True) if (a.softmax or a.continuation) else None
        if a.horizon or every:
            lines += ["## Q_tot against the k-step value", "", *horizon_table(runs), ""]
        if every:
            try:
                with_ckpt = run_dirs(a.paths, need_checkpoint=True)
            except RunDirError:
                with_ckpt = []  # metrics only: the checkpoint analyses have nothing to read
        # the arms among all the runs given, read once, so that every table names a run alike
        arms = _arms(runs) if with_ckpt else {}
        if (a.softmax or every) and with_ckpt:
            lines += ["## The softmax over the greedy subspace", "", *softmax_table(with_ckpt, a.episodes, a.beta, arms), ""]
        if (a.continuation or every) and with_ckpt:
            lines += [f"## Rewards past the limit ({a.extra} steps)", "",
                      *continuation_table(with_ckpt, a.episodes, a.extra, arms), ""]
    except RunDirError as e:
        print(f"res-analyze: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    text = "\n".join(lines) + "\n"
    if a.out is None:
        sys.stdout.write(text)
    else:
        try:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(text)
        except OSError as e:
            print(f"res-analyze: cannot write --out {a.out}: {e.strerror}", file=sys.stderr)
            return 2
        print(f"res-analyze: wrote {a.out}", file=sys.stderr)
    return 0
