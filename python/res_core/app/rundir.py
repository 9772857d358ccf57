"""The run directory of ``res-train``: its file names, readers and writers, lock and resume rules.

A run directory holds::

    config.json       the resolved TrainConfig (+ "_meta": versions, platform), rewritten on resume
    metrics.jsonl     one JSON object per line, appended and flushed as training goes
    checkpoint.pt     everything needed to continue (torch.save, replaced atomically)
    done.json         written only when the run reached its t_max
    .lock             fcntl.flock'ed by the one process writing the directory
    plots/            returns.png, value_estimates.png
    train.log, sweep_attempt.json   written by res-sweep around each res-train it starts

This module is the one owner of those names and rules; train, sweep, plots, report and the CLIs
call it. It needs no torch at import time (res-sweep and res-report import it on machines that only
schedule or summarise); ``save_checkpoint`` / ``load_checkpoint`` import torch when called.

Errors that a user can act on (a locked, foreign or unreadable directory, a malformed file) raise
``RunDirError`` with a one-line message naming the file; the command-line tools print it and exit
with code 2. A problem that loses nothing but a line (a line torn by ``kill -9``) is reported with a
``RunDirWarning`` naming the file and the line.
"""
from __future__ import annotations

import errno
import json
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional

from res_core.app.metrics import NON_FINITE_KEY

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
CONFIG = "config.json"
DONE = "done.json"  # written only when a run reaches t_max: how res-sweep tells finished from interrupted
LOCK = ".lock"
PLOTS = "plots"
TRAIN_LOG = "train.log"  # res-sweep: the output of each res-train it started
ATTEMPT = "sweep_attempt.json"  # res-sweep: the task running this directory
SWEEP_SPEC = "sweep.json"  # in a sweep directory (the parent of its run directories)
#: The layout ``res_core.app.state`` writes. 2: the team-env loop (mpe2 episodes changed; paper ones did
#: not). 3: the buffer keeps only each episode's filled steps (ReplayBuffer.state_dict), the same episodes.
CHECKPOINT_FORMAT = 3
#: The layouts it reads (state.restore refuses format 1 for all but paper-suite runs).
READABLE_CHECKPOINT_FORMATS = (1, 2, 3)

# Names a run directory of ours may contain (temporary files end in ".tmp" or ".tmp<pid>").
TENSORBOARD = "tensorboard"  # the event files of --use-tensorboard (res_core.app.tensorboard)
_OURS = (CHECKPOINT, METRICS, CONFIG, DONE, LOCK, PLOTS, TRAIN_LOG, ATTEMPT, TENSORBOARD)
# A directory with one of these is a run of ours (plots/ alone is not enough).
_MARKERS = (CHECKPOINT, METRICS, CONFIG, DONE, LOCK, TRAIN_LOG, ATTEMPT)

# Settings that --resume may change: they do not change what the run computes (t_max: an extended
# run equals a fresh run to the new budget, because no setting is derived from t_max).
RESUME_OVERRIDABLE = ("t_max", "progress", "save_interval", "use_tensorboard", "strict_env")
# Settings that may differ between a run's config.json and its checkpoint without making them two
# different runs: the resume overrides, and the directory itself (it may have been moved).
NOT_COMPARED = (*RESUME_OVERRIDABLE, "out")
class RunDirError(Exception):
    """A run directory or one of its files cannot be used; the message is one line naming the file."""


class RunDirWarning(UserWarning):
    """Something was repaired or skipped while reading a run directory (e.g. a torn metrics line)."""


def _warn(message: str) -> None:
    warnings.warn(RunDirWarning(message), stacklevel=3)


def _os_reason(e: OSError) -> str:
    return e.strerror or type(e).__name__


