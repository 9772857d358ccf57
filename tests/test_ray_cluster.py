"""res-sweep --address on a real two-node Ray cluster, and the loss of a node mid-sweep.

The cluster is two ``ray start`` processes on this machine (1 CPU each, the ``ray`` CLI of this
interpreter's environment), each in its own session and temp dir, so that "the worker node dies" is
a SIGKILL of every process of that node's session: its raylet, its Ray workers and the res-train
they run (a machine losing power). The sweep (2 methods x 2 seeds x 400 steps on predator_prey) must
still finish every run with exactly the metrics of an uninterrupted run: the lost run is re-run by
Ray on the surviving node and resumes from its checkpoint. The reference is an uninterrupted
res-train of the same run, started as soon as the node is killed.

Only the processes this test started are stopped (by session id), on success and on failure.
Linux only (/proc). Ray binds its gRPC servers on all interfaces and rewrites 127.0.0.1 to the
machine's reachable address (ray._private.services.resolve_ip_for_localhost); the test itself uses
127.0.0.1 everywhere it names an address and starts no dashboard.
"""
from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

import res_core
from res_core.app import sweep
from res_core.app.loop import TIMING_KEYS


pytestmark = [pytest.mark.slow,  # a two-node Ray cluster
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kills a node by its /proc session")]

RAY_CLI = Path(sys.executable).parent / "ray"
PYTHON_SRC = Path(res_core.__file__).resolve().parents[1]  # the res_core under test, for the Ray workers
ENV = "predator_prey"
ALGOS = ("qmix", "res_qmix")
SEEDS = (0, 1)
T_MAX = 400
# 16 episodes of 25 steps, a metrics line every 100 steps, a checkpoint every 2 episodes.
# One episode per rollout (the paper suite's default is 8 in lockstep): 25-step granularity, so
# the worker node can be killed between two metrics lines.
TRAIN_OPTS = ["--batch-size-run", "1", "--batch-size", "4", "--buffer-size", "64", "--test-nepisode", "2", "--test-interval", "100",
              "--log-interval", "100", "--save-interval", "2", "--no-progress"]
LOGGED_STEPS = [100, 200, 300, 400]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_stat(pid: int) -> tuple[str, int] | None:
    """(state, session id) of a process from /proc/PID/stat; None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[3])


def session_pids(sid: int) -> list[int]:
    """The live (not zombie) processes of session ``sid``."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = proc_stat(int(entry))
            if st is not None and st[1] == sid and st[0] != "Z":
                pids.append(int(entry))
    return pids


def kill_session(sid: int, sig: int) -> None:
    """Send ``sig`` to every process of session ``sid``; for SIGKILL, again until none is left (a
    process may be forked between the listing and the kill), for at most 10 s."""
    deadline = time.time() + 10
    while True:
        pids = session_pids(sid)
        for pid in pids:
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        if sig != signal.SIGKILL or not pids or time.time() > deadline:
            return
        time.sleep(0.05)


@dataclass
class Node:
    name: str
    proc: subprocess.Popen  # `ray start --block`, leader of the node's session: sid == proc.pid
    log: Path

    def stop(self) -> None:
        """SIGTERM every process of the node's session, SIGKILL what is left after 15 s."""
        kill_session(self.proc.pid, signal.SIGTERM)
        deadline = time.time() + 15
        while session_pids(self.proc.pid) and time.time() < deadline:
            time.sleep(0.2)
        kill_session(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)


def start_node(root: Path, name: str, args: list[str], env: dict[str, str]) -> Node:
    log = root / f"{name}.log"
    cmd = [str(RAY_CLI), "start", "--block", "--num-cpus", "1", "--temp-dir", str(root / name),
           "--node-ip-address", "127.0.0.1", "--disable-usage-stats",
           "--node-manager-port", str(free_port()), "--object-manager-port", str(free_port()),
           "--dashboard-agent-listen-port", str(free_port()), "--dashboard-agent-grpc-port", str(free_port()),
           "--metrics-export-port", str(free_port()), "--runtime-env-agent-port", str(free_port()), *args]
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True)
    return Node(name, proc, log)


def alive_nodes(address: str, env: dict[str, str]) -> int:
    """Active nodes according to `ray status` (0 if it cannot tell yet)."""
    try:
        out = subprocess.run([str(RAY_CLI), "status", "--address", address], capture_output=True, text=True,
                             timeout=60, env=env).stdout
    except subprocess.TimeoutExpired:
        return 0
    active = out.split("Active:", 1)[1].split("Pending:", 1)[0] if "Active:" in out else ""
    return len(re.findall(r"^\s*\d+\s+node_", active, flags=re.M))


@dataclass
class Cluster:
    address: str
    env: dict[str, str]
    head: Node
    worker: Node
    root: Path


