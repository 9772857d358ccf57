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
missing runs. Ray is optional: ``pip install res_core[sweep]``.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from res_core.app import rundir
from res_core.app.rundir import (  # noqa: F401 - the run directory's names and readers, re-exported
    ATTEMPT, CHECKPOINT, CONFIG, METRICS, TRAIN_LOG, RunDirError, is_finished, last_metrics, read_metrics, run_state,
)

INSTALL_HINT = "res-sweep needs Ray: pip install res_core[sweep]   (or: pip install 'ray>=2.9')"
MANIFEST = rundir.SWEEP_SPEC
STATUS = "sweep_status.json"
DONE_MARKER = rundir.DONE

# res-train options the sweep sets itself (per run); they cannot be passed through.
RESERVED = ("--env", "--algo", "--seed", "--seeds", "--out", "--t-max", "--resume", "--list", "--config")


# ----------------------------------------------------------------------------- grid and run state
def parse_list(s: str) -> list[str]:
    items = [x.strip() for x in s.split(",") if x.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"empty list {s!r}")
    return items


def parse_seeds(s: str) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,2,5' -> [0, 2, 5]; '0-2,7' -> [0, 1, 2, 7]."""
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
    return sorted(dict.fromkeys(seeds))


def run_name(env: str, algo: str, seed: int) -> str:
    return f"{env}-{algo}-s{seed}"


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


def _now() -> str:
    return _dt.datetime.now().isoformat(timespec="seconds")


_write_json = rundir.write_json_atomic  # RunDirError on failure


def _read_attempt(run_dir: Path) -> dict[str, Any]:
    """RUN_DIR/sweep_attempt.json; {} when it is missing, unreadable or not a JSON object."""
    try:
        return rundir.read_json_object(run_dir / ATTEMPT, "sweep attempt")
    except RunDirError:
        return {}


def _tail(path: Path, n: int = 25) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 64 * 1024))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    # tqdm writes carriage returns; keep the last state of each line.
    lines = [ln.split("\r")[-1] for ln in text.splitlines()]
    return "\n".join([ln for ln in lines if ln.strip()][-n:])


# ----------------------------------------------------------------------------- one run (inside a Ray task)
def _child_setup(niceness: Optional[int]):
    """In the res-train child, before exec: (Linux) SIGTERM when the Ray worker that started it dies
    (res-train then checkpoints), and the requested niceness (Ray runs its workers at niceness 15,
    which would put the runs behind every other process on a shared machine)."""
    def setup() -> None:
        if niceness is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, niceness)
            except (OSError, AttributeError):  # not permitted (lowering needs privileges) or not POSIX
                pass
        if sys.platform.startswith("linux"):
            try:
                import ctypes
                libc = ctypes.CDLL("libc.so.6", use_errno=True)
                libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
            except Exception:  # noqa: BLE001 - best effort
                pass
    return setup


def execute_run(args: list[str], run_dir: str, t_max: int, train_cmd: Optional[list[str]] = None,
                niceness: Optional[int] = None, attempt_meta: Optional[dict[str, Any]] = None) -> dict[str, Any]:
    """Run ``res-train ARGS`` as a subprocess, its output appended to RUN_DIR/train.log.

    RUN_DIR/sweep_attempt.json records the attempt (host, pid, start, and ``attempt_meta``) and,
    once res-train has exited, its end, return code and status. Returns {"status": "done" | "failed"
    | "interrupted", "returncode", "error", ...}. Usable without Ray.
    """
    rd = Path(run_dir)
    rd.mkdir(parents=True, exist_ok=True)
    cmd = list(train_cmd) if train_cmd else [sys.executable, "-m", "res_core.app.cli"]
    cmd += args
    attempt = {**(attempt_meta or {}), "host": socket.gethostname(), "started": time.time(), "started_iso": _now(),
               "cmd": cmd}
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    log_path = rd / TRAIN_LOG
    with open(log_path, "ab") as log:
        log.write(f"\n===== res-sweep {_now()} on {attempt['host']}: {shlex.join(cmd)}\n".encode())
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, preexec_fn=_child_setup(niceness) if os.name == "posix" else None)
        try:
            attempt["pid"] = proc.pid
            _write_json(rd / ATTEMPT, attempt)
            rc = proc.wait()
        except BaseException:  # ray.cancel (KeyboardInterrupt) or the worker shutting down
            proc.send_signal(signal.SIGTERM)  # res-train: finish the episode, checkpoint, exit
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            attempt.update(ended=time.time(), returncode=proc.returncode, status="interrupted")
            _write_json(rd / ATTEMPT, attempt)
            raise
    finished = is_finished(rd, t_max)
    if rc == 0 and finished:
        status, error = "done", None
    elif rc == 0:
        status, error = "interrupted", "res-train stopped before t_max (a signal?); re-run the sweep to resume it"
    else:
        why = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
        status, error = "failed", f"res-train {why}:\n{_tail(log_path)}"
    attempt.update(ended=time.time(), returncode=rc, status=status)
    _write_json(rd / ATTEMPT, attempt)
    return {"status": status, "returncode": rc, "error": error, "host": attempt["host"], "run_dir": str(rd)}


