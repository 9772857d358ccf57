#!/usr/bin/env python
"""RESULTS.md of the BenchMARL comparison (run.py) from the runs' own marl-eval json logs.

    python docs/results/benchmarl/summary.py /work/sweeps/benchmarl --copy-logs docs/results/benchmarl/logs
    python docs/results/benchmarl/summary.py docs/results/benchmarl/logs      # from the committed logs

Each run directory (TASK-ARM-sSEED) holds BenchMARL's json log: per evaluation, the frames
collected so far and the 10 evaluation episodes' returns (the mean over agents of each agent's
episode reward, BenchMARL's "return"), and the csv scalars, among them the loss's mean Q_tot per
iteration. Per run and fifth of the run (res-report's windows): the mean evaluation return and the
mean Q_tot. Per arm: the mean over seeds with a 95 % t-interval; RES-QMIX − QMIX with Welch's
interval, in the Claims format of res-report (res_core.app.report.claims). Writes RESULTS.md and
returns.png beside this script (or --out).
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from res_core.app.report import mean_ci
from res_core.app.report.claims import HEADER, every_pair, one_arm
from res_core.app.report.fifths import fifth_bounds

HERE = Path(__file__).resolve().parent
RUN_NAME = re.compile(r"^(?P<task>[a-z_]+)-(?P<arm>[a-z_]+)-s(?P<seed>\d+)$")
ARM_LABELS = {"qmix": "QMIX (double-Q)", "res_qmix": "RES-QMIX"}


class Run(NamedTuple):
    """One finished run's curves."""
    eval_frames: np.ndarray   # (E,) int64: frames collected at each evaluation
    eval_return: np.ndarray   # (E,) float64: mean return of that evaluation's episodes
    iter_frames: np.ndarray   # (I,) int64: frames collected at the end of each iteration
    q_tot: np.ndarray         # (I,) float64: the loss's mean Q_tot(s, u) over that iteration's batches
    commit: str               # the code it ran on (run.py's code.json)


def read_run(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frames (E,), mean evaluation return (E,)) of one run, from its marl-eval json log."""
    logs = sorted(run_dir.glob("*/*.json")) or sorted(run_dir.glob("resqmix*.json"))
    if len(logs) != 1:
        raise SystemExit(f"{run_dir}: expected one BenchMARL json log, found {len(logs)}")
    data = json.loads(logs[0].read_text())
    (tasks,) = data.values()
    (algos,) = tasks.values()
    (seeds,) = algos.values()
    (run,) = seeds.values()
    steps = sorted((k for k in run if k.startswith("step_")), key=lambda k: int(k.split("_")[1]))
    frames = np.array([run[k]["step_count"] for k in steps], dtype=np.int64)
    returns = np.array([np.mean(run[k]["return"]) for k in steps], dtype=np.float64)
    return frames, returns


def read_scalar(run_dir: Path, pattern: str) -> np.ndarray:
    """(I,) float64: one csv scalar of BenchMARL's csv logger ("iteration,value" rows), by iteration."""
    (csv,) = sorted(run_dir.glob(f"**/scalars/{pattern}.csv"))
    rows = np.loadtxt(csv, delimiter=",", ndmin=2)  # (I, 2)
    return rows[np.argsort(rows[:, 0], kind="stable"), 1]


def load_run(run_dir: Path) -> Run:
    """A run's evaluation returns (json log), Q_tot per iteration (the loss's csv scalar) and commit."""
    frames, returns = read_run(run_dir)
    code = run_dir / "code.json"
    commit = (json.loads(code.read_text()).get("commit") if code.exists() else None) or "unknown"
    return Run(frames, returns, read_scalar(run_dir, "counters_total_frames").astype(np.int64),
               read_scalar(run_dir, "train_*_q_tot_mean"), commit)


def finished_run_dirs(root: Path) -> list[Path]:
    """The run directories (TASK-ARM-sSEED) under ``root`` that run.py marked done, saying which
    others it leaves out."""
    dirs = sorted(p for p in root.iterdir() if p.is_dir() and RUN_NAME.match(p.name))
    for unfinished in (d for d in dirs if not (d / "done.json").exists()):
        print(f"{unfinished.name}: not finished, left out")
    return [d for d in dirs if (d / "done.json").exists()]


def collect(root: Path) -> dict[str, dict[int, Run]]:
    """{arm: {seed: Run}} of the finished run directories under ``root``."""
    arms: dict[str, dict[int, Run]] = {}
    for run_dir in finished_run_dirs(root):
        m = RUN_NAME.match(run_dir.name)
        arms.setdefault(m["arm"], {})[int(m["seed"])] = load_run(run_dir)
    return arms