@pytest.fixture
def two_node_cluster():
    # A short temp dir of its own: Ray's unix socket paths live under it and must stay < 108 bytes.
    root = Path(tempfile.mkdtemp(prefix="rayc", dir="/tmp"))
    # Ray >= 2.61 refuses `ray start --head` without an auth token (local clusters have token auth
    # on by default); a cluster's token must reach every node and driver, so this one gets its own
    # (never the user's ~/.ray/auth_token), through the environment all of them inherit.
    token = root / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN_PATH": str(token),
           "PYTHONPATH": os.pathsep.join([str(PYTHON_SRC)] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    port = free_port()
    address = f"127.0.0.1:{port}"
    nodes: list[Node] = []

    def wait_for(count: int, deadline: float) -> None:
        while alive_nodes(address, env) < count:
            for n in nodes:
                assert n.proc.poll() is None, f"ray start ({n.name}) exited:\n{n.log.read_text()[-3000:]}"
            assert time.time() < deadline, f"{count} Ray node(s) did not come up in time"
            time.sleep(1)

    try:
        deadline = time.time() + 180
        nodes.append(start_node(root, "head", ["--head", "--port", str(port), "--include-dashboard", "false"], env))
        # The worker gives up if the head's GCS does not answer within about 40 s, which a loaded
        # machine can miss: it starts once the head is up.
        wait_for(1, deadline)
        nodes.append(start_node(root, "worker", ["--address", address], env))
        wait_for(2, deadline)
        yield Cluster(address, env, nodes[0], nodes[1], root)
    finally:
        for n in reversed(nodes):
            n.stop()
        shutil.rmtree(root, ignore_errors=True)


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def without_timing(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def running_on(run_dir: Path, sid: int) -> bool:
    """Whether the run's current res-train (pid from sweep_attempt.json) belongs to session ``sid``."""
    try:
        att = json.loads((run_dir / sweep.ATTEMPT).read_text())
    except (OSError, ValueError):
        return False
    st = proc_stat(int(att.get("pid", -1)))
    return st is not None and st[1] == sid and "ended" not in att


def test_sweep_survives_losing_a_node(two_node_cluster, tmp_path):
    cl = two_node_cluster
    out = tmp_path / "sweep"
    dirs = {(a, s): out / sweep.run_name(ENV, a, s) for a in ALGOS for s in SEEDS}
    sweep_log = tmp_path / "res-sweep.log"
    cmd = [sys.executable, "-m", "res_core.app.sweep", "--address", cl.address, "--envs", ENV, "--algos", ",".join(ALGOS),
           "--seeds", ",".join(map(str, SEEDS)), "--t-max", str(T_MAX), "--out", str(out), "--refresh", "10",
           "--max-retries", "2", *TRAIN_OPTS]
    with open(sweep_log, "wb") as f:
        driver = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=cl.env,
                                  start_new_session=True)
    reference = None
    try:
        # Wait for a run of the worker node to have a checkpoint and a metrics line but not be finished,
        # then kill the node.
        victim = None
        deadline = time.time() + 150
        while victim is None and driver.poll() is None and time.time() < deadline:
            for key, d in dirs.items():
                if running_on(d, cl.worker.proc.pid) and (d / "checkpoint.pt").exists():
                    rows = metrics(d) if (d / "metrics.jsonl").exists() else []
                    if rows and rows[-1]["t_env"] < T_MAX:  # mid-way: some lines written, more to come
                        victim = key
                        break
            time.sleep(0.02)
        assert victim is not None, "no run of the worker node got mid-way:\n" + sweep_log.read_text()[-3000:]
        kill_session(cl.worker.proc.pid, signal.SIGKILL)
        cl.worker.proc.wait(timeout=30)
        vdir = dirs[victim]
        rows_at_kill = metrics(vdir) if (vdir / "metrics.jsonl").exists() else []
        assert not session_pids(cl.worker.proc.pid), "the worker node's processes survived SIGKILL"

        # The reference: the same run uninterrupted (on the CPU the dead node leaves free).
        ref_dir = tmp_path / "reference"
        reference = subprocess.Popen(
            [sys.executable, "-m", "res_core.app.cli", "--env", ENV, "--algo", victim[0], "--seed", str(victim[1]),
             "--t-max", str(T_MAX), "--out", str(ref_dir), *TRAIN_OPTS],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=cl.env)
        rc = driver.wait(timeout=240)
        text = sweep_log.read_text()
        assert reference.wait(timeout=120) == 0
    finally:
        for p in (driver, reference):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL) if p is driver else p.kill()
                p.wait()

    assert rc == 0, f"the sweep did not finish every run after losing a node:\n{text[-4000:]}"
    assert rows_at_kill and rows_at_kill[-1]["t_env"] < T_MAX, "the victim had finished before the kill"
    # Every run: each logged step exactly once, up to t_max, and finished.
    for d in dirs.values():
        assert [r["t_env"] for r in metrics(d)] == LOGGED_STEPS, d.name
        assert sweep.is_finished(d, T_MAX), d.name
    # The lost run: re-run by Ray (attempt 2), resumed from its checkpoint, the same rows as uninterrupted.
    vdir = dirs[victim]
    att = json.loads((vdir / sweep.ATTEMPT).read_text())
    assert (att["attempt"], att["status"], att["returncode"]) == (2, "done", 0)
    log = (vdir / "train.log").read_text()
    assert "attempt 1 (host" in log and "was lost" in log and "[resume]" in log
    assert (f"res-sweep: {vdir.name} done at attempt 2: 1 attempt(s) lost with their node or worker, resumed from "
            f"its checkpoint (last metrics line found: t_env {rows_at_kill[-1]['t_env']})") in text
    assert without_timing(metrics(vdir)) == without_timing(metrics(ref_dir))
    status = json.loads((out / sweep.STATUS).read_text())
    by_run = {r["run"]: r for r in status["runs"]}
    assert {r["status"] for r in by_run.values()} == {"done"}
    assert by_run[vdir.name]["attempt"] == 2
    assert all(r["attempt"] == 1 for name, r in by_run.items() if name != vdir.name)
