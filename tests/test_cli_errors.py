"""Every failure of the issue's "raw tracebacks" list, through the command line: a one-line
message naming the file or option, exit code 2, and nothing written or left behind.

Tiny budgets on predator_prey. Most cases call the entry points in-process (res_train_main /
res_plot_main: an uncaught exception fails the test); the ones that are about processes (two
writers, kill -9) or that must show no traceback at all run ``python -m res_core.app.cli`` as a
subprocess. The full disk is simulated in-process (a torch.save that raises ENOSPC)."""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from res_core.app.cli import build_config, res_plot_main, res_train_main
from res_core.app.loop import train

pytestmark = pytest.mark.slow  # res-train child processes

# The mpe2 suite steps one 25-step episode at a time, which the step counts below rely on; the
# run-directory rules are the same for both suites.
TINY = ["--env-suite", "mpe2", "--algo", "res_qmix", "--t-max", "50", "--batch-size", "1", "--buffer-size", "4", "--test-nepisode", "1",
        "--test-interval", "25", "--log-interval", "25", "--save-interval", "1", "--no-progress",
        "--rnn-hidden-dim", "8", "--mixing-embed-dim", "4", "--hypernet-embed", "8"]


def _env() -> dict[str, str]:
    """The interpreter's own environment: the subprocess finds res_core the way a user's shell does."""
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "res_core.app.cli", *args], capture_output=True, text=True,
                          cwd=str(cwd), env=_env(), timeout=300)


def inproc(capsys, *args: str, prog: str = "res-train") -> subprocess.CompletedProcess:
    """res_train_main / res_plot_main in this process, as a CompletedProcess."""
    capsys.readouterr()
    rc = (res_plot_main if prog == "res-plot" else res_train_main)(list(args))
    cap = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, cap.out, cap.err)


def error_line(proc: subprocess.CompletedProcess, prog: str = "res-train") -> str:
    """The one error line: exit code 2, no traceback; at most the start-up banner before it."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert 1 <= len(lines) <= 2 and lines[-1].startswith(f"{prog}: "), proc.stderr
    if len(lines) == 2:
        assert " on predator_prey (mixer=" in lines[0], proc.stderr  # the banner
    return lines[-1]


def snapshot(d: Path) -> dict[str, bytes]:
    """Every file below d and its bytes (the lock file's note aside: it names the last writer)."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two finished tiny runs: predator_prey and physical_deception."""
    base = tmp_path_factory.mktemp("runs")
    out = {}
    for env in ("predator_prey", "physical_deception"):
        cfg, _ = build_config(["--env", env, *TINY, "--out", str(base / env)])
        assert train(cfg, plots=False).reason == "t_max"
        out[env] = base / env
    return out


def copy_run(runs, tmp_path, env="predator_prey") -> Path:
    dst = tmp_path / "run"
    shutil.copytree(runs[env], dst)
    return dst


# ----------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("damage, message", [
    ("empty", "checkpoint.pt is empty (not a res-train checkpoint)"),
    ("random", "checkpoint.pt is not a readable res-train checkpoint"),
    ("truncated", "checkpoint.pt is not a readable res-train checkpoint"),
])
def test_resume_from_a_corrupt_checkpoint(runs, tmp_path, capsys, damage, message):
    run = copy_run(runs, tmp_path)
    ck = run / "checkpoint.pt"
    ck.write_bytes({"empty": b"", "random": os.urandom(4096), "truncated": ck.read_bytes()[:3000]}[damage])
    before = snapshot(run)
    argv = ("--resume", str(run), "--t-max", "100")
    line = error_line(cli(*argv, cwd=tmp_path) if damage == "random" else inproc(capsys, *argv))
    assert str(ck) in line and message in line
    assert snapshot(run) == before


def test_resume_from_a_checkpoint_of_another_env(runs, tmp_path, capsys):
    run = copy_run(runs, tmp_path)
    shutil.copy(runs["physical_deception"] / "checkpoint.pt", run / "checkpoint.pt")
    before = snapshot(run)
    line = error_line(inproc(capsys, "--resume", str(run), "--t-max", "100"))
    assert f"{run / 'checkpoint.pt'} was written by a different run than {run / 'config.json'}" in line
    assert "env: 'physical_deception' != 'predator_prey'" in line
    assert snapshot(run) == before


def test_resume_of_a_directory_without_a_run(tmp_path, capsys):
    line = error_line(inproc(capsys, "--resume", str(tmp_path)))
    assert line == f"res-train: cannot resume: run config {tmp_path / 'config.json'} not found"


