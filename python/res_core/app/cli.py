"""Command-line entry points: ``res-train`` (res_train_main) and ``res-plot`` (res_plot_main).

    res-train --env predator_prey --algo res_qmix --t-max 200000 --seed 0 --out runs/pp-res-s0
    res-train --resume runs/pp-res-s0 --t-max 400000
    res-train --config my.json --seed 3           # JSON object of settings; the command line wins
    res-train --list
    res-plot runs/pp-res-s0 runs/pp-qmix-s0 --out plots/pp --log-scale

Every TrainConfig field is an option (``--field-name``); ``res-train --help`` lists them with their
documentation. Also runnable as ``python -m res_core.app.cli``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import warnings
from pathlib import Path
from typing import Any, Iterator, NoReturn, Optional, Sequence

from res_core.app import rundir
from res_core.app.config import (
    FIELDS, ConfigError, describe_presets, field_docs, field_type, from_dict, load_json, resolve,
    upgrade_saved_config, validate,
)
from res_core.app.envs.paper.opponent_policies import OpponentFileError
from res_core.app.envs.registry import SUITES
from res_core.app.errors import EnvWarning
from res_core.app.rundir import RESUME_OVERRIDABLE, RunDirError


#: Other spellings of some options (a field keeps its own flag, ``--field-name``, too).
FLAG_SYNONYMS = {"use_tensorboard": ("--tensorboard",)}


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage of res-train is one line per setting)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _int_arg(text: str) -> int:
    """An integer option: 200000, 2e5 or 1e8 (a float literal with an integral value)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid integer {text!r}") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"invalid integer {text!r} (not a whole number)")
    return int(value)


def _float_arg(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number {text!r}") from None


@contextlib.contextmanager
def one_line_warnings(prog: str) -> Iterator[None]:
    """Show RunDirWarnings (a torn metrics line, ...) and EnvWarnings as one line 'prog: warning: ...' on stderr."""
    old = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ARG001
        if issubclass(category, (rundir.RunDirWarning, EnvWarning)):
            print(f"{prog}: warning: {message}", file=sys.stderr)
        else:
            old(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():  # restores showwarning and the filters on exit
        warnings.simplefilter("always", rundir.RunDirWarning)
        warnings.simplefilter("default", EnvWarning)  # once per message: the train and test envs warn alike
        warnings.showwarning = show
        yield


def _train_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="res-train",
        description="Train RES (Regularized Softmax deep multi-agent Q-learning) and its baselines on the multi-agent particle tasks.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--list", action="store_true", help="print the environments, opponents and presets, then exit")
    p.add_argument("--config", metavar="FILE.json", help="JSON object of settings (overridden by the command line)")
    overridable = ", ".join("--" + k.replace("_", "-") for k in RESUME_OVERRIDABLE)
    p.add_argument("--resume", metavar="RUN_DIR", help=f"continue the run in RUN_DIR from its checkpoint (only {overridable} may change)")
    docs = field_docs()
    for name in FIELDS:
        typ, optional = field_type(name)
        flags = ["--" + name.replace("_", "-"), *FLAG_SYNONYMS.get(name, ())]
        default = FIELDS[name].default
        help_ = docs.get(name, "") + ("" if optional else f" [default: {default}]")
        if typ is bool:
            p.add_argument(*flags, dest=name, action=argparse.BooleanOptionalAction, help=help_)
        else:
            parse = {int: _int_arg, float: _float_arg}.get(typ, typ)
            p.add_argument(*flags, dest=name, type=parse, metavar=typ.__name__.upper(), help=help_)
    return p


def parse_overrides(argv: Sequence[str]) -> dict[str, Any]:
    """The TrainConfig settings given by res-train options (e.g. a sweep's pass-through options),
    as {field name: value}. argparse errors exit with code 2, like res-train."""
    args = vars(_train_parser().parse_args(list(argv)))
    return {k: v for k, v in args.items() if k in FIELDS}


def to_argv(settings: dict[str, Any]) -> list[str]:
    """res-train options that set ``settings`` ({field name: value}); the inverse of parse_overrides."""
    argv: list[str] = []
    for name, value in settings.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + name.replace("_", "-"))
        else:
            argv += [flag, str(value)]
    return argv


