"""res-sweep: a tiny real sweep through a local Ray (2 methods x 2 seeds x a few hundred steps), a run
killed mid-way (the others finish, the sweep reports it), and the re-run that resumes it without
recomputing the others.

Ray is required (CI installs the ``sweep`` extra): if it is missing or cannot start, these tests fail.
"""
from __future__ import annotations

import json
import os
import shlex
import signal
import threading
import time
from pathlib import Path

import pytest

try:
    import ray
except ImportError as e:  # fail loudly, never skip: CI must have the sweep extra
    raise ImportError("tests/test_sweep.py needs Ray: pip install res_core[sweep]") from e

from res_core.app import sweep
from res_core.app.sweep import parse_seeds, res_sweep_main

pytestmark = pytest.mark.slow  # a local Ray and real sweeps

ENVS = "predator_prey"
ALGOS = ["qmix", "res_qmix"]
SEEDS = [0, 1]
T_MAX = 400
# Tiny budget: 16 episodes of 25 steps, one per rollout (the paper suite's default is 8 in lockstep);
# training starts after 4 episodes; a checkpoint every 2.
TRAIN_OPTS = ["--batch-size-run", "1", "--batch-size", "4", "--buffer-size", "64", "--test-nepisode", "2", "--test-interval", "100",
              "--log-interval", "100", "--save-interval", "2", "--no-progress"]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module (startup is slow); res-sweep reuses an initialized Ray."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    assert ray.cluster_resources().get("CPU") == 2
    yield ray
    ray.shutdown()


def sweep_argv(out: Path, t_max: int = T_MAX) -> list[str]:
    return ["--envs", ENVS, "--algos", ",".join(ALGOS), "--seeds", "0-1", "--t-max", str(t_max), "--out", str(out),
            "--refresh", "5", *TRAIN_OPTS]


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def check_finished_run(run_dir: Path, algo: str, seed: int, t_max: int) -> None:
    assert (run_dir / "checkpoint.pt").exists(), run_dir
    cfg = json.loads((run_dir / "config.json").read_text())
    assert (cfg["env"], cfg["algo"], cfg["seed"], cfg["t_max"]) == (ENVS, algo, seed, t_max)
    assert cfg["batch_size"] == 4 and cfg["test_nepisode"] == 2  # pass-through options reached res-train
    rows = metrics(run_dir)
    t = [r["t_env"] for r in rows]
    assert t == sorted(t) and len(set(t)) == len(t), f"t_env not strictly increasing (counted twice?): {t}"
    assert t[-1] >= t_max
    for key in ("t_env", "episode", "return_mean", "test_return_mean", "q_estimate", "true_return", "bias",
                "loss", "epsilon", "steps_per_s"):
        assert key in rows[-1], key
    assert rows[-1]["test_return_mean"] is not None
    assert (run_dir / "train.log").exists()
    att = json.loads((run_dir / sweep.ATTEMPT).read_text())
    assert att["status"] == "done" and att["returncode"] == 0


def test_parse_seeds_and_passthrough_errors(capsys):
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("3,1,1") == [3, 1, 1]  # res-sweep drops the repeat and says so
    assert parse_seeds("0-1,5") == [0, 1, 5]
    with pytest.raises(SystemExit):
        res_sweep_main(["--envs", ENVS, "--algos", "qmix", "--t-max", "10", "--out", "/tmp/x", "--seed", "3"])
    assert "--seed is set by res-sweep" in capsys.readouterr().err
    assert res_sweep_main(["--envs", ENVS, "--algos", "nope", "--t-max", "10", "--out", "/tmp/x"]) == 2
    assert "unknown algo" in capsys.readouterr().err


def test_without_ray_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(sweep, "_import_ray", lambda: None)
    rc = res_sweep_main(["--envs", ENVS, "--algos", "qmix", "--t-max", "50", "--out", str(tmp_path / "s")])
    assert rc == 3
    assert "pip install res_core[sweep]" in capsys.readouterr().err


def test_ray_that_does_not_start_is_one_line_and_touches_no_run(monkeypatch, tmp_path, capsys):
    class RayThatTimesOut:
        @staticmethod
        def is_initialized():
            return False

        @staticmethod
        def init(**kwargs):
            raise Exception("The current node timed out during startup. This could happen because\nmore")

    monkeypatch.setattr(sweep, "_import_ray", lambda: RayThatTimesOut)
    rc = res_sweep_main(sweep_argv(tmp_path / "s"))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert err == ["res-sweep: Ray did not start: The current node timed out during startup. This could happen "
                   "because; no run was started, run the same command again to resume"]
    assert not any(p.is_dir() for p in (tmp_path / "s").iterdir())


