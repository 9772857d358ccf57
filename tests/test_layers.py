"""The operator library imports without the experiment app: after ``import res_core``, its drop-in
and one operator call, no module of res_core.app or of the integrations (res_core.torchrl,
res_core.benchmarl), nor ray, matplotlib, pettingzoo, mpe2, torchrl, tensordict, benchmarl or vmas
is loaded."""
from __future__ import annotations

import json
import subprocess
import sys

CODE = """
import json, sys, torch
import res_core, res_core.compat, res_core.reference, res_core.nn
B, n, K, E = 2, 3, 4, 5
q = torch.randn(B, n, K)
w = res_core.QMixWeights(torch.rand(B, n, E), torch.randn(B, E), torch.rand(B, E), torch.randn(B))
values, greedy = res_core.qmix_subspace_target(q, q, w, w, 0.05)
assert values.shape == (B,) and greedy.shape == (B, n)
print(json.dumps(sorted(sys.modules)))
"""


def test_the_library_loads_no_app_module_and_no_app_dependency():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120, check=True)
    modules = json.loads(out.stdout.strip().splitlines()[-1])
    assert "res_core._core" in modules and "res_core.compat" in modules  # the library did load
    app = [m for m in modules if m.split(".")[:2] in (["res_core", "app"], ["res_core", "torchrl"], ["res_core", "benchmarl"])]
    third = [m for m in modules if m.split(".")[0] in ("ray", "matplotlib", "pettingzoo", "mpe2", "gymnasium", "tensorboard",
                                                      "torchrl", "tensordict", "benchmarl", "vmas", "hydra")]
    assert app == [] and third == [], (app, third)


def test_the_library_does_not_import_the_app_in_its_source():
    """No module of the library names the app (a lazy import inside a function would pass the test above)."""
    from pathlib import Path

    import res_core

    root = Path(res_core.__file__).parent
    library = [p for p in root.rglob("*.py") if "app" not in p.relative_to(root).parts]
    offenders = [str(p.relative_to(root)) for p in library if "res_core.app" in p.read_text() or "from .app" in p.read_text()]
    assert library and offenders == []


def test_the_env_layer_imports_nothing_of_the_app_above_it():
    """res_core.app.envs may import itself, the library and the error types below every layer
    (res_core.app.errors), never the config, loop or any other part of the app above it."""
    import re
    from pathlib import Path

    import res_core.app.envs

    root = Path(res_core.app.envs.__file__).parent
    named = {(str(p.relative_to(root)), m) for p in root.rglob("*.py")
             for m in re.findall(r"res_core\.app\.(\w+)", p.read_text())}
    assert named and {m for _, m in named} >= {"envs", "errors"}
    assert sorted((f, m) for f, m in named if m not in ("envs", "errors")) == []


def test_the_library_does_not_import_an_integration_in_its_source():
    """The operator library and the app name neither integration (nor torchrl / benchmarl): they
    import without the torchrl and benchmarl extras."""
    import re
    from pathlib import Path

    import res_core

    root = Path(res_core.__file__).parent
    integrations = {"torchrl.py", "benchmarl.py"}
    others = [p for p in root.rglob("*.py") if p.relative_to(root).as_posix() not in integrations]
    pattern = re.compile(r"^\s*(from|import)\s+(\.+|res_core\.)?(torchrl|tensordict|benchmarl|vmas)\b", re.M)
    offenders = [str(p.relative_to(root)) for p in others if pattern.search(p.read_text())]
    assert others and offenders == []


def test_the_integrations_without_their_extras_say_which_extra():
    """With torchrl (and so benchmarl) unimportable, the library still works and the integrations
    raise an ImportError naming the extra to install."""
    code = (
        "import builtins\n"
        "real = builtins.__import__\n"
        "def blocked(name, *a, **k):\n"
        "    if name.split('.')[0] in ('torchrl', 'benchmarl'):\n"
        "        raise ImportError('no ' + name + ' here')\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = blocked\n"
        "import torch, res_core, res_core.compat\n"
        "print(res_core.vdn_subspace_target(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), 0.1)[0].shape)\n"
        "for mod in ('res_core.torchrl', 'res_core.benchmarl'):\n"
        "    try:\n"
        "        __import__(mod)\n"
        "    except ImportError as e:\n"
        "        print(mod, 'res_core[' + mod.split('.')[1] + ']' in str(e))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:3] == ["torch.Size([1])", "res_core.torchrl True", "res_core.benchmarl True"], out.stdout
