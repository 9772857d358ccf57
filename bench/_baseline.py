"""An earlier commit's code beside this one: its python/ directory with its own native module.

Shared by the benchmarks that time a commit against this code in one run (bench/train_speed.py
``--baseline-ref``, bench/env_speed.py ``--suite smax --baseline-ref``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def build_checkout(ref: str, profile: str = "release") -> str:
    """The python/ directory of commit ``ref``, with its own native module, under
    target/baseline/REF (REF-PROFILE for another cargo profile than release).

    Extracted with ``git archive`` and built with ``cargo build --profile PROFILE`` (its own lock
    and target directory) the first time; reused afterwards. Build it with the profile the code
    it is timed against was built with (`make bench-smax` builds ``dist``)."""
    name = ref[:12] if profile == "release" else f"{ref[:12]}-{profile}"
    base = os.path.join(ROOT, "target", "baseline", name)
    python_dir = os.path.join(base, "src", "python")
    module = os.path.join(python_dir, "res_core", "_core.abi3.so")
    if os.path.exists(module):
        return python_dir
    src = os.path.join(base, "src")
    shutil.rmtree(src, ignore_errors=True)
    os.makedirs(src)
    archive = subprocess.run(["git", "-C", ROOT, "archive", "--format=tar", ref], check=True, capture_output=True).stdout
    with tempfile.TemporaryFile() as f:
        f.write(archive)
        f.seek(0)
        with tarfile.open(fileobj=f) as tar:
            tar.extractall(src, filter="data")
    print(f"building the native module of {ref[:12]} ({profile} profile, cargo, once) ...", file=sys.stderr)
    subprocess.run(["cargo", "build", "--profile", profile, "--locked", "-q", "-p", "res_core_bindings",
                    "--target-dir", os.path.join(base, "cargo-target")], cwd=src, check=True)
    shutil.copy(os.path.join(base, "cargo-target", profile, "lib_core.so"), module)
    return python_dir