# ----------------------------------------------------------------------------- --out
def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    line = error_line(inproc(capsys, "--env", "predator_prey", *TINY, "--out", str(f)))
    assert line == f"res-train: --out {f} is a file, not a directory"
    assert f.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_out_is_an_unrelated_directory(tmp_path, capsys):
    d = tmp_path / "thesis"
    (d / "plots").mkdir(parents=True)
    (d / "plots" / "returns.png").write_bytes(b"\x89PNG my figure")
    (d / "done.json").write_text('{"chapters": 3}')
    (d / "chapter1.tex").write_text("\\section{Intro}")
    before = snapshot(d)
    line = error_line(inproc(capsys, "--env", "predator_prey", *TINY, "--out", str(d)))
    assert f"--out {d} is a directory that is not a res-train run (it holds chapter1.tex, done.json)" in line
    assert snapshot(d) == before and not (d / ".lock").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions; test_rundir simulates EROFS")
def test_out_in_a_read_only_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        line = error_line(cli("--env", "predator_prey", *TINY, "--out", str(ro / "run"), cwd=tmp_path))
        assert f"cannot create --out {ro / 'run'}: Permission denied" in line
        line = error_line(cli("--env", "predator_prey", *TINY, "--out", str(ro), cwd=tmp_path))
        assert f"cannot write in {ro}: Permission denied" in line
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


# ----------------------------------------------------------------------------- two writers
def _wait_for_rows(path: Path, proc: subprocess.Popen, n: int = 1) -> None:
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if path.exists() and path.read_text().count("\n") >= n:
            return
        time.sleep(0.05)
    raise AssertionError(f"no metrics from the first writer: {proc.poll()}")


