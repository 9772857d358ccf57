"""The environment the tests run in is the locked one, and the mpe2 adapter refuses releases it
does not support with a message instead of an ImportError from deep inside the package."""
from __future__ import annotations

import re
import sys
import sysconfig
from importlib.metadata import distributions
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]


def _normalize(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _locked_versions() -> dict[str, set[str]]:
    lock = tomllib.loads((ROOT / "uv.lock").read_text())
    locked: dict[str, set[str]] = {}
    for pkg in lock["package"]:
        locked.setdefault(_normalize(pkg["name"]), set()).add(pkg["version"])
    return locked


def test_every_installed_distribution_is_the_locked_version():
    """`make test` installs with `uv sync --locked`: anything else in the venv, or another version,
    means the tests did not run on what the lock records."""
    locked = _locked_versions()
    if "res-core" not in {_normalize(d.metadata["Name"]) for d in distributions()}:
        pytest.skip("res_core is not installed in this interpreter (run through `make test`)")
    # Only what the installer put into this environment: ray, once imported, puts its vendored
    # copies (psutil, colorama) on sys.path, and those are part of the locked ray.
    site = {Path(sysconfig.get_paths()[k]).resolve() for k in ("purelib", "platlib")}
    wrong = []
    for dist in distributions(path=[str(p) for p in site]):
        name = _normalize(dist.metadata["Name"])
        if name in ("pip", "setuptools", "wheel"):  # the venv's own seed packages, if any
            continue
        if dist.version not in locked.get(name, set()):
            wrong.append(f"{name}=={dist.version} (lock: {sorted(locked.get(name, [])) or 'absent'})")
    assert not wrong, "installed but not as locked: " + ", ".join(sorted(wrong))


def test_lock_pins_the_supported_mpe2():
    locked = _locked_versions()
    assert locked["mpe2"] and all(v.startswith("1.1.") for v in locked["mpe2"]), locked["mpe2"]


def test_lock_pins_the_torchrl_that_benchmarl_allows():
    """BenchMARL 1.5 requires torchrl < 0.12 (read from its own metadata when installed), so the
    torchrl extra is locked at 0.11.x, with tensordict 0.11.x and vmas 1.5.x beside it."""
    locked = _locked_versions()
    assert locked["benchmarl"] == {"1.5.2"}, locked["benchmarl"]
    assert locked["torchrl"] == {"0.11.1"} and locked["tensordict"] == {"0.11.0"}, (locked["torchrl"], locked["tensordict"])
    assert locked["vmas"] == {"1.5.2"}, locked["vmas"]
    from importlib.metadata import PackageNotFoundError, requires

    try:
        wants = [r for r in requires("benchmarl") or [] if _normalize(re.split(r"[ <>=!~;\[]", r, maxsplit=1)[0]) == "torchrl"]
    except PackageNotFoundError:
        pytest.skip("benchmarl is not installed here")
    assert any("<0.12" in r.replace(" ", "") for r in wants), wants


def test_abi3_floor_matches_requires_python():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    floor = re.fullmatch(r">=3\.(\d+)", pyproject["project"]["requires-python"])
    assert floor, pyproject["project"]["requires-python"]
    bindings = (ROOT / "rust" / "bindings" / "Cargo.toml").read_text()
    assert f'"abi3-py3{floor.group(1)}"' in bindings


@pytest.mark.parametrize("found", ["1.2.0", "1.0.0", "2.0", None, "weird"])
def test_unsupported_mpe2_is_refused_with_the_supported_range(found):
    from res_core.app.envs.mpe2 import UnsupportedMPE2Error, _check_mpe2_version

    with pytest.raises(UnsupportedMPE2Error, match=r"mpe2 >=1\.1,<1\.2"):
        _check_mpe2_version(found)


@pytest.mark.parametrize("found", ["1.1.0", "1.1.1", "1.1.7"])
def test_supported_mpe2_is_accepted(found):
    from res_core.app.envs.mpe2 import _check_mpe2_version

    _check_mpe2_version(found)  # no exception


def test_the_paper_suite_imports_without_mpe2():
    """A subprocess where importing mpe2 fails: the paper suite and res-train's config still work,
    and the mpe2 adapters say what is missing."""
    import subprocess

    code = (
        "import sys, builtins\n"
        "real = builtins.__import__\n"
        "def no_mpe2(name, *a, **k):\n"
        "    if name == 'mpe2' or name.startswith('mpe2.'):\n"
        "        raise ImportError('no mpe2 here')\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = no_mpe2\n"
        "import importlib.metadata as md\n"
        "real_version = md.version\n"
        "md.version = lambda n: (_ for _ in ()).throw(md.PackageNotFoundError(n)) if n == 'mpe2' else real_version(n)\n"
        "import numpy as np\n"
        "from res_core.app.envs.paper import PaperVecEnv\n"
        "env = PaperVecEnv('predator_prey', 2); env.reset(np.arange(2)); print(env.get_obs().shape)\n"
        "from res_core.app import TrainConfig, resolve\n"
        "print(resolve(TrainConfig(out='x')).env_suite)\n"
        "try:\n"
        "    from res_core.app.envs.mpe2 import Mpe2TeamEnv\n"
        "except ImportError as e:\n"
        "    print(type(e).__name__, 'mpe2 >=1.1,<1.2' in str(e))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:3] == ["(2, 3, 16)", "paper", "UnsupportedMPE2Error True"], out.stdout