# ----------------------------------------------------------------------------- JSON files
def read_json_object(path: Path, what: str) -> dict[str, Any]:
    """The JSON object in ``path``; RunDirError (naming ``what`` and the path) if it is missing,
    unreadable, not UTF-8, not JSON or not an object."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise RunDirError(f"{what} {path} not found") from None
    except IsADirectoryError:
        raise RunDirError(f"{what} {path} is a directory, not a JSON file") from None
    except OSError as e:
        raise RunDirError(f"cannot read {what} {path}: {_os_reason(e)}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise RunDirError(f"{what} {path} is not UTF-8 text (byte {e.start})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise RunDirError(f"{what} {path} is not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    if not isinstance(obj, dict):
        raise RunDirError(f"{what} {path} must hold a JSON object, got {type(obj).__name__}")
    return obj


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` through a temporary file in the same directory
    (os.replace: readers see the old or the new file, never a part). RunDirError on failure (the
    temporary file is removed)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise RunDirError(f"cannot write {path}: {_os_reason(e)}") from None


def read_config(run_dir: Path) -> dict[str, Any]:
    """RUN_DIR/config.json as a dict of settings (without its "_meta"); RunDirError if malformed."""
    cfg = read_json_object(Path(run_dir) / CONFIG, "run config")
    cfg.pop("_meta", None)
    return cfg


def read_config_meta(run_dir: Path) -> dict[str, Any]:
    """RUN_DIR/config.json's "_meta" object ({} where it has none); RunDirError if the file is malformed."""
    meta = read_json_object(Path(run_dir) / CONFIG, "run config").get("_meta", {})
    return meta if isinstance(meta, dict) else {}


def write_config(run_dir: Path, settings: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
    """RUN_DIR/config.json = the settings and a "_meta" object (versions, platform), atomically."""
    write_json_atomic(Path(run_dir) / CONFIG, {**settings, "_meta": dict(meta)})


def read_sweep_spec(sweep_dir: Path) -> dict[str, Any]:
    """SWEEP_DIR/sweep.json (written by res-sweep): the grid, with "runs" a list of objects that
    each name their "dir", "env", "algo" and "seed". RunDirError if it is malformed."""
    path = Path(sweep_dir) / SWEEP_SPEC
    spec = read_json_object(path, "sweep spec")
    runs = spec.get("runs", [])
    if not isinstance(runs, list):
        raise RunDirError(f"sweep spec {path}: 'runs' must be a list, got {type(runs).__name__}")
    for i, r in enumerate(runs):
        if not isinstance(r, dict) or not all(k in r for k in ("dir", "env", "algo", "seed")):
            raise RunDirError(f"sweep spec {path}: runs[{i}] must be an object with dir, env, algo and seed, got {r!r:.80}")
        if not isinstance(r["dir"], str) or Path(r["dir"]).is_absolute() or ".." in Path(r["dir"]).parts:
            raise RunDirError(f"sweep spec {path}: runs[{i}].dir must be a directory name inside the sweep, got {r['dir']!r}")
    return spec


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any], ignore: Iterable[str] = NOT_COMPARED) -> list[str]:
    """The settings that differ between two configs (as dicts), as ``name: A != B`` strings, in the
    order of ``a``'s keys then ``b``'s; settings named in ``ignore`` and "_meta" are not compared.
    Rule: a key missing on one side differs from any value on the other."""
    skip = set(ignore) | {"_meta"}
    missing = object()
    out = []
    for k in dict.fromkeys([*a, *b]):
        if k in skip:
            continue
        va, vb = a.get(k, missing), b.get(k, missing)
        if va != vb:
            out.append(f"{k}: {'(missing)' if va is missing else repr(va)} != {'(missing)' if vb is missing else repr(vb)}")
    return out


# ----------------------------------------------------------------------------- metrics.jsonl
@dataclass
class MetricsText:
    """metrics.jsonl split into lines: ``rows`` the parsed objects of the well-formed lines,
    ``line_numbers`` their 1-based line numbers, ``bad`` (line number, reason) of the others and
    ``torn_tail`` whether the file ends inside a line (no final newline)."""
    rows: list[dict[str, Any]]
    line_numbers: list[int]
    bad: list[tuple[int, str]]
    torn_tail: bool