def _print_list() -> None:
    print("environments (--env-suite, --env, --opponent; the first opponent is the default):")
    for suite in SUITES.values():
        if suite.tasks is None:
            print(f"  {suite.name}: any PettingZoo ParallelEnv, --env MODULE[:FACTORY] (e.g. pettingzoo.sisl.pursuit_v6)")
            continue
        for task in suite.tasks:
            print(f"  {suite.name}: {task} (opponents: {', '.join(suite.opponent_names(task))})")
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
        if not Path(resume_dir).is_dir():
            raise ConfigError(f"cannot resume: {resume_dir} " + ("is not a directory" if Path(resume_dir).exists() else "not found"))
        try:
            saved = upgrade_saved_config(rundir.read_config(Path(resume_dir)))
        except RunDirError as e:
            raise ConfigError(f"cannot resume: {e}") from None
        saved["out"] = str(resume_dir)
        cfg = from_dict({**saved, **overrides})
        validate(cfg)
        return cfg, True
    settings = load_json(config_file) if config_file else {}
    settings.update(overrides)
    return resolve(from_dict(settings)), False


def res_train_main(argv: Optional[Sequence[str]] = None) -> int:
    """res-train. Exit codes: 0 done or interrupted cleanly (checkpoint saved), 1 stopped by a
    non-finite loss, 2 bad input (settings, --out, --resume, --config, a locked or unusable run
    directory, a full disk), each with a one-line message on stderr."""
    with one_line_warnings("res-train"):
        return _res_train(argv)


def _res_train(argv: Optional[Sequence[str]]) -> int:
    try:
        cfg, resume = build_config(argv)
    except ConfigError as e:
        print(f"res-train: {e}", file=sys.stderr)
        return 2
    if cfg is None:
        _print_list()
        return 0

    from res_core.app.loop import StopTraining, train

    print(f"res-train: {cfg.algo} on {cfg.env} (mixer={cfg.mixer}, target={cfg.target}, regularizer={cfg.regularizer}, "
          f"double_q={cfg.double_q}, beta={cfg.res_beta}, lambda={cfg.res_lambda}), seed {cfg.seed}, "
          f"t_max {cfg.t_max}, out {cfg.out}" + (" [resume]" if resume else ""), file=sys.stderr)
    try:
        result = train(cfg, resume=resume)
    except StopTraining as e:
        print(f"res-train: {e}", file=sys.stderr)
        return 1
    except (ConfigError, RunDirError, OpponentFileError) as e:
        print(f"res-train: {e}", file=sys.stderr)
        return 2
    row = result.last_metrics or {}
    summary = {k: row.get(k) for k in ("t_env", "return_mean", "test_return_mean", "q_estimate", "true_return")}
    if result.steps_this_call == 0:
        print(f"res-train: {result.out} had already reached t_max={cfg.t_max} (nothing to train); "
              f"its last metrics row: {json.dumps(summary)}")
        return 0
    print(f"res-train: {result.reason} after {result.t_env} steps, {result.episode} episodes: {json.dumps(summary)}")
    if result.reason == "signal":
        print(f"res-train: interrupted; checkpoint saved. Continue with: res-train --resume {result.out} --t-max {cfg.t_max}")
    print(f"res-train: metrics in {result.out / 'metrics.jsonl'}, checkpoint in {result.out / 'checkpoint.pt'}")
    if result.plots:
        print("res-train: plots in " + ", ".join(str(p) for p in result.plots))
    return 0


def res_plot_main(argv: Optional[Sequence[str]] = None) -> int:
    """res-plot. Exit codes: 0 plots written, 2 bad input (a missing or malformed run directory,
    an unwritable --out), with a one-line message; skipped metrics lines are warned about."""
    with one_line_warnings("res-plot"):
        return _res_plot(argv)


def _res_plot(argv: Optional[Sequence[str]]) -> int:
    p = _Parser(prog="res-plot", description="Plot (and overlay) res-train runs: returns.png and value_estimates.png.")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories written by res-train")
    p.add_argument("--out", help="output directory (default: RUN_DIR/plots for one run, ./plots for several)")
    p.add_argument("--log-scale", action="store_true", help="symmetric log scale for the value estimates")
    p.add_argument("--labels", nargs="+", help="legend labels, one per run (default: algo env seed)")
    args = p.parse_args(argv)
    if args.labels and len(args.labels) != len(args.runs):
        print(f"res-plot: {len(args.labels)} labels for {len(args.runs)} runs", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (Path(args.runs[0]) / "plots" if len(args.runs) == 1 else Path("plots"))
    from res_core.app.plots import plot_runs
    try:
        paths = plot_runs(args.runs, out, log_scale=args.log_scale, labels=args.labels)
    except RunDirError as e:
        print(f"res-plot: {e}", file=sys.stderr)
        return 2
    print("res-plot: wrote " + ", ".join(str(x) for x in paths))
    return 0


def main() -> None:  # python -m res_core.app.cli [plot] ...
    argv = sys.argv[1:]
    if argv and argv[0] == "plot":
        sys.exit(res_plot_main(argv[1:]))
    sys.exit(res_train_main(argv))


if __name__ == "__main__":
    main()
