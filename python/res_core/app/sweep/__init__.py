"""``res-sweep``: a grid of ``res-train`` runs (tasks x methods x seeds) scheduled as Ray tasks.

    res-sweep --envs predator_prey,physical_deception --algos qmix,res_qmix,re_qmix,s_qmix \\
              --seeds 0-4 --t-max 300000 --out sweeps/NAME [--address RAY_ADDRESS] [--cpus-per-run 1] \\
              [any other res-train option, passed through: --test-nepisode 32 --lr 1e-3 ...]

Every combination is one ``res-train`` run, in its own directory ``OUT/<env>-<algo>-s<seed>``,
executed as a *subprocess* of a Ray task, so that a crash, an out-of-memory kill or a ``kill -9`` of
one run is isolated from the others and from the sweep. When the node or the Ray worker running a
run dies, Ray re-runs it elsewhere (``--max-retries``, default 3), and the re-run resumes from the
run's checkpoint; the sweep prints which attempt finished it. Locally Ray is started on this machine's
cores (``--num-cpus`` to use fewer); ``--address`` joins an existing cluster (``ray start --head``
on one node, ``ray start --address=HEAD:6379`` on the others, then ``--address HEAD:6379`` or
``--address auto`` on the head). On a cluster ``--out`` must be on a filesystem every node sees.

Re-running the same command is how a sweep is continued: a run is *finished* when it reached
t_max (``res_core.app.rundir.is_finished``) and is skipped; a run with a checkpoint that is not finished
is continued with ``res-train --resume RUN_DIR --t-max N``; a run directory without a checkpoint
(killed before its first checkpoint) is started afresh. Raising ``--t-max`` and re-running extends
every run (exactly: an extended run equals a fresh run to the new budget); the change is printed and
recorded in ``sweep.json``. A re-run whose pass-through options would give an existing run other
settings than its ``config.json`` is refused (exit code 2), naming the runs and settings: a sweep
never mixes settings across invocations. Only the resume-overridable options
(``res_core.app.rundir.RESUME_OVERRIDABLE``) may change.

While it runs, a summary of the runs done / running / queued / failed with their latest returns is
printed every ``--refresh`` seconds and written to ``OUT/sweep_status.json``. A failed run is
reported with the end of its log (``RUN_DIR/train.log``) and does not stop the others; the exit code
is 0 when every run finished, 1 otherwise. Ctrl-C (or SIGTERM) stops the runs cleanly: each
``res-train`` receives SIGTERM, writes its checkpoint and exits; re-run the command to continue.

``OUT/sweep.json`` records the grid (merged over invocations), which ``res-report`` uses to list
missing runs. Before anything starts (and with ``--dry-run``) every run's settings go through
res-train's own validation, repeated entries of --envs / --algos / --seeds are dropped with a note,
and a grid of more than ``MAX_RUNS_WITHOUT_YES`` runs needs ``--yes``. Ray is optional:
``pip install res_core[sweep]``.

The package: ``plan`` (the grid, run states, res-train arguments, the checks, sweep.json),
``execute`` (one run inside its Ray task), ``supervise`` (the tasks, the progress table, Ctrl-C).
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

from res_core.app import rundir
from res_core.app.rundir import ATTEMPT, CHECKPOINT, CONFIG, METRICS, TRAIN_LOG, RunDirError, is_finished, read_metrics  # noqa: F401
from res_core.app.sweep.execute import _pid_runs_in, execute_run, read_attempt, sweep_task  # noqa: F401
from res_core.app.sweep.plan import (MANIFEST, MAX_RUNS_WITHOUT_YES, RESERVED, RunSpec, check_existing_runs, check_out,  # noqa: F401
                                     check_runs, dedupe, fresh_args, parse_list, parse_seeds, run_name, train_args,
                                     update_manifest)
from res_core.app.sweep.supervise import STATUS, RunRecord, Supervisor, summary

INSTALL_HINT = "res-sweep needs Ray: pip install res_core[sweep]   (or: pip install 'ray>=2.9')"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="res-sweep",
        allow_abbrev=False,  # --seed/--env/--algo must not be taken for --seeds/--envs/--algos
        description="Run a grid of res-train runs (tasks x methods x seeds) as Ray tasks; re-run to resume. "
                    "Options not listed here are passed through to every res-train run.",
    )
    p.add_argument("--envs", type=parse_list, required=True, help="comma-separated tasks (res-train --list)")
    p.add_argument("--algos", type=parse_list, required=True, help="comma-separated presets (res-train --list)")
    p.add_argument("--seeds", type=parse_seeds, default=[0], help="seeds: 0-4, 0,1,2 or 0-2,7 (default 0)")
    p.add_argument("--t-max", type=int, required=True, help="environment steps per run")
    p.add_argument("--out", required=True, help="sweep directory; one run directory per combination inside")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join (HOST:PORT, ray://HOST:10001 or 'auto'); default: start Ray locally")
    p.add_argument("--num-cpus", type=int, default=None, help="local Ray only: CPUs to use (default: all cores)")
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs Ray reserves per run (default 1)")
    p.add_argument("--max-retries", type=int, default=3,
                   help="times Ray re-runs a run whose node or Ray worker died; the re-run resumes from the run's "
                        "checkpoint (default 3). A res-train that fails by itself is not retried.")
    p.add_argument("--refresh", type=float, default=30.0, help="seconds between summaries (default 30)")
    p.add_argument("--nice", type=int, default=None,
                   help="niceness of the res-train processes (default: that of res-sweep; Ray's workers run at 15)")
    p.add_argument("--dry-run", action="store_true", help="check everything and print what each run would do, start nothing")
    p.add_argument("--yes", action="store_true", help=f"start a grid of more than {MAX_RUNS_WITHOUT_YES} runs")
    p.add_argument("--train-cmd", default=None,
                   help="command that runs res-train (default: '<python> -m res_core.app.cli' of the Ray worker)")
    return p


def _check_arguments(args, extra: list[str]) -> Optional[str]:
    """The one-line reason the invocation's own options are refused (None: they are fine)."""
    for a in extra:
        if a.split("=", 1)[0] in RESERVED:
            return f"{a.split('=', 1)[0]} is set by res-sweep per run; use --envs/--algos/--seeds/--t-max/--out"
    if args.t_max <= 0:
        return f"--t-max must be > 0, got {args.t_max}"
    if args.cpus_per_run <= 0:
        return f"--cpus-per-run must be > 0, got {args.cpus_per_run}"
    if args.max_retries < 0:
        return f"--max-retries must be >= 0, got {args.max_retries}"
    if args.num_cpus is not None and args.num_cpus < 1:
        return f"--num-cpus must be >= 1, got {args.num_cpus}"
    if args.num_cpus is not None and args.address:
        return "--num-cpus applies to a local Ray only (the cluster at --address has its own CPUs)"
    if args.refresh <= 0:
        return f"--refresh must be > 0 seconds, got {args.refresh}"
    return None


