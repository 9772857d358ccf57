"""Running a sweep's Ray tasks: submission, the progress table and sweep_status.json, Ctrl-C."""
from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from res_core.app import rundir
from res_core.app.metrics import BATTLE_WON_KEY
from res_core.app.rundir import RunDirError, is_finished, last_metrics
from res_core.app.sweep.execute import read_attempt, sweep_task
from res_core.app.sweep.plan import RunSpec, now

STATUS = "sweep_status.json"


@dataclass
class RunRecord:
    spec: RunSpec
    state: str  # at submission: finished / resume / new
    status: str = "queued"  # queued, running, done, skipped, failed, interrupted
    error: Optional[str] = None
    started: Optional[float] = None
    ended: Optional[float] = None
    extra: dict = field(default_factory=dict)


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def summary(records: list[RunRecord], t_max: int, out: Path, t0: float, final: bool = False) -> str:
    """The progress table (returned) and OUT/sweep_status.json (written)."""
    counts: dict[str, int] = {}
    for r in records:
        counts[r.status] = counts.get(r.status, 0) + 1
    order = ("done", "skipped", "running", "queued", "failed", "interrupted")
    head = ", ".join(f"{counts[k]} {k}" for k in order if counts.get(k))
    lines = [f"res-sweep [{now()}, {(time.time() - t0) / 60:.1f} min{' , final' if final else ''}] {len(records)} runs: {head}"]
    w = max(len(r.spec.name) for r in records)
    rows = [last_metrics(r.spec.dir) or {} for r in records]
    battles = any(row.get(BATTLE_WON_KEY) is not None for row in rows)  # a win-rate column for smax runs
    lines.append(f"  {'run':<{w}}  {'status':<11} {'t_env':>9} {'return':>8} {'test':>8}"
                 + (f" {'won':>6}" if battles else "") + f" {'q_est':>8} {'true':>8} {'steps/s':>8}")
    status_rows = []
    for r, row in zip(records, rows):
        lines.append(
            f"  {r.spec.name:<{w}}  {r.status:<11} {_fmt(row.get('t_env')):>9} {_fmt(row.get('return_mean')):>8} "
            f"{_fmt(row.get('test_return_mean')):>8}" + (f" {_fmt(row.get(BATTLE_WON_KEY)):>6}" if battles else "")
            + f" {_fmt(row.get('q_estimate')):>8} {_fmt(row.get('true_return')):>8} {_fmt(row.get('steps_per_s'), 0):>8}")
        status_rows.append({"run": r.spec.name, "env": r.spec.env, "algo": r.spec.algo, "seed": r.spec.seed,
                            "status": r.status, "t_env": row.get("t_env"), "t_max": t_max,
                            "return_mean": row.get("return_mean"), "test_return_mean": row.get("test_return_mean"),
                            BATTLE_WON_KEY: row.get(BATTLE_WON_KEY),
                            "q_estimate": row.get("q_estimate"), "true_return": row.get("true_return"),
                            "attempt": r.extra.get("attempt"), "resumed_from": r.extra.get("resumed_from"),
                            "error": r.error})
    try:
        rundir.write_json_atomic(out / STATUS, {"time": now(), "t_max": t_max, "counts": counts, "runs": status_rows})
    except RunDirError:
        pass
    return "\n".join(lines)