def _pid_runs_in(pid: int, run_dir: Path) -> bool:
    """Whether process ``pid`` is alive on this host and (Linux: by its command line) a res-train of
    ``run_dir``; elsewhere, whether it is alive."""
    if sys.platform.startswith("linux"):
        # A process inside execve shows an empty command line for a moment (the parent of a vfork
        # resumes before the new image's arguments are set up): look again before deciding.
        for _ in range(20):
            try:
                status = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode("utf-8", "replace")
            except (OSError, IndexError):
                return False
            if status == "Z":
                return False
            if cmdline:
                return str(run_dir) in cmdline
            time.sleep(0.05)
        return False
    try:
        os.kill(pid, 0)
    except (OSError, ValueError):
        return False
    return True


def _stop_orphan(lost: dict[str, Any], run_dir: Path, log_path: Path) -> None:
    """A lost attempt's res-train still alive on this host (its Ray worker died, not the machine):
    SIGTERM (it checkpoints and exits; PR_SET_PDEATHSIG has usually sent it already), wait up to
    120 s, then SIGKILL, so that two processes never write one run directory."""
    pid = lost.get("pid")
    if lost.get("host") != socket.gethostname() or not isinstance(pid, int) or not _pid_runs_in(pid, run_dir):
        return
    with open(log_path, "ab") as log:
        log.write(f"===== res-sweep {_now()}: the lost attempt's res-train (pid {pid}) is still running: "
                  "SIGTERM, waiting for its checkpoint\n".encode())
    sig = signal.SIGTERM
    deadline = time.time() + 120
    while _pid_runs_in(pid, run_dir):
        try:
            os.kill(pid, sig)
        except OSError:
            break
        if time.time() > deadline:
            sig = signal.SIGKILL
        time.sleep(0.5)


def sweep_task(env: str, algo: str, seed: int, run_dir: str, t_max: int, extra: list[str],
               train_cmd: Optional[list[str]], niceness: Optional[int], sweep_id: str) -> dict[str, Any]:
    """One attempt of one sweep run (the body of its Ray task).

    What the run needs is decided here, when the attempt starts, not when the sweep submitted it:
    Ray re-runs the task (``--max-retries``) when the node or the worker running it dies, and the
    re-run must resume from the checkpoint the lost attempt left (res-train refuses ``--out`` on a
    directory with a checkpoint), start afresh if there was none, or do nothing if the lost attempt
    had finished. A lost attempt is one of this sweep (``sweep_id``) whose sweep_attempt.json has
    no end; its res-train is stopped first if it survives on this host. The result of
    :func:`execute_run` gets ``attempt`` (1 for the first) and ``resumed_from`` (None when started
    afresh; else the t_env of the last metrics line found, which res-train cuts back to its checkpoint).
    """
    rd = Path(run_dir)
    rd.mkdir(parents=True, exist_ok=True)
    spec = RunSpec(env, algo, seed, rd)
    attempt_no = 1
    previous = _read_attempt(rd)
    log_path = rd / TRAIN_LOG
    if previous.get("sweep_id") == sweep_id and "ended" not in previous:
        attempt_no = int(previous.get("attempt", 1)) + 1
        with open(log_path, "ab") as log:
            log.write(f"\n===== res-sweep {_now()}: attempt {attempt_no - 1} (host {previous.get('host')}, pid "
                      f"{previous.get('pid')}) was lost: its node or Ray worker died\n".encode())
        _stop_orphan(previous, rd, log_path)
    state = run_state(rd, t_max)
    meta = {"sweep_id": sweep_id, "attempt": attempt_no}
    if state == "finished":  # the lost attempt had finished (died before returning)
        _write_json(rd / ATTEMPT, {**meta, "host": socket.gethostname(), "started": time.time(), "ended": time.time(),
                                   "returncode": 0, "status": "done"})
        return {"status": "done", "returncode": 0, "error": None, "host": socket.gethostname(), "run_dir": str(rd),
                "attempt": attempt_no, "resumed_from": (last_metrics(rd) or {}).get("t_env")}
    resumed_from = None
    if state == "new":
        try:  # killed before its first checkpoint: nothing to resume; keep the log, start afresh
            rundir.reset_unstarted(rd)
        except RunDirError as e:  # being written by another process (another sweep?)
            return {"status": "failed", "returncode": None, "error": str(e), "host": socket.gethostname(),
                    "run_dir": str(rd), "attempt": attempt_no, "resumed_from": None}
    else:
        resumed_from = (last_metrics(rd) or {}).get("t_env")
    result = execute_run(train_args(spec, t_max, extra, state), str(rd), t_max, train_cmd, niceness, meta)
    return {**result, "attempt": attempt_no, "resumed_from": resumed_from}