def plan(args, extra: list[str]) -> tuple[list[RunRecord], dict[str, list[int]]]:
    """The runs of this invocation after every check; SystemExit(2) with one line if one fails."""
    def refuse(message: str) -> None:
        print(f"res-sweep: {message}", file=sys.stderr)
        raise SystemExit(2)

    for name in ("envs", "algos", "seeds"):
        unique, note = dedupe(f"--{name}", getattr(args, name))
        setattr(args, name, sorted(unique) if name == "seeds" else unique)
        if note:
            print(f"res-sweep: {note}", file=sys.stderr)
    n = len(args.envs) * len(args.algos) * len(args.seeds)
    if n > MAX_RUNS_WITHOUT_YES and not args.yes:
        refuse(f"{n} runs planned ({len(args.envs)} envs x {len(args.algos)} algos x {len(args.seeds)} seeds), more "
               f"than {MAX_RUNS_WITHOUT_YES}: check --seeds, or pass --yes to start them")
    out = Path(args.out).resolve()
    why = check_out(out)
    if why:
        refuse(why)
    specs = [RunSpec(e, a, s, out / run_name(e, a, s)) for e in args.envs for a in args.algos for s in args.seeds]
    problems = check_runs(specs, args.t_max, extra)
    if problems:
        refuse("res-train would refuse these runs: " + " | ".join(problems))
    problems, t_changes = check_existing_runs(specs, args.t_max, extra)
    if problems:
        refuse(f"refusing to mix settings across invocations in {out}: " + " | ".join(problems)
               + " (re-run with the options these runs were started with, or use a new --out)")
    if t_changes:
        olds = sorted({str(v[0]) for v in t_changes.values()})
        print(f"res-sweep: t_max of {len(t_changes)} existing run(s) changes from {', '.join(olds)} to {args.t_max} "
              f"(recorded in {out / MANIFEST})", file=sys.stderr)
    return [RunRecord(spec=s, state=rundir.run_state(s.dir, args.t_max)) for s in specs], t_changes