def test_the_progress_table_has_a_win_rate_column_only_for_battles(tmp_path):
    from res_core.app.sweep.plan import RunSpec
    from res_core.app.sweep.supervise import RunRecord, summary

    def record(name, row):
        d = tmp_path / name
        d.mkdir()
        (d / "metrics.jsonl").write_text(json.dumps(row) + "\n")
        return RunRecord(RunSpec(name.split("-")[0], "qmix", 0, d), "new", status="running")

    base = {"t_env": 5000, "return_mean": 1.5, "test_return_mean": 2.25, "q_estimate": 3.0, "true_return": 2.0,
            "steps_per_s": 400.0}
    smax = [record("3m-qmix-s0", {**base, "test_battle_won_mean": 0.71875}), record("3m-qmix-s1", {**base})]
    head, first, second = summary(smax, 10_000, tmp_path, time.time()).splitlines()[1:]
    assert head.split() == ["run", "status", "t_env", "return", "test", "won", "q_est", "true", "steps/s"]
    assert first.split() == ["3m-qmix-s0", "running", "5000", "1.50", "2.25", "0.72", "3.00", "2.00", "400"]
    assert second.split()[5] == "-"  # no test round with a battle yet
    rows = json.loads((tmp_path / sweep.STATUS).read_text())["runs"]
    assert [r["test_battle_won_mean"] for r in rows] == [0.71875, None]
    other = [record("world-qmix-s0", base)]
    assert "won" not in summary(other, 10_000, tmp_path, time.time()).splitlines()[1].split()


