"""Provenance: the commit of a res_core checkout (and only of one), the record of every start and
resume in config.json, and the commits res-report prints."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from res_core.app import provenance

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _git(top: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(top), *args], check=True, capture_output=True, text=True).stdout.strip()


def _checkout(tmp_path: Path, layout: str) -> Path:
    """A git repository holding a package directory at ``layout`` with one committed file."""
    top = tmp_path / "repo"
    pkg = top / layout
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("x = 1\n")
    _git(top, "init", "-q")
    _git(top, "add", ".")
    _git(top, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    return pkg


def test_git_commit_of_a_checkout_and_its_dirty_flag(tmp_path):
    pkg = _checkout(tmp_path, "python/res_core")
    top = pkg.parents[1]
    got = provenance.git_commit(pkg)
    assert got == {"commit": _git(top, "rev-parse", "HEAD"), "dirty": False}
    (top / "untracked.txt").write_text("not part of the code\n")
    assert provenance.git_commit(pkg)["dirty"] is False  # untracked files do not count
    (pkg / "__init__.py").write_text("x = 2\n")
    assert provenance.git_commit(pkg)["dirty"] is True


def test_no_commit_for_a_package_inside_another_projects_repository(tmp_path):
    pkg = _checkout(tmp_path, "venv/lib/site-packages/res_core")
    assert provenance.git_commit(pkg) is None
    plain = tmp_path / "plain"
    plain.mkdir()
    assert provenance.git_commit(plain) is None  # no repository at all


def test_this_checkout_reports_its_head():
    import res_core
    pkg = Path(res_core.__file__).resolve().parent
    top = pkg.parents[1]
    if not (top / ".git").exists() or (top / "python" / "res_core") != pkg:
        pytest.skip("res_core is not imported from a checkout here")
    assert provenance.code_provenance()["commit"] == _git(top, "rev-parse", "HEAD")


def test_describe_commits_in_order_of_first_appearance():
    a, b = "a" * 40, "b" * 40
    metas = [
        {"code_history": [{"commit": a, "dirty": False}, {"commit": b, "dirty": True}]},
        {"code_history": [{"commit": a, "dirty": False}]},
        {"versions": {}},  # a run written before provenance was recorded
        {"code_history": [{"commit": None, "dirty": None}]},  # run from a wheel
    ]
    assert provenance.describe_commits(metas) == ["a" * 12, "b" * 12 + " (dirty)", "unrecorded"]


def test_config_json_records_every_start_and_resume(tmp_path):
    from test_train import fake_make_env, tiny_cfg

    from res_core.app import resolve
    from res_core.app.config import from_dict
    from res_core.app.loop import train

    cfg = tiny_cfg(tmp_path, t_max=100)
    train(cfg, make_env=fake_make_env, plots=False)
    meta = json.loads((Path(cfg.out) / "config.json").read_text())["_meta"]
    assert [h["t_env"] for h in meta["code_history"]] == [0]
    assert meta["code"]["res_core"] == meta["versions"]["res_core"]
    assert {"torch", "numpy", "python"} <= set(meta["versions"])
    train(resolve(from_dict({"t_max": 200}, cfg)), resume=True, make_env=fake_make_env, plots=False)
    meta = json.loads((Path(cfg.out) / "config.json").read_text())["_meta"]
    assert [h["t_env"] for h in meta["code_history"]] == [0, 100]
    assert meta["code"] == meta["code_history"][-1]
