"""Command-line entry points: ``res-train`` (res_train_main) and ``res-plot`` (res_plot_main).

    res-train --env predator_prey --algo res_qmix --t-max 200000 --seed 0 --out runs/pp-res-s0
    res-train --resume runs/pp-res-s0 --t-max 400000
    res-train --config my.json --seed 3           # JSON object of settings; the command line wins
    res-train --list
    res-plot runs/pp-res-s0 runs/pp-qmix-s0 --out plots/pp --log-scale

Every TrainConfig field is an option (``--field-name``); ``res-train --help`` lists them with their
documentation. Also runnable as ``python -m res_core.cli``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

from res_core.learn.config import (
    FIELDS, RESUME_OVERRIDABLE, ConfigError, describe_presets, env_names, field_docs, field_type,
    from_dict, load_json, opponent_names, resolve, upgrade_saved_config, validate,
)


def _train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="res-train",
        description="Train RES (Regularized Softmax deep multi-agent Q-learning) and its baselines on the multi-agent particle tasks.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--list", action="store_true", help="print the environments, opponents and presets, then exit")
    p.add_argument("--config", metavar="FILE.json", help="JSON object of settings (overridden by the command line)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its checkpoint (only --t-max, --save-interval, --progress may change)")
    docs = field_docs()
    for name in FIELDS:
        typ, optional = field_type(name)
        flag = "--" + name.replace("_", "-")
        default = FIELDS[name].default
        help_ = docs.get(name, "") + ("" if optional else f" [default: {default}]")
        if typ is bool:
            p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, help=help_)
        else:
            p.add_argument(flag, dest=name, type=typ, metavar=typ.__name__.upper(), help=help_)
    return p


def _print_list() -> None:
    print("environments (--env): " + ", ".join(env_names()))
    print("opponents (--opponent): paper suite: " + ", ".join(opponent_names("paper"))
          + "; mpe2 suite: " + ", ".join(opponent_names("mpe2")))
    print(describe_presets())


def build_config(argv: Optional[Sequence[str]] = None):
    """Parse the command line into (resolved TrainConfig, resume flag). Raises ConfigError."""
    args = vars(_train_parser().parse_args(argv))
    if args.pop("list", False):
        return None, False
    config_file = args.pop("config", None)
    resume_dir = args.pop("resume", None)
    overrides = {k: v for k, v in args.items() if k in FIELDS}
    if resume_dir is not None:
        if config_file is not None:
            raise ConfigError("--config cannot be combined with --resume (the run's config.json is used)")
        bad = [k for k in overrides if k not in RESUME_OVERRIDABLE]
        if bad:
            raise ConfigError(
                "with --resume only " + ", ".join("--" + k.replace("_", "-") for k in RESUME_OVERRIDABLE)
                + " may change; got " + ", ".join("--" + k.replace("_", "-") for k in bad))
        cfg_path = Path(resume_dir) / "config.json"
        if not cfg_path.exists():
            raise ConfigError(f"cannot resume: {cfg_path} not found")
        saved = upgrade_saved_config(load_json(str(cfg_path)))
        saved["out"] = str(resume_dir)
        cfg = from_dict({**saved, **overrides})
        validate(cfg)
        return cfg, True
    settings = load_json(config_file) if config_file else {}
    settings.update(overrides)
    return resolve(from_dict(settings)), False


def res_train_main(argv: Optional[Sequence[str]] = None) -> int:
    try:
        cfg, resume = build_config(argv)
    except ConfigError as e:
        print(f"res-train: {e}", file=sys.stderr)
        return 2
    if cfg is None:
        _print_list()
        return 0

    from res_core.train import StopTraining, train

    print(f"res-train: {cfg.algo} on {cfg.env} (mixer={cfg.mixer}, target={cfg.target}, regularizer={cfg.regularizer}, "
          f"double_q={cfg.double_q}, beta={cfg.res_beta}, lambda={cfg.res_lambda}), seed {cfg.seed}, "
          f"t_max {cfg.t_max}, out {cfg.out}" + (" [resume]" if resume else ""), file=sys.stderr)
    try:
        result = train(cfg, resume=resume)
    except StopTraining as e:
        print(f"res-train: {e}", file=sys.stderr)
        return 1
    row = result.last_metrics or {}
    summary = {k: row.get(k) for k in ("t_env", "return_mean", "test_return_mean", "q_estimate", "true_return")}
    print(f"res-train: {result.reason} after {result.t_env} steps, {result.episode} episodes: {json.dumps(summary)}")
    if result.reason == "signal":
        print(f"res-train: interrupted; checkpoint saved. Continue with: res-train --resume {result.out} --t-max {cfg.t_max}")
    print(f"res-train: metrics in {result.out / 'metrics.jsonl'}, checkpoint in {result.out / 'checkpoint.pt'}")
    if result.plots:
        print("res-train: plots in " + ", ".join(str(p) for p in result.plots))
    return 0


def res_plot_main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="res-plot", description="Plot (and overlay) res-train runs: returns.png and value_estimates.png.")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories written by res-train")
    p.add_argument("--out", help="output directory (default: RUN_DIR/plots for one run, ./plots for several)")
    p.add_argument("--log-scale", action="store_true", help="symmetric log scale for the value estimates")
    p.add_argument("--labels", nargs="+", help="legend labels, one per run (default: algo env seed)")
    args = p.parse_args(argv)
    if args.labels and len(args.labels) != len(args.runs):
        print(f"res-plot: {len(args.labels)} labels for {len(args.runs)} runs", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (Path(args.runs[0]) / "plots" if len(args.runs) == 1 else Path("plots"))
    from res_core.plots import plot_runs
    try:
        paths = plot_runs(args.runs, out, log_scale=args.log_scale, labels=args.labels)
    except FileNotFoundError as e:
        print(f"res-plot: {e}", file=sys.stderr)
        return 1
    print("res-plot: wrote " + ", ".join(str(x) for x in paths))
    return 0


def main() -> None:  # python -m res_core.cli [plot] ...
    argv = sys.argv[1:]
    if argv and argv[0] == "plot":
        sys.exit(res_plot_main(argv[1:]))
    sys.exit(res_train_main(argv))


if __name__ == "__main__":
    main()