def test_dry_run_lists_the_commands(tmp_path, capsys):
    assert res_sweep_main(sweep_argv(tmp_path / "s") + ["--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(ALGOS) * len(SEEDS)
    assert any("--algo res_qmix --seed 1 --t-max 400" in line and "--batch-size 4" in line for line in out)


def test_sweep_kill_one_then_resume(local_ray, tmp_path):
    out = tmp_path / "sweep"
    dirs = {(a, s): out / f"{ENVS}-{a}-s{s}" for a in ALGOS for s in SEEDS}
    victim = dirs[("res_qmix", 1)]
    # A run directory left by a run killed before its first checkpoint: started afresh, not resumed.
    stale = dirs[("qmix", 1)]
    stale.mkdir(parents=True)
    (stale / "metrics.jsonl").write_text('{"t_env": 25, "episode": 1}\n{"t_env": 5')

    result: dict = {}
    th = threading.Thread(target=lambda: result.setdefault("rc", res_sweep_main(sweep_argv(out))), daemon=True)
    th.start()
    # Kill the victim's res-train (SIGKILL: no chance to checkpoint) once it has a checkpoint, mid-way.
    deadline = time.time() + 150
    killed_at = None
    while time.time() < deadline and th.is_alive():
        att_path = victim / sweep.ATTEMPT
        if att_path.exists() and (victim / "checkpoint.pt").exists():
            try:
                att = json.loads(att_path.read_text())
            except json.JSONDecodeError:
                continue
            os.kill(att["pid"], signal.SIGKILL)
            killed_at = time.time()
            break
        time.sleep(0.01)
    assert killed_at is not None, "the victim run never wrote a checkpoint"
    th.join(timeout=240)
    assert not th.is_alive(), "the sweep did not finish"
    assert result["rc"] == 1, "a killed run must make the sweep report failure"

    victim_rows = metrics(victim) if (victim / "metrics.jsonl").exists() else []
    assert not victim_rows or victim_rows[-1]["t_env"] < T_MAX, "the victim was not killed mid-way"
    status = json.loads((out / sweep.STATUS).read_text())
    by_run = {r["run"]: r for r in status["runs"]}
    assert by_run[victim.name]["status"] == "failed"
    assert "signal 9" in by_run[victim.name]["error"]
    # The kill did not stop the others: all finished, every run directory complete.
    for (a, s), d in dirs.items():
        if d != victim:
            assert by_run[d.name]["status"] == "done", by_run[d.name]
            check_finished_run(d, a, s, T_MAX)
    assert metrics(stale)[0]["t_env"] >= 100  # the stale lines are gone: started afresh
    manifest = json.loads((out / sweep.MANIFEST).read_text())
    assert len(manifest["runs"]) == 4 and manifest["t_max"] == T_MAX

    others = [d for d in dirs.values() if d != victim]
    before = {d: ((d / "metrics.jsonl").stat().st_mtime_ns, (d / "checkpoint.pt").stat().st_mtime_ns,
                  len(metrics(d))) for d in others}

    # Re-run the same command: the finished runs are skipped, the killed one resumes from its checkpoint.
    assert res_sweep_main(sweep_argv(out)) == 0
    for d in others:
        after = ((d / "metrics.jsonl").stat().st_mtime_ns, (d / "checkpoint.pt").stat().st_mtime_ns, len(metrics(d)))
        assert after == before[d], f"{d.name} was recomputed"
    check_finished_run(victim, "res_qmix", 1, T_MAX)
    log = (victim / "train.log").read_text()
    assert "--resume" in log and "[resume]" in log
    status = json.loads((out / sweep.STATUS).read_text())
    assert sorted(r["status"] for r in status["runs"]) == ["done", "skipped", "skipped", "skipped"]


def test_stop_cancels_the_queued_runs(local_ray, tmp_path):
    """SIGINT to res-sweep while one run holds every CPU and another waits: the running one gets
    SIGTERM, the queued one is cancelled and never starts (before, Ray started it on the freed CPU),
    and both are reported interrupted. res-train is a stand-in that sleeps until SIGTERM."""
    import sys

    out = tmp_path / "sweep"
    first, queued = out / f"{ENVS}-qmix-s0", out / f"{ENVS}-res_qmix-s0"
    # Like res-train, it exits 0 on SIGTERM (having checkpointed); it says when its handler is in place.
    ready = tmp_path / "stand-in-ready"
    code = ("import signal, sys, time; signal.signal(signal.SIGTERM, lambda *_: sys.exit(0)); "
            f"open({str(ready)!r}, 'w').close(); time.sleep(120)")
    stand_in = shlex.join([sys.executable, "-c", code])
    argv = ["--envs", ENVS, "--algos", ",".join(ALGOS), "--seeds", "0", "--t-max", "100", "--out", str(out),
            "--cpus-per-run", "2", "--refresh", "5", "--train-cmd", stand_in]

    def interrupt_once_running():
        deadline = time.time() + 600  # a Ray worker's first start can take a minute on a busy machine
        while time.time() < deadline and not ready.exists():
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # handled in the main thread, where res-sweep runs

    threading.Thread(target=interrupt_once_running, daemon=True).start()
    assert res_sweep_main(argv) == 1
    assert (first / sweep.ATTEMPT).exists(), "the first run never started"
    assert json.loads((first / sweep.ATTEMPT).read_text())["status"] == "interrupted"
    assert not (queued / sweep.ATTEMPT).exists(), "the queued run was started after the stop"
    status = {r["run"]: r["status"] for r in json.loads((out / sweep.STATUS).read_text())["runs"]}
    assert status == {first.name: "interrupted", queued.name: "interrupted"}


def test_a_process_caught_in_its_exec_is_recognized_by_its_command_line(tmp_path):
    """Right after Popen returns, /proc/PID/cmdline is often still empty (the parent of a vfork
    resumes before the new image's arguments are set): most of 300 immediate reads were empty
    here. The check must wait for the command line, not call the process a stranger."""
    import subprocess
    import sys

    for _ in range(20):
        p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", str(tmp_path)])
        try:
            assert sweep._pid_runs_in(p.pid, tmp_path)
            assert not sweep._pid_runs_in(p.pid, tmp_path / "another-run")
        finally:
            p.kill()
            p.wait()
        assert not sweep._pid_runs_in(p.pid, tmp_path)  # gone (reaped)


def test_retried_attempt_stops_the_orphan_and_resumes(tmp_path):
    """sweep_task as Ray re-runs it after a lost attempt: the lost attempt's res-train, still alive on
    this host, is stopped before anything else writes the directory, and the run resumes from its
    checkpoint (state decided at execution, not at submission). res-train is replaced by a stand-in
    that records its arguments and writes the line a finished run ends with. The orphan is caught
    right after its exec, when /proc shows its command line empty for a moment (CI once failed so)."""
    import socket
    import subprocess
    import sys

    rd = tmp_path / f"{ENVS}-qmix-s0"
    rd.mkdir()
    (rd / "checkpoint.pt").write_bytes(b"stand-in")
    (rd / "metrics.jsonl").write_text('{"t_env": 100, "episode": 4}\n')
    orphan = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", str(rd)])
    try:
        (rd / sweep.ATTEMPT).write_text(json.dumps({"sweep_id": "S1", "attempt": 1, "host": socket.gethostname(),
                                                    "pid": orphan.pid, "started": time.time()}))
        stand_in = ("import json, sys; rd = sys.argv[sys.argv.index('--resume') + 1]; "
                    "open(rd + '/argv.json', 'w').write(json.dumps(sys.argv[1:])); "
                    "open(rd + '/metrics.jsonl', 'a').write(json.dumps({'t_env': 400, 'final': True}) + '\\n')")
        result = sweep.sweep_task(ENVS, "qmix", 0, str(rd), 400, ["--no-progress"], [sys.executable, "-c", stand_in],
                                  None, "S1")
        if orphan.poll() is None:  # say why, for a machine where this cannot be reproduced
            try:
                seen = (Path(f"/proc/{orphan.pid}/cmdline").read_bytes(), os.readlink("/proc/self"))
            except OSError as e:
                seen = repr(e)
            pytest.fail(f"the lost attempt's res-train was left running: pid {orphan.pid}, our pid {os.getpid()}, "
                        f"/proc sees {seen!r}, SIGTERM handler {signal.getsignal(signal.SIGTERM)!r}, "
                        f"train.log: {(rd / 'train.log').read_text()!r}")
    finally:
        if orphan.poll() is None:
            orphan.kill()
        orphan.wait()
    assert (result["status"], result["attempt"], result["resumed_from"]) == ("done", 2, 100)
    assert json.loads((rd / "argv.json").read_text()) == ["--resume", str(rd), "--t-max", "400", "--no-progress"]
    att = json.loads((rd / sweep.ATTEMPT).read_text())
    assert (att["attempt"], att["sweep_id"], att["status"]) == (2, "S1", "done")
    log = (rd / "train.log").read_text()
    assert "attempt 1 (host" in log and f"pid {orphan.pid}) was lost" in log and "still running: SIGTERM" in log
    # Another sweep's unfinished attempt is not "lost" to this one: attempt 1 again, no orphan hunt.
    (rd / sweep.ATTEMPT).write_text(json.dumps({"sweep_id": "S0", "attempt": 3, "host": "elsewhere", "pid": 1}))
    assert sweep.sweep_task(ENVS, "qmix", 0, str(rd), 400, [], [sys.executable, "-c", "pass"], None, "S1")["attempt"] == 1


def test_repeated_grid_entries_run_once_and_say_so(tmp_path, capsys):
    argv = ["--envs", "predator_prey,predator_prey", "--algos", "qmix,qmix", "--seeds", "1,0,1", "--t-max", "50",
            "--out", str(tmp_path / "s"), "--dry-run", *TRAIN_OPTS]
    assert res_sweep_main(argv) == 0
    cap = capsys.readouterr()
    assert cap.out.splitlines() == [f"predator_prey-qmix-s{s}: res-train " + line.split(": res-train ", 1)[1]
                                    for s, line in zip((0, 1), cap.out.splitlines())]  # two runs, seeds 0 and 1
    assert "--envs lists predator_prey more than once; each runs once" in cap.err
    assert "--algos lists qmix more than once" in cap.err and "--seeds lists 1 more than once" in cap.err


def test_an_implausible_grid_needs_yes(tmp_path, capsys):
    argv = ["--envs", ENVS, "--algos", "qmix", "--seeds", "0-1000000", "--t-max", "50", "--out", str(tmp_path / "s")]
    assert res_sweep_main(argv + ["--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["res-sweep: 1000001 runs planned (1 envs x 1 algos x 1000001 seeds), more than 200: check --seeds, "
                   "or pass --yes to start them"]
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("extra, message", [
    (["--num-cpus", "0"], "--num-cpus must be >= 1, got 0"),
    (["--num-cpus", "2", "--address", "auto"], "--num-cpus applies to a local Ray only"),
    (["--refresh", "0"], "--refresh must be > 0 seconds"),
])
def test_bad_sweep_options_exit_2(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        res_sweep_main(["--envs", ENVS, "--algos", "qmix", "--t-max", "50", "--out", str(tmp_path / "s"), *extra])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_dry_run_checks_what_a_real_run_checks(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    base = ["--envs", ENVS, "--algos", "qmix,res_qmix", "--t-max", "50", "--dry-run"]
    assert res_sweep_main(base + ["--out", str(a_file)]) == 2
    assert capsys.readouterr().err.strip() == f"res-sweep: --out {a_file} is a file, not a directory"
    assert res_sweep_main(base + ["--out", str(tmp_path / "s"), "--lr", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("res-sweep: res-train would refuse these runs: predator_prey / qmix:")
    assert "lr must be > 0, got -1.0" in err[0]
    assert not (tmp_path / "s").exists()