def test_a_second_writer_is_refused_and_a_killed_writer_releases_the_lock(runs, tmp_path, capsys):
    run = copy_run(runs, tmp_path)
    n_before = (run / "metrics.jsonl").read_text().count("\n")
    first = subprocess.Popen([sys.executable, "-m", "res_core.app.cli", "--resume", str(run), "--t-max", "1000000"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=str(tmp_path), env=_env())
    try:
        _wait_for_rows(run / "metrics.jsonl", first, n_before + 1)  # the first writer is running
        for argv in (["--resume", str(run), "--t-max", "2000"], ["--env", "predator_prey", *TINY, "--out", str(run)]):
            line = error_line(cli(*argv, cwd=tmp_path) if argv[0] == "--resume" else inproc(capsys, *argv))
            assert line == (f"res-train: {run} is being written by another process (pid {first.pid} on "
                            f"{os.uname().nodename}); wait for it to finish or choose another --out")
        first.send_signal(signal.SIGKILL)  # no chance to clean up: the OS releases the flock
        first.wait(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    t = torch.load(run / "checkpoint.pt", weights_only=True)["counters"]["t_env"]
    proc = inproc(capsys, "--resume", str(run), "--t-max", str(t + 25))
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    ts = [r["t_env"] for r in rows]
    assert ts == sorted(set(ts)) and ts[-1] == t + 25  # one writer's rows, each step once


# ----------------------------------------------------------------------------- options and config files
def test_config_file_not_utf8_or_a_directory(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_bytes(b'{"lr": "\xe9"}')
    assert error_line(cli("--config", str(bad), cwd=tmp_path)) == f"res-train: config file {bad} is not UTF-8 text (byte 8)"
    assert error_line(inproc(capsys, "--config", str(tmp_path))) == f"res-train: config file {tmp_path} is a directory, not a JSON file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def test_absurd_buffer_size_is_refused_before_anything_is_allocated(tmp_path, capsys):
    line = error_line(inproc(capsys, "--env", "predator_prey", *TINY, "--buffer-size", "1e8", "--out", str(tmp_path / "run")))
    assert "buffer_size=100000000 episodes" in line and "of memory: lower --buffer-size" in line
    assert not (tmp_path / "run").exists()


def test_a_bad_option_value_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        res_train_main(["--t-max", "lots"])
    line = error_line(subprocess.CompletedProcess([], e.value.code, "", capsys.readouterr().err))
    assert line == "res-train: argument --t-max: invalid integer 'lots' (see res-train --help)"


def test_full_disk_in_the_cli(tmp_path, monkeypatch, capsys):
    """ENOSPC on the 3rd checkpoint: exit 2, one line that says the last good checkpoint is kept."""
    from res_core.app.cli import res_train_main

    real_save, calls = torch.save, {"n": 0}

    def save(obj, f, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", save)
    out = tmp_path / "run"
    assert res_train_main(["--env", "predator_prey", *TINY, "--out", str(out)]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == (f"res-train: cannot write {out / 'checkpoint.pt'}: No space left on device; removed the partial "
                    f"checkpoint.pt.tmp, the last good checkpoint is kept (t_env=50)")
    assert not (out / "checkpoint.pt.tmp").exists()
    assert torch.load(out / "checkpoint.pt", weights_only=True)["counters"]["t_env"] == 50


# ----------------------------------------------------------------------------- res-plot
@pytest.mark.parametrize("damage, message", [
    ("metrics random", "metrics.jsonl holds no metrics row (line 1: "),
    ("metrics dir", "metrics.jsonl is a directory, not a file"),
    ("config json", "config.json is not valid JSON: Expecting value at line 1 column 1"),
    ("config utf8", "config.json is not UTF-8 text (byte 10)"),
    ("missing", "metrics.jsonl not found"),
])
def test_res_plot_on_malformed_runs(runs, tmp_path, capsys, damage, message):
    run = copy_run(runs, tmp_path)
    if damage == "metrics random":
        (run / "metrics.jsonl").write_bytes(os.urandom(512).replace(b"\n", b" "))
    elif damage == "metrics dir":
        (run / "metrics.jsonl").unlink()
        (run / "metrics.jsonl").mkdir()
    elif damage == "config json":
        (run / "config.json").write_text("nope")
    elif damage == "config utf8":
        (run / "config.json").write_bytes(b'{"algo": "\xff"}')
    elif damage == "missing":
        run = tmp_path / "nothing"
    argv = (str(run), "--out", str(tmp_path / "plots"))
    line = error_line(cli("plot", *argv, cwd=tmp_path) if damage == "metrics random" else inproc(capsys, *argv, prog="res-plot"),
                      prog="res-plot")
    assert message in line and str(run) in line
    assert not (tmp_path / "plots").exists()


def test_res_plot_warns_about_a_torn_line_and_plots_the_rest(runs, tmp_path, capsys):
    run = copy_run(runs, tmp_path)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"t_env": 75, "retu')
    proc = inproc(capsys, str(run), "--out", str(tmp_path / "plots"), prog="res-plot")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == f"res-plot: warning: {run / 'metrics.jsonl'}: skipped line 3 (not valid JSON (Unterminated string starting at): '{{\"t_env\": 75, \"retu')"
    assert (tmp_path / "plots" / "returns.png").stat().st_size > 1000


# ----------------------------------------------------------------------------- arguments checked before anything runs
@pytest.mark.parametrize("args, message", [
    (["--threads", "5000"], "threads must be in [1, 1024], got 5000"),
    (["--seed", "99999999999999999999"], "seed must be in [0, 9223372036854775807]"),
    (["--res-beta", "nan"], "res_beta must be finite, got nan"),
])
def test_out_of_range_settings_are_one_line(args, message, tmp_path, capsys):
    proc = inproc(capsys, "--env", "predator_prey", *TINY, *args, "--out", str(tmp_path / "run"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("res-train: invalid configuration: ") and message in lines[0], lines
    assert not (tmp_path / "run").exists()


def test_resume_cannot_shorten_a_run_and_a_finished_run_reports_its_last_row(runs, tmp_path, capsys):
    run = copy_run(runs, tmp_path)  # finished at t_max 50
    before = snapshot(run)
    line = error_line(inproc(capsys, "--resume", str(run), "--t-max", "25"))
    assert line == (f"res-train: cannot resume {run} with --t-max 25: it has already trained 50 steps "
                    "(a run cannot be shortened); pass --t-max 50 or more")
    assert snapshot(run) == before
    proc = inproc(capsys, "--resume", str(run), "--t-max", "50")
    assert proc.returncode == 0
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert f"res-train: {run} had already reached t_max=50 (nothing to train); its last metrics row: " in proc.stdout
    assert f'"t_env": 50, "return_mean": {json.dumps(last["return_mean"])}' in proc.stdout and "null" not in proc.stdout.split("row: ")[1]
    assert json.loads((run / "done.json").read_text())["t_env"] == 50


@pytest.mark.parametrize("damage, message", [
    ("truncated", "is not a readable opponent checkpoint (EOFError"),
    ("no_agent_params", "is not a MADDPG checkpoint of predator_prey's opponents (expected agent_params"),
    ("too_few_agents", "is not a MADDPG checkpoint of predator_prey's opponents"),
])
def test_corrupted_opponent_weights_name_the_file(damage, message, tmp_path, monkeypatch, capsys):
    from res_core.app.envs.paper import opponent_policies as op

    src = op.OPPONENT_DATA_DIR / "simple_tag_maddpg_episode_10000.pt"
    dst = tmp_path / "opponents" / src.name
    dst.parent.mkdir()
    if damage == "truncated":
        dst.write_bytes(src.read_bytes()[:1000])
    else:
        ck = torch.load(src, map_location="cpu", weights_only=True)
        torch.save({"nothing": 1} if damage == "no_agent_params" else {"agent_params": ck["agent_params"][:2]}, dst)
    monkeypatch.setattr(op, "OPPONENT_DATA_DIR", dst.parent)
    line = error_line(inproc(capsys, "--env", "predator_prey", *TINY[2:], "--out", str(tmp_path / "run")))
    assert line.startswith(f"res-train: {dst} ") and message in line, line
    assert not (tmp_path / "run").exists()
