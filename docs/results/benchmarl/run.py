#!/usr/bin/env python
"""RES-QMIX against QMIX (double-Q) in BenchMARL, with BenchMARL's defaults, on one VMAS task.

    python docs/results/benchmarl/run.py --out /work/sweeps/benchmarl --seeds 0-2 --max-n-frames 300000
    python docs/results/benchmarl/summary.py /work/sweeps/benchmarl --copy-logs docs/results/benchmarl/logs

The two arms are res_core.benchmarl.ResQmix, which differ only in RES:
  * res_qmix: the shipped resqmix.yaml (target "res", res_beta 0.05, res_lambda 0.05);
  * qmix:     the same with target "max" and res_lambda 0: QMIX with a double-Q max target.
Everything else is BenchMARL's: experiment/base_experiment.yaml (off-policy: 6000 frames per
iteration from 10 envs, 1000 optimizer steps of 128 transitions, Adam 5e-5, soft target updates,
epsilon 0.8 -> 0.01 over a third of the frames), the MLP model, task vmas/<task>'s yaml. Changed:
the budget (--max-n-frames), evaluation every --evaluation-interval frames (10 episodes each, as
BenchMARL's default), rendering off, csv logs only. A finished run (its done.json) is skipped;
an interrupted one is started again (no checkpoints: a run's 1M-transition buffer is not worth a disk).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ARMS = {"res_qmix": {}, "qmix": {"target": "max", "res_lambda": 0.0}}


def parse_seeds(text: str) -> list[int]:
    """'0-2' or '0,1,2' -> [0, 1, 2]."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds += list(range(int(lo), int(hi or lo) + 1))
    return seeds


def run_one(arm: str, seed: int, task_name: str, max_n_frames: int, evaluation_interval: int, out: Path) -> None:
    from benchmarl.environments import VmasTask
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from res_core.app.provenance import code_provenance, dependency_versions
    from res_core.benchmarl import ResQmixConfig

    folder = out / f"{task_name}-{arm}-s{seed}"
    if (folder / "done.json").exists():
        print(f"{folder.name}: done, skipped")
        return
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.iterdir():  # an interrupted attempt starts again
        if old.is_dir():
            import shutil
            shutil.rmtree(old)
    algorithm = ResQmixConfig.get_from_yaml()
    for key, value in ARMS[arm].items():
        setattr(algorithm, key, value)
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = max_n_frames
    config.evaluation_interval = evaluation_interval
    config.render, config.loggers, config.save_folder = False, ["csv"], str(folder)
    task = getattr(VmasTask, task_name.upper()).get_from_yaml()
    print(f"{folder.name}: {max_n_frames} frames", flush=True)
    (folder / "code.json").write_text(json.dumps({**code_provenance(), "versions": dependency_versions(),
                                                  "arm": arm, "overrides": ARMS[arm]}, indent=1) + "\n")
    Experiment(task=task, algorithm_config=algorithm, model_config=MlpConfig.get_from_yaml(), seed=seed,
               config=config).run()
    (folder / "done.json").write_text(json.dumps({"max_n_frames": max_n_frames}) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path, help="directory of the runs (keep it outside the work tree)")
    p.add_argument("--task", default="balance", help="VMAS task (default balance)")
    p.add_argument("--seeds", default="0-2", help="seeds, e.g. 0-2")
    p.add_argument("--arms", default="qmix,res_qmix", help=f"comma-separated, of {', '.join(ARMS)}")
    p.add_argument("--max-n-frames", type=int, default=300_000)
    p.add_argument("--evaluation-interval", type=int, default=30_000, help="frames; a multiple of 6000")
    args = p.parse_args(argv)
    arms = args.arms.split(",")
    bad = [a for a in arms if a not in ARMS]
    if bad:
        p.error(f"--arms: unknown {', '.join(bad)}; valid: {', '.join(ARMS)}")
    for seed in parse_seeds(args.seeds):
        for arm in arms:
            run_one(arm, seed, args.task, args.max_n_frames, args.evaluation_interval, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
