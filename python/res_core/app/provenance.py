"""Where a run's code came from: the package version, the git commit of a checkout, dependency versions.

``code_provenance()`` is what ``config.json``'s ``"_meta"`` records for every start and resume of a
run (``"code"``: this invocation; ``"code_history"``: one entry per start or resume, so a run resumed
on newer code says so). ``res-report`` prints the commits a report's runs came from.

The commit is read only when the imported package lives in a git checkout of res_core itself
(``<top>/python/res_core``), so a wheel installed into some other project's repository never reports
that project's commit.
"""
from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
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


def describe_commits(metas: list[dict[str, Any]]) -> list[str]:
    """The distinct code origins in runs' ``"_meta"`` records (every start and resume), in order of
    first appearance: ``"<sha12>"``, ``"<sha12> (dirty)"``, or ``"unrecorded"`` for runs written
    before provenance was recorded or run from a wheel."""
    seen: dict[str, None] = {}
    for meta in metas:
        history = meta.get("code_history") if isinstance(meta, dict) else None
        if not isinstance(history, list) or not history:
            seen.setdefault("unrecorded", None)
            continue
        for entry in history:
            sha = entry.get("commit") if isinstance(entry, dict) else None
            if not isinstance(sha, str):
                seen.setdefault("unrecorded", None)
                continue
            seen.setdefault(sha[:12] + (" (dirty)" if entry.get("dirty") else ""), None)
    return list(seen)