def _import_ray():
    try:
        import ray  # noqa: F401
    except ImportError:
        return None
    return ray


def res_sweep_main(argv: Optional[Sequence[str]] = None) -> int:
    """res-sweep. Exit codes: 0 every run finished, 1 some did not, 2 bad input, 3 no Ray."""
    parser = _parser()
    argv_list = list(argv) if argv is not None else sys.argv[1:]
    args, extra = parser.parse_known_args(argv_list)
    extra = extra[1:] if extra and extra[0] == "--" else extra
    err = _check_arguments(args, extra)
    if err:
        parser.error(err)
    try:
        records, t_changes = plan(args, extra)
    except SystemExit as e:
        return int(e.code)
    out, specs = Path(args.out).resolve(), [r.spec for r in records]
    if args.dry_run:
        for r in records:
            what = "skip (finished)" if r.state == "finished" else \
                "res-train " + shlex.join(train_args(r.spec, args.t_max, extra, r.state))
            print(f"{r.spec.name}: {what}")
        return 0
    try:
        out.mkdir(parents=True, exist_ok=True)
        if all(r.state == "finished" for r in records):
            update_manifest(out, args, extra, specs, argv_list, t_changes)
            for r in records:
                r.status = "skipped"
            print(summary(records, args.t_max, out, 0.0, final=True))
            print(f"res-sweep: all {len(records)} runs already finished (nothing to do); report: res-report {args.out}")
            return 0
        ray = _import_ray()
        if ray is None:
            print(INSTALL_HINT, file=sys.stderr)
            return 3
        update_manifest(out, args, extra, specs, argv_list, t_changes)
    except (OSError, RunDirError) as e:
        print(f"res-sweep: {e}", file=sys.stderr)
        return 2
    return _run_on_ray(ray, records, args, extra, out)


def _start_ray(ray, args) -> str | None:
    """Start or join Ray as ``args`` say; None, or why it did not start (one line)."""
    try:
        if args.address:
            ray.init(address=args.address, log_to_driver=False)
        else:
            ray.init(num_cpus=args.num_cpus or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False)
    except Exception as e:  # noqa: BLE001 - Ray raises bare Exception for a node that timed out
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        return f"Ray did not start{' at ' + args.address if args.address else ''}: {first}"
    return None


def _run_on_ray(ray, records: list[RunRecord], args, extra: list[str], out: Path) -> int:
    started_ray = not ray.is_initialized()
    if started_ray:
        why = _start_ray(ray, args)
        if why is not None:
            # nothing ran: the runs' directories are as they were, so the same command resumes
            print(f"res-sweep: {why}; no run was started, run the same command again to resume", file=sys.stderr)
            return 1
    res = ray.cluster_resources()
    print(f"res-sweep: {len(records)} runs ({len(args.envs)} envs x {len(args.algos)} algos x {len(args.seeds)} seeds), "
          f"t_max {args.t_max}, {args.cpus_per_run:g} CPU per run, Ray with {res.get('CPU', 0):g} CPUs"
          f"{' at ' + args.address if args.address else ' (local)'}; out {out}", flush=True)
    niceness = args.nice if args.nice is not None or not hasattr(os, "getpriority") else os.getpriority(os.PRIO_PROCESS, 0)
    sup = Supervisor(ray, records, args, extra, out, shlex.split(args.train_cmd) if args.train_cmd else None, niceness)
    try:
        sup.submit()
        sup.run()
    finally:
        if started_ray:
            ray.shutdown()
    bad = [r for r in records if r.status not in ("done", "skipped")]
    if bad:
        print(f"res-sweep: {len(bad)} of {len(records)} runs did not finish: "
              + ", ".join(f"{r.spec.name} ({r.status})" for r in bad), file=sys.stderr)
        for r in bad:
            if r.error:
                print(f"--- {r.spec.name}: {r.error}", file=sys.stderr)
        print("res-sweep: re-run the same command to retry / resume them", file=sys.stderr)
        return 1
    print(f"res-sweep: all {len(records)} runs finished; report: res-report {args.out}")
    return 0