def _parse_line(raw: bytes) -> tuple[Optional[dict[str, Any]], str]:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        return None, f"not UTF-8 (byte {e.start})"
    try:
        row = json.loads(text)
    except json.JSONDecodeError as e:
        return None, f"not valid JSON ({e.msg}): {text[:40]!r}"
    if not isinstance(row, dict):
        return None, f"not a JSON object: {text[:40]!r}"
    t = row.get("t_env")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        return None, f"no numeric t_env: {text[:40]!r}"
    return row, ""


def parse_metrics(raw: bytes) -> MetricsText:
    """Split the bytes of a metrics.jsonl into rows and bad lines (see MetricsText).

    A row is a line holding a JSON object with a numeric ``t_env``; empty lines are ignored.
    """
    pieces = raw.split(b"\n")
    torn_tail = pieces[-1] != b""
    if not torn_tail:
        pieces = pieces[:-1]
    rows, numbers, bad = [], [], []
    for i, piece in enumerate(pieces, start=1):
        if not piece.strip():
            continue
        row, why = _parse_line(piece)
        if row is None:
            bad.append((i, why))
        else:
            rows.append(row)
            numbers.append(i)
    return MetricsText(rows, numbers, bad, torn_tail)


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except IsADirectoryError:
        raise RunDirError(f"{what} {path} is a directory, not a file") from None
    except OSError as e:
        raise RunDirError(f"cannot read {what} {path}: {_os_reason(e)}") from None


def read_metrics(run_dir: Path, *, missing_ok: bool = True, quiet: bool = False) -> list[dict[str, Any]]:
    """The rows of RUN_DIR/metrics.jsonl, in file order: one dict per well-formed line.

    Lines that are not a JSON object with a numeric ``t_env`` (a line torn by ``kill -9``, foreign
    text) are skipped and reported with one RunDirWarning naming the file and the line numbers
    (``quiet`` True: not reported; res-sweep polls files that are being written). A missing file is
    an empty run when ``missing_ok``; otherwise, and for an unreadable file or one without a single
    row, RunDirError.
    """
    path = Path(run_dir) / METRICS
    if not path.exists() and not path.is_symlink():
        if missing_ok:
            return []
        raise RunDirError(f"{path} not found (is {run_dir} a res-train run directory?)")
    parsed = parse_metrics(_read_bytes(path, "metrics file"))
    if parsed.bad:
        if not parsed.rows:
            line, why = parsed.bad[0]
            raise RunDirError(f"{path} holds no metrics row (line {line}: {why})")
        if not quiet:
            first_line, first_why = parsed.bad[0]
            more = f" and {len(parsed.bad) - 1} more (lines {', '.join(str(n) for n, _ in parsed.bad[1:6])}{', ...' if len(parsed.bad) > 6 else ''})" if len(parsed.bad) > 1 else ""
            _warn(f"{path}: skipped line {first_line} ({first_why}){more}")
    return parsed.rows


