"""Where a run's code came from: the package version, the git commit of a checkout, dependency versions.

``code_provenance()`` is what ``config.json``'s ``"_meta"`` records for every start and resume of a
run (``"code"``: this invocation; ``"code_history"``: one entry per start or resume, so a run resumed
on newer code says so). ``res-report`` prints the commits a report's runs came from, and each run's segments
(``run_segments``: from every start or resume to the next, with its commit).

The commit is read only when the imported package lives in a git checkout of res_core itself
(``<top>/python/res_core``), so a wheel installed into some other project's repository never reports
that project's commit.
"""
from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

#: Distributions whose installed versions a run records (those missing are left out).
RECORDED_DISTRIBUTIONS = ("torch", "numpy", "mpe2", "pettingzoo", "gymnasium", "scipy", "ray", "matplotlib",
                          "tqdm", "tensorboard")


def _git(top: Path, *args: str) -> Optional[str]:
    try:
        out = subprocess.run(["git", "-C", str(top), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_commit(package_dir: Optional[Path] = None) -> Optional[dict[str, Any]]:
    """{"commit": sha, "dirty": bool} of the res_core checkout the package was imported from, or None
    (not a checkout, git missing). ``dirty``: tracked files differ from the commit (untracked files
    do not count)."""
    if package_dir is None:
        package_dir = Path(__file__).resolve().parents[1]  # res_core/, above app/
    top_text = _git(package_dir, "rev-parse", "--show-toplevel")
    if not top_text:
        return None
    top = Path(top_text)
    if (top / "python" / "res_core").resolve() != package_dir.resolve():
        return None  # some other project's repository that happens to contain the install
    sha = _git(top, "rev-parse", "HEAD")
    status = _git(top, "status", "--porcelain", "--untracked-files=no")
    if not sha or status is None:
        return None
    return {"commit": sha, "dirty": bool(status)}


def dependency_versions() -> dict[str, str]:
    """Python's and the installed RECORDED_DISTRIBUTIONS' versions (an imported module's own
    ``__version__`` where it has one: torch's carries its build, e.g. ``+cu132``)."""
    versions = {"python": platform.python_version()}
    for name in RECORDED_DISTRIBUTIONS:
        module_version = getattr(sys.modules.get(name), "__version__", None)
        try:
            versions[name] = str(module_version) if module_version else metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


def code_provenance() -> dict[str, Any]:
    """{"res_core": version, "commit": sha or None, "dirty": bool or None} of the running code."""
    from res_core import __version__

    git = git_commit()
    return {"res_core": __version__, "commit": git["commit"] if git else None, "dirty": git["dirty"] if git else None}


UNRECORDED = "unrecorded"


def commit_text(entry: Any) -> str:
    """One start's or resume's code origin (an entry of ``"code_history"``): ``"<sha12>"``,
    ``"<sha12> (dirty)"``, or ``"unrecorded"`` (run from a wheel, or not an entry)."""
    sha = entry.get("commit") if isinstance(entry, dict) else None
    if not isinstance(sha, str):
        return UNRECORDED
    return sha[:12] + (" (dirty)" if entry.get("dirty") else "")


def _history(meta: Any) -> Optional[list]:
    """The ``"code_history"`` list of a ``"_meta"`` record; None when it has none (written before
    runs recorded their starts and resumes)."""
    history = meta.get("code_history") if isinstance(meta, dict) else None
    return history if isinstance(history, list) and history else None


def describe_commits(metas: list[dict[str, Any]]) -> list[str]:
    """The distinct code origins in runs' ``"_meta"`` records (every start and resume), in order of
    first appearance: ``"<sha12>"``, ``"<sha12> (dirty)"``, or ``"unrecorded"`` for runs written
    before provenance was recorded or run from a wheel."""
    seen: dict[str, None] = {}
    for meta in metas:
        history = _history(meta)
        for entry in history if history is not None else [None]:
            seen.setdefault(commit_text(entry), None)
    return list(seen)


@dataclass(frozen=True)
class Segment:
    """What one process of a run trained: from ``start`` (0: the run's start; else the t_env of the
    checkpoint it resumed from) to ``stop`` (the checkpoint the next resume continued from, or, for
    the last segment, the run's last logged t_env), on the code ``commit`` (:func:`commit_text`).
    A process that stopped past its last checkpoint logged rows beyond ``stop``; the resume dropped
    them and logged those steps again, so ``stop`` is where the kept data of the segment ends."""

    start: int
    stop: int
    commit: str


def run_segments(meta: Any, last_t_env: int) -> Optional[list[Segment]]:
    """The segments of a run from its ``"_meta"`` record: one per entry of ``"code_history"``
    (every start and resume, at the t_env it started from), each ending where the next starts, the
    last at ``last_t_env``; None for a run written before runs recorded them. An entry without a
    numeric ``t_env`` is taken to start where the previous one did."""
    history = _history(meta)
    if history is None:
        return None
    starts: list[int] = []
    for entry in history:
        t = entry.get("t_env") if isinstance(entry, dict) else None
        ok = isinstance(t, (int, float)) and not isinstance(t, bool)
        starts.append(int(t) if ok else (starts[-1] if starts else 0))
    stops = [*starts[1:], max(int(last_t_env), starts[-1])]
    return [Segment(a, b, commit_text(e)) for a, b, e in zip(starts, stops, history)]