# ----------------------------------------------------------------------------- the sweep
@dataclass
class RunRecord:
    spec: RunSpec
    state: str  # at submission: finished / resume / new
    status: str = "queued"  # queued, running, done, skipped, failed, interrupted
    error: Optional[str] = None
    started: Optional[float] = None
    ended: Optional[float] = None
    extra: dict = field(default_factory=dict)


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
    p.add_argument("--dry-run", action="store_true", help="print what each run would do, start nothing")
    p.add_argument("--train-cmd", default=None,
                   help="command that runs res-train (default: '<python> -m res_core.app.cli' of the Ray worker)")
    return p


def _check_passthrough(extra: list[str]) -> Optional[str]:
    for a in extra:
        flag = a.split("=", 1)[0]
        if flag in RESERVED:
            return f"{flag} is set by res-sweep per run; use --envs/--algos/--seeds/--t-max/--out"
    return None


def _validate_names(envs: list[str], algos: list[str]) -> Optional[str]:
    from res_core.app.config import PRESETS

    errs = [f"unknown algo(s) {', '.join(a for a in algos if a not in PRESETS)}; valid: {', '.join(PRESETS)}"] \
        if any(a not in PRESETS for a in algos) else []
    return "; ".join(errs) or None


def _update_manifest(out: Path, args, extra: list[str], specs: list[RunSpec], argv: list[str],
                     t_changes: Optional[dict[str, list[int]]] = None) -> None:
    old: dict[str, Any] = {}
    if (out / MANIFEST).exists():
        old = rundir.read_sweep_spec(out)  # malformed: RunDirError (never silently replaced)
    runs = {r["dir"]: r for r in old.get("runs", []) if isinstance(r, dict) and "dir" in r}
    for s in specs:
        runs[s.name] = {"env": s.env, "algo": s.algo, "seed": s.seed, "dir": s.name, "t_max": args.t_max}
    invocations = old.get("invocations", [])
    invocations.append({"time": _now(), "argv": argv, "t_max": args.t_max,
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


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _summary(records: list[RunRecord], t_max: int, out: Path, t0: float, final: bool = False) -> str:
    counts: dict[str, int] = {}
    for r in records:
        counts[r.status] = counts.get(r.status, 0) + 1
    order = ("done", "skipped", "running", "queued", "failed", "interrupted")
    head = ", ".join(f"{counts[k]} {k}" for k in order if counts.get(k))
    elapsed = time.time() - t0
    lines = [f"res-sweep [{_now()}, {elapsed / 60:.1f} min{' , final' if final else ''}] {len(records)} runs: {head}"]
    w = max(len(r.spec.name) for r in records)
    lines.append(f"  {'run':<{w}}  {'status':<11} {'t_env':>9} {'return':>8} {'test':>8} {'q_est':>8} {'true':>8} {'steps/s':>8}")
    status_rows = []
    for r in records:
        row = last_metrics(r.spec.dir) or {}
        t_env = row.get("t_env")
        lines.append(
            f"  {r.spec.name:<{w}}  {r.status:<11} {_fmt(t_env):>9} {_fmt(row.get('return_mean')):>8} "
            f"{_fmt(row.get('test_return_mean')):>8} {_fmt(row.get('q_estimate')):>8} {_fmt(row.get('true_return')):>8} "
            f"{_fmt(row.get('steps_per_s'), 0):>8}")
        status_rows.append({"run": r.spec.name, "env": r.spec.env, "algo": r.spec.algo, "seed": r.spec.seed,
                            "status": r.status, "t_env": t_env, "t_max": t_max,
                            "return_mean": row.get("return_mean"), "test_return_mean": row.get("test_return_mean"),
                            "q_estimate": row.get("q_estimate"), "true_return": row.get("true_return"),
                            "attempt": r.extra.get("attempt"), "resumed_from": r.extra.get("resumed_from"),
                            "error": r.error})
    try:
        _write_json(out / STATUS, {"time": _now(), "t_max": t_max, "counts": counts, "runs": status_rows})
    except RunDirError:
        pass
    return "\n".join(lines)


def _import_ray():
    try:
        import ray  # noqa: F401
    except ImportError:
        return None
    return ray


def res_sweep_main(argv: Optional[Sequence[str]] = None) -> int:
    parser = _parser()
    argv_list = list(argv) if argv is not None else sys.argv[1:]
    args, extra = parser.parse_known_args(argv_list)
    if extra and extra[0] == "--":
        extra = extra[1:]
    err = _check_passthrough(extra)
    if err:
        parser.error(err)
    if args.t_max <= 0:
        parser.error(f"--t-max must be > 0, got {args.t_max}")
    if args.cpus_per_run <= 0:
        parser.error(f"--cpus-per-run must be > 0, got {args.cpus_per_run}")
    if args.max_retries < 0:
        parser.error(f"--max-retries must be >= 0, got {args.max_retries}")
    err = _validate_names(args.envs, args.algos)
    if err:
        print(f"res-sweep: {err}", file=sys.stderr)
        return 2

    out = Path(args.out).resolve()
    specs = [RunSpec(e, a, s, out / run_name(e, a, s)) for e in args.envs for a in args.algos for s in args.seeds]
    records = [RunRecord(spec=s, state=run_state(s.dir, args.t_max)) for s in specs]
    train_cmd = shlex.split(args.train_cmd) if args.train_cmd else None
    niceness = args.nice
    if niceness is None and hasattr(os, "getpriority"):
        niceness = os.getpriority(os.PRIO_PROCESS, 0)

    problems, t_changes = check_existing_runs(specs, args.t_max, extra)
    if problems:
        print(f"res-sweep: refusing to mix settings across invocations in {out}: "
              + " | ".join(problems) + " (re-run with the options these runs were started with, or use a new --out)",
              file=sys.stderr)
        return 2
    if t_changes:
        olds = sorted({str(v[0]) for v in t_changes.values()})
        print(f"res-sweep: t_max of {len(t_changes)} existing run(s) changes from {', '.join(olds)} to {args.t_max} "
              f"(recorded in {out / MANIFEST})", file=sys.stderr)

    if args.dry_run:
        for r in records:
            what = "skip (finished)" if r.state == "finished" else \
                "res-train " + shlex.join(train_args(r.spec, args.t_max, extra, r.state))
            print(f"{r.spec.name}: {what}")
        return 0

    try:
        out.mkdir(parents=True, exist_ok=True)
        if (out / MANIFEST).exists():
            rundir.read_sweep_spec(out)
    except (OSError, RunDirError) as e:
        print(f"res-sweep: {e}", file=sys.stderr)
        return 2
    if all(r.state == "finished" for r in records):
        _update_manifest(out, args, extra, specs, argv_list, t_changes)
        for r in records:
            r.status = "skipped"
        print(_summary(records, args.t_max, out, time.time(), final=True))
        print(f"res-sweep: all {len(records)} runs already finished (nothing to do); report: res-report {args.out}")
        return 0

    ray = _import_ray()
    if ray is None:
        print(INSTALL_HINT, file=sys.stderr)
        return 3

    _update_manifest(out, args, extra, specs, argv_list, t_changes)

    started_ray = False
    if not ray.is_initialized():
        if args.address:
            ray.init(address=args.address, log_to_driver=False)
        else:
            ray.init(num_cpus=args.num_cpus or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False)
        started_ray = True
    res = ray.cluster_resources()
    print(f"res-sweep: {len(specs)} runs ({len(args.envs)} envs x {len(args.algos)} algos x {len(args.seeds)} seeds), "
          f"t_max {args.t_max}, {args.cpus_per_run:g} CPU per run, Ray with {res.get('CPU', 0):g} CPUs"
          f"{' at ' + args.address if args.address else ' (local)'}; out {out}", flush=True)

    # max_retries: Ray re-runs a task whose worker or node died (system failures only; retry_exceptions
    # stays off, and sweep_task reports a failed res-train as a result, not an exception).
    remote_run = ray.remote(num_cpus=args.cpus_per_run, max_retries=args.max_retries)(sweep_task)
    t0 = time.time()
    sweep_id = f"{socket.gethostname()}:{os.getpid()}:{t0:.6f}"
    futures: dict[Any, RunRecord] = {}
    # Submit seed-major (every method's seed 0 first), so a sweep stopped early has comparable runs.
    for r in sorted(records, key=lambda r: (r.spec.seed, args.envs.index(r.spec.env), args.algos.index(r.spec.algo))):
        if r.state == "finished":
            r.status = "skipped"
            continue
        futures[remote_run.remote(r.spec.env, r.spec.algo, r.spec.seed, str(r.spec.dir), args.t_max, extra,
                                  train_cmd, niceness, sweep_id)] = r

    stop = {"requested": False}
    old_handlers = {}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum, frame):  # noqa: ARG001
            stop["requested"] = True
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, on_signal)

    def refresh_running() -> None:
        for r in futures.values():
            if r.status != "queued":
                continue
            att = _read_attempt(r.spec.dir)
            if att.get("started", 0) >= t0 - 1 and "ended" not in att:
                r.status, r.started = "running", att["started"]

    pending = list(futures)
    last_print = 0.0
    try:
        while pending and not stop["requested"]:
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for f in ready:
                r = futures[f]
                try:
                    result = ray.get(f)
                    r.status, r.error = result["status"], result["error"]
                    r.extra.update(attempt=result.get("attempt", 1), resumed_from=result.get("resumed_from"))
                except Exception as e:  # noqa: BLE001 - the task itself failed (worker died, ...)
                    r.status = "failed"
                    r.error = (f"Ray task failed ({args.max_retries} retries exhausted if its node or worker died; "
                               f"re-run the same command to resume it from its checkpoint): {type(e).__name__}: {e}")
                r.ended = time.time()
                retried = ""
                if r.extra.get("attempt", 1) > 1:
                    t_last = r.extra.get("resumed_from")
                    retried = (f" at attempt {r.extra['attempt']}: {r.extra['attempt'] - 1} attempt(s) lost with their "
                               "node or worker, resumed from its checkpoint "
                               + (f"(last metrics line found: t_env {t_last})" if t_last is not None else "(no metrics line yet)"))
                if r.status != "done":
                    print(f"res-sweep: {r.spec.name} {r.status}{retried}: {r.error}", file=sys.stderr, flush=True)
                else:
                    print(f"res-sweep: {r.spec.name} done{retried}", flush=True)
            refresh_running()
            if time.time() - last_print >= args.refresh:
                print(_summary(records, args.t_max, out, t0), flush=True)
                last_print = time.time()
        if stop["requested"] and pending:
            print("res-sweep: stopping: each running res-train gets SIGTERM and checkpoints; "
                  "re-run the same command to resume", file=sys.stderr, flush=True)
            host = socket.gethostname()
            for f in pending:
                r = futures[f]
                att = _read_attempt(r.spec.dir)
                if att.get("sweep_id") != sweep_id or "ended" in att:
                    # Not started: cancel it now, or Ray starts it on the CPU a stopped run frees. (One
                    # starting right now gets KeyboardInterrupt, which execute_run passes on as SIGTERM.)
                    ray.cancel(f)
                elif att.get("host") == host:  # this machine's runs: SIGTERM straight to res-train
                    try:  # (it checkpoints and exits)
                        os.kill(int(att["pid"]), signal.SIGTERM)
                    except (OSError, ValueError, KeyError, TypeError):
                        pass
            try:
                ready, rest = ray.wait(pending, num_returns=len(pending), timeout=180)
            except Exception:  # noqa: BLE001
                ready, rest = [], pending
            for f in rest:
                ray.cancel(f)  # elsewhere on a cluster: KeyboardInterrupt in the task -> SIGTERM to res-train
            for f in pending:
                r = futures[f]
                try:
                    ray.get(f, timeout=60)
                except Exception:  # noqa: BLE001 - cancelled
                    pass
                if is_finished(r.spec.dir, args.t_max):
                    r.status, r.error = "done", None
                else:
                    r.status, r.error = "interrupted", "sweep stopped; re-run to resume"
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        print(_summary(records, args.t_max, out, t0, final=True), flush=True)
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


if __name__ == "__main__":
    sys.exit(res_sweep_main())
