#!/usr/bin/env python
"""RESULTS.md of the BenchMARL comparison (run.py) from the runs' own marl-eval json logs.

    python docs/results/benchmarl/summary.py /work/sweeps/benchmarl --copy-logs docs/results/benchmarl/logs
    python docs/results/benchmarl/summary.py docs/results/benchmarl/logs      # from the committed logs

Each run directory (TASK-ARM-sSEED) holds BenchMARL's json log: per evaluation, the frames
collected so far and the 10 evaluation episodes' returns (the mean over agents of each agent's
episode reward, BenchMARL's "return"). Per run: the mean return of each evaluation. Per arm: the
mean over seeds with a 95 % t-interval; RES-QMIX − QMIX with Welch's interval, in the Claims
format of res-report (res_core.app.report.claims). Writes RESULTS.md and returns.png beside
this script (or --out).
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np

from res_core.app.report import mean_ci
from res_core.app.report.claims import HEADER, every_pair, one_arm

HERE = Path(__file__).resolve().parent
RUN_NAME = re.compile(r"^(?P<task>[a-z_]+)-(?P<arm>[a-z_]+)-s(?P<seed>\d+)$")
ARM_LABELS = {"qmix": "QMIX (double-Q)", "res_qmix": "RES-QMIX"}


def read_run(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frames (E,), mean evaluation return (E,)) of one run, from its json log."""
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


def collect(root: Path) -> dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """{arm: {seed: (frames, returns)}} of the run directories under ``root``."""
    arms: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
    for run_dir in sorted(p for p in root.iterdir() if p.is_dir() and RUN_NAME.match(p.name)):
        m = RUN_NAME.match(run_dir.name)
        if not (run_dir / "done.json").exists():
            print(f"{run_dir.name}: not finished, left out")
            continue
        arms.setdefault(m["arm"], {})[int(m["seed"])] = read_run(run_dir)
    return arms


def copy_logs(root: Path, dest: Path) -> None:
    """The json log and the scalar csv files of every run, without configs, videos or checkpoints."""
    for run_dir in sorted(p for p in root.iterdir() if p.is_dir() and RUN_NAME.match(p.name)):
        for src in [*run_dir.glob("*/*.json"), *run_dir.glob("**/scalars/*.csv"), run_dir / "code.json", run_dir / "done.json"]:
            out = dest / run_dir.name / (src.name if src.suffix == ".json" else f"scalars/{src.name}")
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, out)


def window_values(runs: dict[int, tuple[np.ndarray, np.ndarray]], last: int) -> dict[int, float]:
    """{seed: mean of the last ``last`` evaluations' returns}."""
    return {seed: float(ret[-last:].mean()) for seed, (_, ret) in runs.items() if ret.size}


def figure(arms, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for arm, runs in sorted(arms.items()):
        length = min(f.size for f, _ in runs.values())
        frames = next(iter(runs.values()))[0][:length]
        values = np.stack([r[:length] for _, r in runs.values()])  # (seeds, E)
        stats = [mean_ci(values[:, e]) for e in range(length)]
        mean = np.array([m for m, _, _ in stats])
        half = np.nan_to_num(np.array([h for _, h, _ in stats]))
        ax.plot(frames, mean, label=f"{ARM_LABELS.get(arm, arm)} (n={values.shape[0]})")
        ax.fill_between(frames, mean - half, mean + half, alpha=0.2)
    ax.set_xlabel("frames")
    ax.set_ylabel("evaluation return (mean of 10 episodes)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, help="the runs' directory (run.py --out) or the committed logs")
    p.add_argument("--copy-logs", type=Path, help="copy the runs' logs here first, then summarize the copy")
    p.add_argument("--last", type=int, default=3, help="evaluations averaged for the final value (default 3)")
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
    lengths = {int(f[-1]) for runs in arms.values() for f, _ in runs.values()}
    first = {arm: window_values({s: (f[:1], r[:1]) for s, (f, r) in runs.items()}, 1) for arm, runs in arms.items()}
    final = {arm: window_values(runs, args.last) for arm, runs in arms.items()}
    labelled = lambda d: {ARM_LABELS.get(a, a): v for a, v in sorted(d.items())}  # noqa: E731
    lines = ["# BenchMARL on VMAS: RES-QMIX against QMIX (double-Q)", "",
             f"Generated by `python docs/results/benchmarl/summary.py {args.root}` from the runs' json logs "
             "(docs/results/benchmarl/logs). Runs: " + ", ".join(
                 f"{ARM_LABELS.get(a, a)} seeds {sorted(r)}" for a, r in sorted(arms.items()))
             + f"; last evaluation at {sorted(lengths)} frames.", "",
             "![evaluation return](returns.png)", "", "## Claims", "", *HEADER]
    for arm, values in labelled(first).items():
        lines.append(one_arm("evaluation return", arm, "first evaluation", values))
    for arm, values in labelled(final).items():
        lines.append(one_arm("evaluation return", arm, f"last {args.last} evaluations", values))
    lines += every_pair("evaluation return", f"last {args.last} evaluations", labelled(final))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "RESULTS.md").write_text("\n".join(lines) + "\n")
    figure(arms, args.out / "returns.png")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