def last_metrics(run_dir: Path) -> Optional[dict[str, Any]]:
    """The last row of RUN_DIR/metrics.jsonl, None if there is none or the file is unreadable
    (for status displays: never raises, never warns)."""
    try:
        rows = read_metrics(run_dir, quiet=True)
    except RunDirError:
        return None
    return rows[-1] if rows else None


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class MetricsWriter:
    """metrics.jsonl: one JSON object per line, appended and flushed; non-finite floats are written as
    null and named in the row's ``non_finite`` list (``metrics.NON_FINITE_KEY``).

    Opening for a fresh run (``keep_rows`` None) refuses an existing non-empty file. Opening for a
    resume keeps the first ``keep_rows`` lines, the ones the checkpoint counted, and drops the rest
    (logged after the checkpoint: they will be logged again). If one of the kept lines is not a
    well-formed row (torn by a crash, or cut by a disk that lost its tail), it is dropped and
    reported with a RunDirWarning naming the file and line; the file is rewritten so that it ends
    with a newline, so the next row never lands on the end of a torn one. ``n_rows`` counts the rows
    in the file (the number a checkpoint stores).
    """

    def __init__(self, path: Path, keep_rows: Optional[int]):
        self.path = Path(path)
        raw = _read_bytes(self.path, "metrics file") if self.path.exists() else b""
        if keep_rows is None:
            if raw.strip():
                raise RunDirError(f"{self.path} already exists (a run without a checkpoint?): delete it or choose a new --out")
            kept = []
        else:
            pieces = raw.split(b"\n")
            torn_tail = pieces[-1] != b""
            lines = pieces if torn_tail else pieces[:-1]
            kept = []
            for i, piece in enumerate(lines[:keep_rows], start=1):
                row, why = _parse_line(piece)
                if row is None:
                    torn = " (the file ends inside it)" if torn_tail and i == len(lines) else ""
                    _warn(f"{self.path}: line {i} is not a metrics row{torn}: {why}; dropped it (that row is lost)")
                else:
                    kept.append(piece)
            if len(lines) < keep_rows:
                _warn(f"{self.path}: has {len(lines)} lines but the checkpoint counted {keep_rows}; "
                      f"kept the {len(kept)} well-formed ones")
            new = b"".join(p + b"\n" for p in kept)
            if new != raw:
                tmp = self.path.with_name(self.path.name + ".tmp")
                try:
                    tmp.write_bytes(new)
                    os.replace(tmp, self.path)
                except OSError as e:
                    tmp.unlink(missing_ok=True)
                    raise RunDirError(f"cannot rewrite {self.path}: {_os_reason(e)}") from None
        self.n_rows = len(kept)
        try:
            self.f = open(self.path, "a")
        except OSError as e:
            raise RunDirError(f"cannot write {self.path}: {_os_reason(e)}") from None

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row (a line of JSON) and flush it. RunDirError if the disk refuses it; a
        partly written line is cut off again so that the file still ends with a newline."""
        bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
        out = {k: _finite_or_none(v) for k, v in row.items()}
        if bad:
            out[NON_FINITE_KEY] = bad
        line = json.dumps(out) + "\n"
        start = self.f.tell()
        try:
            self.f.write(line)
            self.f.flush()
        except OSError as e:
            try:
                self.f.truncate(start)
            except OSError:
                pass
            raise RunDirError(f"cannot append to {self.path}: {_os_reason(e)}") from None
        self.n_rows += 1

    def close(self) -> None:
        try:
            self.f.close()
        except OSError:
            pass


# ----------------------------------------------------------------------------- checkpoint
def save_checkpoint(obj: Any, path: Path) -> None:
    """torch.save ``obj`` to ``path`` atomically: a temporary ``path.tmp`` in the same directory,
    flushed and fsync'ed, then os.replace over ``path`` (a reader, or a crash at any moment, sees
    the old checkpoint or the new one). On a write error (full disk, read-only, ...) the temporary
    file is removed, the previous checkpoint is left as it was, and RunDirError says so."""
    import torch

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # torch's zip writer reports a failed write as RuntimeError
        tmp.unlink(missing_ok=True)
        reason = _os_reason(e) if isinstance(e, OSError) else str(e).splitlines()[0]
        kept = f"the last good checkpoint is kept ({describe_checkpoint(path)})" if path.exists() else "no checkpoint was written yet"
        raise RunDirError(f"cannot write {path}: {reason}; removed the partial {tmp.name}, {kept}") from None


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a res-train checkpoint (torch.load, weights_only) and check its layout: a dict with
    format CHECKPOINT_FORMAT, its "config" (a dict of settings), "counters" (with t_env) and the
    learner, buffer, rng and metrics_lines entries. RunDirError naming the file otherwise (empty,
    truncated, random bytes, another program's file)."""
    import torch

    path = Path(path)
    if not path.exists():
        raise RunDirError(f"cannot resume: {path} not found")
    try:
        f = open(path, "rb")
    except IsADirectoryError:
        raise RunDirError(f"{path} is a directory, not a checkpoint") from None
    except OSError as e:
        raise RunDirError(f"cannot read {path}: {_os_reason(e)}") from None
    with f:
        if os.fstat(f.fileno()).st_size == 0:
            raise RunDirError(f"{path} is empty (not a res-train checkpoint)")
        try:
            ck = torch.load(f, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch.load raises many types (and OSError) for a corrupt file
            first = (str(e).splitlines() or [type(e).__name__])[0][:120]
            raise RunDirError(f"{path} is not a readable res-train checkpoint ({type(e).__name__}: {first})") from None
    required = ("format", "config", "learner", "buffer", "rng", "counters", "acc", "last_test", "metrics_lines")
    if not isinstance(ck, dict) or any(k not in ck for k in required):
        have = sorted(ck)[:8] if isinstance(ck, dict) else type(ck).__name__
        raise RunDirError(f"{path} is not a res-train checkpoint (expected the entries {', '.join(required)}; found {have})")
    if ck["format"] not in READABLE_CHECKPOINT_FORMATS:
        raise RunDirError(f"{path} has checkpoint format {ck['format']!r}; this res_core reads formats "
                          f"{', '.join(map(str, READABLE_CHECKPOINT_FORMATS))}")
    if not isinstance(ck["config"], dict) or not isinstance(ck["counters"], dict) or "t_env" not in ck["counters"]:
        raise RunDirError(f"{path} is not a res-train checkpoint (its config or counters are malformed)")
    return ck


def describe_checkpoint(path: Path) -> str:
    """``"t_env=N"`` of a checkpoint, or why it cannot be read (never raises)."""
    try:
        return f"t_env={load_checkpoint(path)['counters']['t_env']}"
    except RunDirError as e:
        return f"unreadable: {e}"


def check_checkpoint_matches(ck: Mapping[str, Any], settings: Mapping[str, Any], path: Path) -> None:
    """Refuse to resume from a checkpoint written by a different run than the config: RunDirError
    naming every differing setting (the resume overrides and ``out`` are not compared)."""
    diffs = config_differences(ck["config"], settings)
    if diffs:
        raise RunDirError(f"{path} was written by a different run than {Path(path).parent / CONFIG} "
                          f"(checkpoint != config.json): " + "; ".join(diffs))


# ----------------------------------------------------------------------------- done marker, state
def write_done(run_dir: Path, record: Mapping[str, Any]) -> None:
    """RUN_DIR/done.json: the run reached its t_max (``record`` holds t_env, episode, reason...)."""
    write_json_atomic(Path(run_dir) / DONE, dict(record))


def clear_done(run_dir: Path) -> None:
    """Remove done.json: a resumed run is unfinished until it reaches its (new) t_max."""
    (Path(run_dir) / DONE).unlink(missing_ok=True)


def is_finished(run_dir: Path, t_max: int) -> bool:
    """A run is finished when it has a checkpoint and reached ``t_max``: done.json records
    t_env >= t_max, or (runs without a done marker) its last metrics row has t_env >= t_max.

    res-train saves the checkpoint before the final metrics row of a run (at t_max or on a signal),
    so "last t_env >= t_max" also tells a completed run from an interrupted one.
    """
    run_dir = Path(run_dir)
    if not (run_dir / CHECKPOINT).exists():
        return False
    try:
        t = read_json_object(run_dir / DONE, "done marker").get("t_env")
        if isinstance(t, (int, float)) and t >= t_max:
            return True
    except RunDirError:
        pass
    row = last_metrics(run_dir)
    return row is not None and row["t_env"] >= t_max


def run_state(run_dir: Path, t_max: int) -> str:
    """'finished', 'resume' (has a checkpoint) or 'new' (nothing usable yet)."""
    if is_finished(run_dir, t_max):
        return "finished"
    if (Path(run_dir) / CHECKPOINT).exists():
        return "resume"
    return "new"


def _is_ours(name: str) -> bool:
    base = name.split(".tmp", 1)[0] if ".tmp" in name else name
    return base in _OURS


def _looks_like_ours(path: Path) -> bool:
    """Whether an entry named like one of ours holds what we would write there (config.json: a
    TrainConfig object; metrics.jsonl: its first line a metrics row; done.json: an object with
    t_env). Other names (checkpoint, logs, the lock) are judged by name."""
    try:
        if path.name == CONFIG:
            cfg = read_json_object(path, "run config")
            return all(k in cfg for k in ("env", "algo", "seed", "t_max"))
        if path.name == DONE:
            return "t_env" in read_json_object(path, "done marker")
        if path.name == METRICS:
            with open(path, "rb") as f:
                first = f.readline()
            return not first.strip() or _parse_line(first.rstrip(b"\n"))[0] is not None
        if path.name == PLOTS:
            return path.is_dir()
    except (RunDirError, OSError):
        return False
    return True


def foreign_entries(run_dir: Path) -> list[str]:
    """The entries of an existing directory that a run directory of ours would not hold (by name, and
    by content for config.json, metrics.jsonl and done.json); all of them when it holds none of our
    marker files (plots/ alone is not a run). An empty list: empty, or a run directory of ours."""
    entries = sorted(Path(run_dir).iterdir(), key=lambda p: p.name)
    names = [p.name for p in entries]
    foreign = [p.name for p in entries if not _is_ours(p.name) or not _looks_like_ours(p)]
    if names and not any(n in _MARKERS for n in names):
        return names
    return foreign


# ----------------------------------------------------------------------------- the writer's lock
class RunLock:
    """An exclusive, non-blocking fcntl.flock on RUN_DIR/.lock, held while one process writes the
    directory; the OS releases it when that process exits or dies (even by kill -9). The lock file
    records the holder's pid and host (for the message another writer gets)."""

    def __init__(self, run_dir: Path):
        import fcntl

        self.path = Path(run_dir) / LOCK
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RunDirError(f"cannot write in {Path(run_dir)}: {_os_reason(e)} (creating {self.path.name})") from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = ""
            try:
                holder = os.pread(self.fd, 200, 0).decode("utf-8", "replace").strip()
            except OSError:
                pass
            os.close(self.fd)
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise RunDirError(f"{Path(run_dir)} is being written by another process"
                                  f"{' (' + holder + ')' if holder else ''}; wait for it to finish or choose another --out") from None
            raise RunDirError(f"cannot lock {self.path}: {_os_reason(e)}") from None
        import socket

        try:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        except OSError:
            pass  # the lock is held; the note is only for messages

    def release(self) -> None:
        """Give the lock up (closing the file releases the flock)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def claim(run_dir: Path, *, resume: bool) -> RunLock:
    """Check that ``run_dir`` may be written by a run, create it if needed and lock it.

    Fresh run (``resume`` False): the path must not be a file; an existing directory must be empty
    or a run directory of ours (res-sweep pre-creates one with its train.log) without a checkpoint
    or metrics; otherwise RunDirError and nothing is written. Resume: the directory must exist and
    hold a checkpoint. Another process holding the lock: RunDirError. Returns the held RunLock.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{'--resume' if resume else '--out'} {run_dir} is a file, not a directory")
    if resume:
        if not run_dir.is_dir():
            raise RunDirError(f"cannot resume: {run_dir} is not a directory")
    elif run_dir.is_dir():
        try:
            foreign = foreign_entries(run_dir)
        except OSError as e:
            raise RunDirError(f"cannot list {run_dir}: {_os_reason(e)}") from None
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise RunDirError(f"--out {run_dir} is a directory that is not a res-train run (it holds {shown}); "
                              "choose a new or empty directory")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"cannot create --out {run_dir}: {_os_reason(e)}") from None
    lock = RunLock(run_dir)
    try:  # checked again under the lock: another writer may have started in between
        ckpt = run_dir / CHECKPOINT
        if resume and not ckpt.exists():
            raise RunDirError(f"cannot resume: {ckpt} not found")
        if not resume and ckpt.exists():
            raise RunDirError(f"{ckpt} already exists; use --resume {run_dir} or a new --out")
    except BaseException:
        lock.release()
        raise
    return lock


def reset_unstarted(run_dir: Path) -> None:
    """Delete what a run killed before its first checkpoint left (metrics, config, temporary files),
    so that it starts afresh; keeps train.log. Under the lock: RunDirError if a process writes it."""
    run_dir = Path(run_dir)
    with RunLock(run_dir):
        for p in run_dir.iterdir():
            if p.name in (METRICS, CONFIG, DONE) or (".tmp" in p.name and _is_ours(p.name)):
                p.unlink(missing_ok=True)
