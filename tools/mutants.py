#!/usr/bin/env python
"""Mutation probes: would the tests notice a wrong learner, return or target?

    python tools/mutants.py                 # every mutant against the fast test set
    python tools/mutants.py --only NAME ... # some of them
    python tools/mutants.py --tests tests/test_learner_reference.py   # against other tests

Each mutant is one textual change to the installed package's Python source (the text must occur
exactly once), applied to a copy of the package (with its compiled extension) that a child pytest
imports first (PYTHONPATH). A mutant is killed when the tests fail. Prints a table of every mutant,
whether it was killed and the first failing test; exit 1 if any survived. ``make mutants`` runs it;
it is not part of ``make test``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # relative to the res_core package directory
    old: str
    new: str


MUTANTS = [
    Mutant("double estimator selects with the target mixer", "app/learner.py",
           "        if not cfg.double_q:\n            select_mix = target_mix\n",
           "        if True:\n            select_mix = target_mix\n"),
    Mutant("greedy actions and weights from the target network", "app/learner.py",
           "select_qs = next_qs if cfg.double_q else next_tqs", "select_qs = next_tqs"),
    Mutant("terminal steps bootstrap", "app/learner.py",
           "not_done = 1.0 - batch.terminated", "not_done = torch.ones_like(batch.terminated)"),
    Mutant("padding counts in the TD error", "app/learner.py",
           "td = (q_tot - y) * mask  # (B, T)", "td = q_tot - y  # (B, T)"),
    Mutant("no discount in the target", "app/learner.py",
           "y = reward + cfg.gamma * not_done * target", "y = reward + not_done * target"),
    Mutant("the regularizer pulls towards the TD target", "app/learner.py",
           "reg = (q_tot - returns) * mask  # (B, T)", "reg = (q_tot - y) * mask  # (B, T)"),
    Mutant("RE+ penalises underestimation too", "app/learner.py",
           "reg = torch.clamp(q_tot - returns, min=0.0) * mask", "reg = (q_tot - returns) * mask"),
    Mutant("target network updated one period late", "app/learner.py",
           "/ self.cfg.target_update_interval >= 1.0", "/ self.cfg.target_update_interval > 1.0"),
    Mutant("returns run through the padding (reference)", "reference.py",
           "running = torch.where(valid[:, t], rewards[:, t] + gamma * running, torch.zeros_like(running))",
           "running = rewards[:, t] + gamma * running"),
    Mutant("softmax weights from the values (reference)", "reference.py",
           "weights = torch.exp(beta * (logits - shift))  # (..., M)",
           "weights = torch.exp(beta * (values - values.amax(dim=-1, keepdim=True)))  # (..., M)"),
    Mutant("cut episodes recorded as terminal", "app/collect.py",
           "terminated_rec[:, t] = active & res.terminated", "terminated_rec[:, t] = active & (res.terminated | res.truncated)"),
    Mutant("exploration coin reversed", "app/controller.py",
           "np.where(self._coin[:, t] < self._epsilon, random_actions, chosen)",
           "np.where(self._coin[:, t] >= self._epsilon, random_actions, chosen)"),
    Mutant("true return undiscounted", "app/evaluate.py",
           "returns = res_core.discounted_returns(reward, mask, gamma, backend=backend)  # (E, T)",
           "returns = res_core.discounted_returns(reward, mask, 1.0, backend=backend)  # (E, T)"),
    Mutant("sticky actions stick to the chosen action", "app/envs/base.py",
           "executed = np.where(self._stick[:, t], self._executed, chosen)",
           "executed = chosen"),
]


#: The fast test set, the files that check the mutated code first (pytest runs each file once).
FAST_SET = ["-m", "not slow", "tests/test_learner_reference.py", "tests/test_returns.py", "tests/test_parity.py",
            "tests/test_paper_pin.py", "tests/test_train.py", "tests/test_paper_train.py", "tests/test_mpe2_env.py", "tests"]


def package_dir() -> Path:
    import res_core
    return Path(res_core.__file__).resolve().parent


def run_mutant(m: Mutant, tests: list[str], pkg: Path, root: Path) -> tuple[bool, str]:
    """(killed, first failing test or why) of one mutant."""
    with tempfile.TemporaryDirectory(prefix="mutant-") as tmp:
        copy = Path(tmp) / "res_core"
        shutil.copytree(pkg, copy, ignore=shutil.ignore_patterns("__pycache__"))
        path = copy / m.file
        text = path.read_text()
        if text.count(m.old) != 1:
            return False, f"NOT APPLIED: the text occurs {text.count(m.old)} times in {m.file}"
        path.write_text(text.replace(m.old, m.new))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([tmp, *filter(None, [os.environ.get("PYTHONPATH")])])}
        guard = subprocess.run([sys.executable, "-c", "import res_core; print(res_core.__file__)"], env=env,
                               capture_output=True, text=True, cwd=root)
        if not guard.stdout.strip().startswith(tmp):
            return False, f"NOT APPLIED: the child imported {guard.stdout.strip()}"
        out = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "--tb=no", "-rf", *tests],
                             env=env, capture_output=True, text=True, cwd=root)
    if out.returncode == 0:
        return False, "survived"
    failed = [ln.split(" ", 1)[1].split(" - ")[0] for ln in out.stdout.splitlines() if ln.startswith("FAILED ")]
    return True, failed[0] if failed else out.stdout.strip().splitlines()[-1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", help="names (or parts of names) of the mutants to run")
    p.add_argument("--tests", nargs="+", default=FAST_SET, help="pytest arguments (default: the fast set, the likely killers first)")
    a = p.parse_args()
    root = Path(__file__).resolve().parents[1]
    pkg = package_dir()
    chosen = [m for m in MUTANTS if not a.only or any(o in m.name for o in a.only)]
    survivors = 0
    print(f"| mutant | file | killed | by |\n|---|---|---|---|")
    for m in chosen:
        killed, by = run_mutant(m, a.tests, pkg, root)
        survivors += not killed
        print(f"| {m.name} | {m.file} | {'yes' if killed else 'NO'} | {by} |", flush=True)
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
