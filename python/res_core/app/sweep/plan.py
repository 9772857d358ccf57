"""The plan of a sweep: its grid, each run's state and res-train arguments, the checks made before
anything starts (also by ``--dry-run``), and sweep.json."""
from __future__ import annotations

import argparse
import dataclasses
from collections import Counter
import datetime as _dt
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

from res_core.app import rundir
from res_core.app.envs.registry import env_label
from res_core.app.rundir import CHECKPOINT, RunDirError

MANIFEST = rundir.SWEEP_SPEC
#: res-train options the sweep sets itself (per run); they cannot be passed through.
RESERVED = ("--env", "--algo", "--seed", "--seeds", "--out", "--t-max", "--resume", "--list", "--config")
#: More runs than this in one invocation need --yes (a typo such as --seeds 0-1000000 must not start).
MAX_RUNS_WITHOUT_YES = 200


def now() -> str:
    return _dt.datetime.now().isoformat(timespec="seconds")


def parse_list(s: str) -> list[str]:
    items = [x.strip() for x in s.split(",") if x.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"empty list {s!r}")
    return items


def parse_seeds(s: str) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,2,5' -> [0, 2, 5]; '0-2,7' -> [0, 1, 2, 7] (repeats kept: ``dedupe``)."""
    seeds: list[int] = []
    try:
        for part in parse_list(s):
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad seeds {s!r}: use e.g. 0-4 or 0,1,2") from None
    if any(x < 0 for x in seeds):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0, got {s!r}")
    return seeds


def run_name(env: str, algo: str, seed: int) -> str:
    """A run's directory name: ``<task>-<algo>-s<seed>`` (a PettingZoo module path: its short label)."""
    return f"{env_label(env)}-{algo}-s{seed}"


@dataclass
class RunSpec:
    env: str
    algo: str
    seed: int
    dir: Path

    @property
    def name(self) -> str:
        return self.dir.name


def train_args(spec: RunSpec, t_max: int, extra: Sequence[str], state: str) -> list[str]:
    """The res-train arguments for one run (without the program)."""
    if state == "resume":
        # The rest comes from config.json (check_existing_runs made sure it equals what extra gives).
        from res_core.app.cli import parse_overrides, to_argv

        keep = {k: v for k, v in parse_overrides(extra).items() if k in rundir.RESUME_OVERRIDABLE and k != "t_max"}
        return ["--resume", str(spec.dir), "--t-max", str(t_max), *to_argv(keep)]
    return fresh_args(spec, t_max, extra)


def fresh_args(spec: RunSpec, t_max: int, extra: Sequence[str]) -> list[str]:
    """The res-train arguments that start ``spec`` afresh."""
    return ["--env", spec.env, "--algo", spec.algo, "--seed", str(spec.seed), "--t-max", str(t_max),
            "--out", str(spec.dir), *extra]


def check_existing_runs(specs: Sequence[RunSpec], t_max: int, extra: Sequence[str]) -> tuple[list[str], dict[str, list[int]]]:
    """Compare each existing run (one with a checkpoint) with what this invocation would start.

    Returns (problems, t_max changes): a problem per run whose config.json differs from the resolved
    config of ``res-train`` with this invocation's options in a setting that a resume cannot change
    (the message names the settings), or whose config.json is unreadable; and {run name: [old t_max,
    new t_max]} for the runs this invocation extends (or whose t_max it lowers).
    """
    from res_core.app.cli import build_config
    from res_core.app.config import ConfigError

    problems: list[str] = []
    t_changes: dict[str, list[int]] = {}
    for spec in specs:
        if not (spec.dir / CHECKPOINT).exists():
            continue  # nothing to keep: started afresh with this invocation's options
        try:
            saved = rundir.read_config(spec.dir)
        except RunDirError as e:
            problems.append(f"{spec.name}: {e}")
            continue
        try:
            wanted, _ = build_config(fresh_args(spec, t_max, extra))
        except ConfigError as e:
            problems.append(f"{spec.name}: {e}")
            continue
        diffs = rundir.config_differences(saved, dataclasses.asdict(wanted))
        if diffs:
            problems.append(f"{spec.name}: config.json != this invocation: " + "; ".join(diffs))
        if saved.get("t_max") != t_max:
            t_changes[spec.name] = [saved.get("t_max"), t_max]
    return problems, t_changes




def dedupe(name: str, items: Sequence[Any]) -> tuple[list[Any], Optional[str]]:
    """``items`` without repeats (first occurrence kept) and a note naming what was repeated."""
    counts = Counter(items)
    unique = list(counts)  # insertion order: the first occurrence
    repeated = [str(x) for x, c in counts.items() if c > 1]
    note = f"{name} lists {', '.join(repeated)} more than once; each runs once" if repeated else None
    return unique, note


def check_runs(specs: Sequence[RunSpec], t_max: int, extra: Sequence[str]) -> list[str]:
    """What res-train would refuse, per (env, algo) of the grid (the seeds do not change the rules):
    the messages of its own validation (``cli.build_config``)."""
    from res_core.app.cli import build_config
    from res_core.app.config import ConfigError

    problems, seen = [], set()
    for spec in specs:
        if (spec.env, spec.algo) in seen:
            continue
        seen.add((spec.env, spec.algo))
        try:
            build_config(fresh_args(spec, t_max, extra))
        except ConfigError as e:
            problems.append(f"{spec.env} / {spec.algo}: " + " ".join(str(e).split()))
        except SystemExit:  # argparse refused a pass-through option (it printed why)
            problems.append(f"{spec.env} / {spec.algo}: res-train refuses the pass-through options")
    return problems


def check_out(out: Path) -> Optional[str]:
    """Why ``--out`` cannot be a sweep directory (None: it can)."""
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file, not a directory"
    if (out / MANIFEST).exists():
        try:
            rundir.read_sweep_spec(out)
        except RunDirError as e:
            return str(e)
    return None


def update_manifest(out: Path, args, extra: list[str], specs: list[RunSpec], argv: list[str],
                    t_changes: Optional[dict[str, list[int]]] = None) -> None:
    """SWEEP_DIR/sweep.json: the grid merged over invocations (what res-report expects)."""
    old: dict[str, Any] = {}
    if (out / MANIFEST).exists():
        old = rundir.read_sweep_spec(out)  # malformed: RunDirError (never silently replaced)
    runs = {r["dir"]: r for r in old.get("runs", []) if isinstance(r, dict) and "dir" in r}
    for s in specs:
        runs[s.name] = {"env": s.env, "algo": s.algo, "seed": s.seed, "dir": s.name, "t_max": args.t_max}
    invocations = old.get("invocations", [])
    invocations.append({"time": now(), "argv": argv, "t_max": args.t_max,
                        "envs": args.envs, "algos": args.algos, "seeds": args.seeds, "extra": extra,
                        "t_max_changed": t_changes or {}})
    manifest = {
        "envs": list(dict.fromkeys(old.get("envs", []) + args.envs)),
        "algos": list(dict.fromkeys(old.get("algos", []) + args.algos)),
        "seeds": sorted(set(old.get("seeds", [])) | set(args.seeds)),
        "t_max": args.t_max,
        "extra": extra,
        "runs": sorted(runs.values(), key=lambda r: (r["env"], r["algo"], r["seed"])),
        "invocations": invocations[-50:],
    }
    rundir.write_json_atomic(out / MANIFEST, manifest)