def copy_logs(root: Path, dest: Path) -> None:
    """The json log and the scalar csv files of every finished run, without configs, videos or
    checkpoints."""
    for run_dir in finished_run_dirs(root):
        for src in [*run_dir.glob("*/*.json"), *run_dir.glob("**/scalars/*.csv"), run_dir / "code.json", run_dir / "done.json"]:
            out = dest / run_dir.name / (src.name if src.suffix == ".json" else f"scalars/{src.name}")
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, out)


def fifth_mean(frames: np.ndarray, curve: np.ndarray, lo: float, hi: float) -> float:
    """The mean of ``curve`` (X,) over its points whose ``frames`` (X,) lie in [lo, hi), the
    windows of res-report's fifths (the last one holds the run's end)."""
    inside = (frames >= lo) & (frames < hi)
    return float(curve[inside].mean()) if inside.any() else float("nan")


def header_lines(root: Path, arms) -> list[str]:
    """The report's title and provenance: the command that regenerates it from ``root``, the runs,
    their last evaluation's frames and the commits they ran on."""
    shown = root.resolve()
    try:
        shown = shown.relative_to(HERE.parents[2])
    except ValueError:
        pass
    commits = sorted({r.commit for runs in arms.values() for r in runs.values()})
    lengths = sorted({int(r.eval_frames[-1]) for runs in arms.values() for r in runs.values()})
    runs = ", ".join(f"{ARM_LABELS.get(a, a)} seeds {sorted(r)}" for a, r in sorted(arms.items()))
    return ["# BenchMARL on VMAS: RES-QMIX against QMIX (double-Q)", "",
            f"Generated by `python docs/results/benchmarl/summary.py {shown}` from the runs' json logs. "
            f"Runs: {runs}; last evaluation at {lengths} frames; code {', '.join(commits)}.", ""]


def _band(ax, x: np.ndarray, values: np.ndarray, label: str) -> None:
    """Mean over seeds of values (seeds, X) with its 95 % t-interval."""
    stats = [mean_ci(values[:, i]) for i in range(values.shape[1])]
    mean = np.array([m for m, _, _ in stats])
    half = np.nan_to_num(np.array([h for _, h, _ in stats]))
    ax.plot(x, mean, label=label)
    ax.fill_between(x, mean - half, mean + half, alpha=0.2)


def figure(arms: dict[str, dict[int, Run]], out: Path) -> None:
    """returns.png: the evaluation return and the training Q_tot against frames, per arm."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_ret, ax_q) = plt.subplots(1, 2, figsize=(11, 4))
    for arm, runs in sorted(arms.items()):
        label = f"{ARM_LABELS.get(arm, arm)} (n={len(runs)})"
        e = min(r.eval_frames.size for r in runs.values())
        i = min(r.iter_frames.size for r in runs.values())
        first = next(iter(runs.values()))
        _band(ax_ret, first.eval_frames[:e], np.stack([r.eval_return[:e] for r in runs.values()]), label)
        _band(ax_q, first.iter_frames[:i], np.stack([r.q_tot[:i] for r in runs.values()]), label)
    ax_ret.set(xlabel="frames", ylabel="evaluation return (mean of 10 episodes)")
    ax_q.set(xlabel="frames", ylabel="mean Q_tot(s, u) of the training batches")
    ax_ret.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, help="the runs' directory (run.py --out) or the committed logs")
    p.add_argument("--copy-logs", type=Path, help="copy the runs' logs here first, then summarize the copy")
    p.add_argument("--out", type=Path, default=HERE)
    args = p.parse_args(argv)
    root = args.root
    if args.copy_logs is not None:
        copy_logs(root, args.copy_logs)
        root = args.copy_logs
    arms = collect(root)
    if not arms:
        print(f"{root}: no finished run")
        return 2
    t_max = max(int(r.eval_frames[-1]) for runs in arms.values() for r in runs.values())
    lines = header_lines(root, arms) + ["![evaluation return and Q_tot](returns.png)", "", "## Claims", "",
                                        "By fifth of the run's frames; each run's mean over the evaluations (or, for Q_tot, "
                                        "the iterations) that end in it.", "", *HEADER]
    for quantity, frames_of, curve_of in (("evaluation return", lambda r: r.eval_frames, lambda r: r.eval_return),
                                          ("Q_tot (training batches)", lambda r: r.iter_frames, lambda r: r.q_tot)):
        for lo, hi in fifth_bounds(t_max):
            window = f"frames {lo / 1e3:g}k–{min(hi, t_max) / 1e3:g}k"
            values = {ARM_LABELS.get(arm, arm): {s: fifth_mean(frames_of(r), curve_of(r), lo, hi) for s, r in runs.items()}
                      for arm, runs in sorted(arms.items())}
            lines += [one_arm(quantity, arm, window, v) for arm, v in values.items()]
            lines += every_pair(quantity, window, values)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "RESULTS.md").write_text("\n".join(lines) + "\n")
    figure(arms, args.out / "returns.png")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
