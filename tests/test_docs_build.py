"""`make test`'s docs build can fail: the Makefile's own mkdocs command, run on a copy of the docs
with one broken link planted, exits non-zero and names that link (and only it, so the copy is
otherwise clean, as main is).

With mkdocs 1.6, ``--quiet`` drops the warnings before ``--strict`` counts them, so a build with
it exits 0 whatever the links; this test fails if the Makefile's command goes back to that.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLANTED = "a-page-that-does-not-exist.md"


def makefile_docs_command() -> list[str]:
    """The mkdocs command of the Makefile's ``test`` target, as argv after ``mkdocs``."""
    text = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^test:.*\n((?:\t.*\n)+)", text, re.M)
    assert recipe, "the Makefile has no test target"
    lines = [line for line in recipe.group(1).splitlines() if "mkdocs build" in line]
    assert len(lines) == 1, f"the test target should build the docs once: {lines}"
    argv = shlex.split(lines[0].strip())
    return argv[argv.index("build"):]


@pytest.mark.slow
def test_the_makefile_docs_build_fails_on_a_broken_link(tmp_path):
    copy = tmp_path / "repo"
    copy.mkdir()
    shutil.copy(ROOT / "mkdocs.yml", copy / "mkdocs.yml")
    # the run metrics are large and no page links to them
    shutil.copytree(ROOT / "docs", copy / "docs", ignore=shutil.ignore_patterns("metrics.jsonl"))
    shutil.copytree(ROOT / "python", copy / "python", ignore=shutil.ignore_patterns("*.so", "__pycache__"))
    page = copy / "docs" / "results.md"
    page.write_text(page.read_text() + f"\n[a broken link]({PLANTED})\n")
    argv = [a if not a.startswith("site") else str(tmp_path / "site") for a in makefile_docs_command()]
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", *argv], cwd=copy, capture_output=True, text=True,
                          env=env, timeout=600)
    out = done.stdout + done.stderr
    warnings = [line for line in out.splitlines() if line.startswith("WARNING")]
    assert done.returncode != 0, f"the build passed with a broken link:\n{out[-3000:]}"
    assert len(warnings) == 1 and PLANTED in warnings[0], out[-3000:]