@dataclass
class Supervisor:
    """One invocation's Ray tasks (``run`` blocks until they end or Ctrl-C stops them)."""

    ray: Any
    records: list[RunRecord]
    args: Any  # the parsed res-sweep arguments
    extra: list[str]
    out: Path
    train_cmd: Optional[list[str]]
    niceness: Optional[int]
    t0: float = field(default_factory=time.time)
    futures: dict = field(default_factory=dict)
    stop_requested: bool = False

    @property
    def sweep_id(self) -> str:
        return f"{socket.gethostname()}:{os.getpid()}:{self.t0:.6f}"

    def submit(self) -> None:
        """Every unfinished run as a Ray task, seed-major (every method's seed 0 first, so a sweep
        stopped early has comparable runs). max_retries: Ray re-runs a task whose worker or node died
        (system failures only: sweep_task reports a failed res-train as a result)."""
        a = self.args
        remote = self.ray.remote(num_cpus=a.cpus_per_run, max_retries=a.max_retries)(sweep_task)
        for r in sorted(self.records, key=lambda r: (r.spec.seed, a.envs.index(r.spec.env), a.algos.index(r.spec.algo))):
            if r.state == "finished":
                r.status = "skipped"
                continue
            self.futures[remote.remote(r.spec.env, r.spec.algo, r.spec.seed, str(r.spec.dir), a.t_max, self.extra,
                                       self.train_cmd, self.niceness, self.sweep_id)] = r

    def _finished(self, f) -> None:
        r = self.futures[f]
        try:
            result = self.ray.get(f)
            r.status, r.error = result["status"], result["error"]
            r.extra.update(attempt=result.get("attempt", 1), resumed_from=result.get("resumed_from"))
        except Exception as e:  # noqa: BLE001 - the task itself failed (worker died, ...)
            r.status = "failed"
            r.error = (f"Ray task failed ({self.args.max_retries} retries exhausted if its node or worker died; "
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

    def _refresh_running(self) -> None:
        for r in self.futures.values():
            if r.status == "queued":
                att = read_attempt(r.spec.dir)
                if att.get("started", 0) >= self.t0 - 1 and "ended" not in att:
                    r.status, r.started = "running", att["started"]

    def run(self) -> None:
        """Wait for the tasks, printing the table every --refresh seconds; on a stop request, stop them."""
        old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda signum, frame: setattr(self, "stop_requested", True))
        pending, last_print = list(self.futures), 0.0
        try:
            while pending and not self.stop_requested:
                ready, pending = self.ray.wait(pending, num_returns=1, timeout=1.0)
                for f in ready:
                    self._finished(f)
                self._refresh_running()
                if time.time() - last_print >= self.args.refresh:
                    print(summary(self.records, self.args.t_max, self.out, self.t0), flush=True)
                    last_print = time.time()
            if self.stop_requested and pending:
                self._stop(pending)
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            print(summary(self.records, self.args.t_max, self.out, self.t0, final=True), flush=True)

    def _stop(self, pending: list) -> None:
        """Ctrl-C: queued tasks are cancelled before they start; this machine's running res-trains get
        SIGTERM (they checkpoint and exit); elsewhere ray.cancel delivers it through the task."""
        print("res-sweep: stopping: each running res-train gets SIGTERM and checkpoints; "
              "re-run the same command to resume", file=sys.stderr, flush=True)
        host = socket.gethostname()
        for f in pending:
            att = read_attempt(self.futures[f].spec.dir)
            if att.get("sweep_id") != self.sweep_id or "ended" in att:
                self.ray.cancel(f)  # not started: or Ray starts it on the CPU a stopped run frees
            elif att.get("host") == host:
                try:
                    os.kill(int(att["pid"]), signal.SIGTERM)
                except (OSError, ValueError, KeyError, TypeError):
                    pass
        try:
            _, rest = self.ray.wait(pending, num_returns=len(pending), timeout=180)
        except Exception:  # noqa: BLE001
            rest = pending
        for f in rest:
            self.ray.cancel(f)  # elsewhere on a cluster: KeyboardInterrupt in the task -> SIGTERM to res-train
        for f in pending:
            r = self.futures[f]
            try:
                self.ray.get(f, timeout=60)
            except Exception:  # noqa: BLE001 - cancelled
                pass
            done = is_finished(r.spec.dir, self.args.t_max)
            r.status, r.error = ("done", None) if done else ("interrupted", "sweep stopped; re-run to resume")
