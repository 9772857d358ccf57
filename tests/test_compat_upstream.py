"""The upstream mixers themselves take the fused path and give their own function.

res_core.compat recognizes PyMARL's, EPyMARL's, the RES authors' and pymarl2's mixers by the
code of their forward (fingerprints in res_core/_compat_mixers.py). Their mixer files are
vendored unchanged under tests/upstream/ (Apache-2.0; tests/upstream/NOTICE names the commits),
so every test run checks the fingerprints against the real code. Other checkouts can be added:

    RES_CORE_UPSTREAM_SRC=/path/to/pymarl/src:/path/to/pymarl2/src python -m pytest tests/test_compat_upstream.py

Each directory is a repository's `src` (the one holding modules/mixers/). Every qmix.py /
nmix.py / vdn.py found there is loaded as it is, and its mixers must take the fused path
(`TargetInfo.path == "fused"`) and match the float64 loop over their own forward.
"""
from __future__ import annotations

import importlib.util
import os
import sys
import types
from types import SimpleNamespace

import pytest
import torch

from res_core.compat import res_qmix_target
from test_compat_mixers import K, N, S, _assert_matches, _data, reference_target

VENDORED = os.path.join(os.path.dirname(os.path.abspath(__file__)), "upstream")
VENDORED_DIRS = [os.path.join(VENDORED, name) for name in ("pymarl", "pymarl2", "epymarl", "res")]
DIRS = VENDORED_DIRS + [d for d in os.environ.get("RES_CORE_UPSTREAM_SRC", "").split(os.pathsep) if d]


def _load(path: str, name: str):
    if "utils.th_utils" not in sys.modules:  # nmix.py imports pymarl2's orthogonal_init_ (used only if asked)
        utils = sys.modules.setdefault("utils", types.ModuleType("utils"))
        th_utils = types.ModuleType("utils.th_utils")
        th_utils.orthogonal_init_ = lambda module, gain=1: None
        utils.th_utils = th_utils
        sys.modules["utils.th_utils"] = th_utils
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _args(**kw):
    base = dict(n_agents=N, n_actions=K, state_shape=S, mixing_embed_dim=8, hypernet_layers=2, hypernet_embed=12,
                abs=True, qmix_pos_func="abs", qmix_pos_func_beta=1.0)
    return SimpleNamespace(**{**base, **kw})


def _cases():
    for i, root in enumerate(DIRS):
        mixers = os.path.join(root, "modules", "mixers")
        for file, builds in (
            ("qmix.py", [("QMixer", dict(hypernet_layers=1)), ("QMixer", dict(hypernet_layers=2)),
                         ("QMixer", dict(hypernet_layers=2, abs=False))]),
            ("nmix.py", [("Mixer", dict()), ("Mixer", dict(qmix_pos_func="softplus", qmix_pos_func_beta=2.0)),
                         ("Mixer", dict(abs=False)), ("Mixer", dict(use_feature_norm=True))]),
            ("vdn.py", [("VDNMixer", None)]),
        ):
            path = os.path.join(mixers, file)
            if os.path.exists(path):
                for cls, kw in builds:
                    yield pytest.param(path, f"upstream_{i}_{file[:-3]}", cls, kw, id=f"{os.path.basename(root)}:{file}:{cls}:{kw}")


def _make(module, cls, kw):
    if kw is None:
        return getattr(module, cls)()
    args = _args(**kw)
    if cls == "Mixer":
        return module.Mixer(args, abs=args.abs)
    return getattr(module, cls)(args)


@pytest.mark.parametrize("path, name, cls, kw", list(_cases()))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_upstream_mixer_takes_the_fused_path(path, name, cls, kw, dtype):
    module = _load(path, name)
    torch.manual_seed(0)
    mixer, target_mixer = _make(module, cls, kw).to(dtype), _make(module, cls, kw).to(dtype)
    mac_out, target_mac_out, states, avail = _data(2, dtype)
    got, info = res_qmix_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7, return_info=True)
    want = reference_target(mac_out, target_mac_out, mixer, target_mixer, states, avail, 0.7)
    _assert_matches(got, want, dtype)
    assert info.path == "fused", info
