"""The wheel installs and runs where there is no Rust toolchain.

Builds the manylinux2014 abi3 wheel as `make wheel` does (maturin --zig --compatibility
manylinux2014), with the fast `release` profile instead of `dist` to save CI time (or takes the
wheel that env RES_CORE_WHEEL points to), checks its tags, contents and metadata, installs it into
a fresh venv (no system site-packages) and, with a PATH that holds no cargo or rustc and the
checkout out of sight, loads the compiled `res_core._core` from the venv and calls a kernel
against a hand-computed value.

Why `res_core._core` and not `import res_core`: the package imports torch, and the torch that pip
resolves from PyPI on Linux is the CUDA build (about 5 GB with its nvidia wheels; the CPU build
lives on another index). The pure-Python layer is the same files the rest of the suite tests;
what only this test can check is that the compiled module in the wheel loads and runs without a
toolchain, against numpy alone. The wheel is installed with --no-deps (plus numpy), and its
metadata is checked to declare numpy and torch, so that `pip install <wheel>` brings them.
Skipped only when maturin is not installed.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # builds and installs the wheel

ROOT = Path(__file__).resolve().parent.parent


def _maturin() -> str | None:
    beside = Path(sys.executable).parent / "maturin"
    return str(beside) if beside.exists() else shutil.which("maturin")


def _uv() -> str | None:
    for candidate in (Path(sys.executable).parent / "uv", ROOT / ".tools" / "bin" / "uv"):
        if candidate.exists():
            return str(candidate)
    return shutil.which("uv")


def _wheel(tmp: Path) -> Path:
    given = os.environ.get("RES_CORE_WHEEL")
    if given:
        path = Path(given)
        assert path.is_file(), f"RES_CORE_WHEEL={given} is not a file"
        return path
    maturin = _maturin()
    if maturin is None:
        pytest.skip("maturin is not installed (it is a dev dependency: uv sync, or pip install 'maturin>=1.7,<2')")
    # maturin finds zig as `python -m ziglang` through the python on PATH: this interpreter's
    env = {**os.environ, "VIRTUAL_ENV": str(Path(sys.executable).parent.parent),
           "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])}
    out = tmp / "dist"
    done = subprocess.run([maturin, "build", "--profile", "release", "--zig", "--compatibility", "manylinux2014", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, f"maturin build failed:\n{done.stderr[-3000:]}"
    wheels = sorted(out.glob("res_core-*.whl"))
    assert len(wheels) == 1, f"expected one wheel in {out}, got {wheels}"
    return wheels[0]


def _requires_python_floor() -> str:
    text = (ROOT / "pyproject.toml").read_text()
    match = re.search(r'requires-python\s*=\s*">=\s*3\.(\d+)"', text)
    assert match, "pyproject.toml: requires-python = \">=3.X\" expected"
    return f"cp3{match.group(1)}"


def _no_rust_path(venv_bin: Path) -> str:
    """venv/bin plus the system directories that hold neither cargo nor rustc."""
    dirs = [str(venv_bin)] + [d for d in ("/usr/local/bin", "/usr/bin", "/bin") if Path(d).is_dir()]
    kept = [d for d in dirs if not (Path(d, "cargo").exists() or Path(d, "rustc").exists())]
    return os.pathsep.join(kept)


def test_wheel_installs_and_runs_without_rust(tmp_path):
    wheel = _wheel(tmp_path)
    # the tags: abi3 from the requires-python floor, manylinux2014 = glibc 2.17
    floor = _requires_python_floor()
    assert f"-{floor}-abi3-" in wheel.name, f"{wheel.name}: expected the abi3 tag with floor {floor}"
    assert "manylinux_2_17_x86_64" in wheel.name or "manylinux2014_x86_64" in wheel.name, f"{wheel.name}: not manylinux2014"
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        metadata = next(zf.read(n).decode() for n in names if n.endswith(".dist-info/METADATA"))
    assert "res_core/_core.abi3.so" in names and "res_core/ops.py" in names, sorted(names)[:20]
    assert "Requires-Python: >=3.10" in metadata
    requires = re.findall(r"^Requires-Dist: ([A-Za-z0-9_.-]+)", metadata, flags=re.M)
    assert "numpy" in requires and "torch" in requires, requires

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)  # no --system-site-packages
    python = venv / "bin" / "python"
    uv = _uv()
    for args in (["--no-deps", str(wheel)], ["numpy"]):
        if uv is not None:
            install = [uv, "pip", "install", "--python", str(python), *args]
            done = subprocess.run(install + ["--offline"], capture_output=True, text=True)  # uv's cache when it has them
            if done.returncode != 0:
                subprocess.run(install, check=True, capture_output=True, text=True)
        else:
            subprocess.run([str(python), "-m", "pip", "install", "-q", *args], check=True)

    env = {"PATH": _no_rust_path(venv / "bin"), "HOME": str(tmp_path), "LANG": "C.UTF-8"}
    assert shutil.which("cargo", path=env["PATH"]) is None and shutil.which("rustc", path=env["PATH"]) is None
    # One agent, K = 2, utilities (0, 1), beta = ln 3: softmax weights (1/4, 3/4), target 0.75.
    script = (
        "import importlib.util, math, sysconfig, numpy as np\n"
        "from pathlib import Path\n"
        "so = Path(sysconfig.get_paths()['purelib']) / 'res_core' / '_core.abi3.so'\n"
        "spec = importlib.util.spec_from_file_location('res_core._core', so)\n"
        "core = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(core)\n"
        "q = np.array([[[0.0, 1.0]]])\n"
        "values, greedy = core.vdn_subspace_target(q, q, math.log(3.0), None, False)\n"
        "assert abs(float(values[0]) - 0.75) < 1e-12 and int(greedy.reshape(-1)[0]) == 1, (values, greedy)\n"
        "print('ok', so)\n"
    )
    done = subprocess.run([str(python), "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("ok") and str(venv) in done.stdout, done.stdout
