"""One run of a sweep, inside its Ray task: res-train as a subprocess, its log and attempt record,
and what a re-run after a lost node must do."""
from __future__ import annotations

import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Optional

from res_core.app import rundir
from res_core.app.rundir import ATTEMPT, TRAIN_LOG, RunDirError, is_finished, last_metrics, run_state
from res_core.app.sweep.plan import RunSpec, now, train_args

_write_json = rundir.write_json_atomic  # RunDirError on failure


def read_attempt(run_dir: Path) -> dict[str, Any]:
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
    attempt = {**(attempt_meta or {}), "host": socket.gethostname(), "started": time.time(), "started_iso": now(),
               "cmd": cmd}
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    log_path = rd / TRAIN_LOG
    with open(log_path, "ab") as log:
        log.write(f"\n===== res-sweep {now()} on {attempt['host']}: {shlex.join(cmd)}\n".encode())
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
        log.write(f"===== res-sweep {now()}: the lost attempt's res-train (pid {pid}) is still running: "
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
    previous = read_attempt(rd)
    log_path = rd / TRAIN_LOG
    if previous.get("sweep_id") == sweep_id and "ended" not in previous:
        attempt_no = int(previous.get("attempt", 1)) + 1
        with open(log_path, "ab") as log:
            log.write(f"\n===== res-sweep {now()}: attempt {attempt_no - 1} (host {previous.get('host')}, pid "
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


