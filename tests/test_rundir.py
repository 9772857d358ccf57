"""The run directory (res_core.app.rundir): metrics reader and writer with torn lines, atomic checkpoint
on a full disk, resume checks, foreign --out directories, extension = fresh run, the memory check
and the sweep's cross-invocation rule. In-process, with the tiny fake task of test_train."""
from __future__ import annotations

import dataclasses
import errno
import json
import os
import re
from pathlib import Path

import pytest
import torch

from res_core.app import metrics, rundir, sweep
from res_core.app.cli import build_config, res_train_main
from res_core.app import Learner, TrainConfig, resolve
from res_core.app.buffer import ReplayBuffer, replay_buffer_bytes
from res_core.app.config import ConfigError, check_memory, network_parameter_count
from res_core.app.rundir import RunDirError, RunDirWarning
from res_core.app.loop import train
from test_train import fake_make_env, strip_timing, tiny_cfg


def lines(out) -> list[str]:
    return (Path(out) / "metrics.jsonl").read_text().split("\n")


def rows(out) -> list[dict]:
    """Every line must parse: a torn line glued to the next row would fail here."""
    text = (Path(out) / "metrics.jsonl").read_text()
    assert text.endswith("\n")
    return [json.loads(line) for line in text.splitlines()]


# ----------------------------------------------------------------------------- metrics.jsonl
def test_read_metrics_skips_and_reports_torn_and_foreign_lines(tmp_path):
    (tmp_path / "metrics.jsonl").write_bytes(
        b'{"t_env": 25, "loss": 1.5}\n{"t_env": 50, "lo\n[1, 2]\n\xff\xfe\n{"t_env": 75}\n{"t_env": 100, "cut')
    with pytest.warns(RunDirWarning) as w:
        got = rundir.read_metrics(tmp_path)
    assert got == [{"t_env": 25, "loss": 1.5}, {"t_env": 75}]
    assert len(w) == 1
    msg = str(w[0].message)
    assert str(tmp_path / "metrics.jsonl") in msg and "line 2" in msg and "3 more (lines 3, 4, 6)" in msg
    # the reader the sweep (and res-report) import by the old name is this one
    assert sweep.read_metrics is rundir.read_metrics


def test_read_metrics_file_level_errors(tmp_path):
    assert rundir.read_metrics(tmp_path) == []  # not logged yet
    with pytest.raises(RunDirError, match="not found"):
        rundir.read_metrics(tmp_path, missing_ok=False)
    (tmp_path / "metrics.jsonl").write_bytes(os.urandom(64).replace(b"\n", b"x"))
    with pytest.raises(RunDirError, match=r"metrics.jsonl holds no metrics row \(line 1"):
        rundir.read_metrics(tmp_path)
    (tmp_path / "metrics.jsonl").unlink()
    (tmp_path / "metrics.jsonl").mkdir()
    with pytest.raises(RunDirError, match="is a directory"):
        rundir.read_metrics(tmp_path)


def test_resume_drops_and_reports_a_torn_counted_line_never_glues_rows(tmp_path):
    """The last line the checkpoint counts was cut (a disk that lost its tail): on resume it is
    dropped with a warning naming file and line, and the next row starts on a line of its own."""
    full = train(tiny_cfg(tmp_path, "full", t_max=250), make_env=fake_make_env, plots=False)
    cfg = tiny_cfg(tmp_path, "parts", t_max=100)
    train(cfg, make_env=fake_make_env, plots=False)
    path = Path(cfg.out) / "metrics.jsonl"
    assert torch.load(Path(cfg.out) / "checkpoint.pt", weights_only=True)["metrics_lines"] == 2
    first, second = path.read_text().splitlines()
    path.write_text(first + "\n" + second[: len(second) // 2])  # line 2 torn, no newline
    with pytest.warns(RunDirWarning, match=r"metrics.jsonl: line 2 is not a metrics row \(the file ends inside it\)"):
        train(dataclasses.replace(cfg, t_max=250), resume=True, make_env=fake_make_env, plots=False)
    expected = strip_timing(rows(full.out))
    got = strip_timing(rows(cfg.out))
    assert [r["t_env"] for r in expected] == [50, 100, 150, 200, 250]
    assert got == [expected[0]] + expected[2:]  # exactly the torn row is lost, the others equal


def test_metrics_writer_keeps_whole_lines_when_the_disk_refuses(tmp_path):
    w = rundir.MetricsWriter(tmp_path / "metrics.jsonl", keep_rows=None)
    w.write({"t_env": 1})
    real_write = w.f.write

    def half_then_enospc(text):
        real_write(text[:5])
        w.f.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    w.f.write = half_then_enospc
    with pytest.raises(RunDirError, match=r"cannot append to .*metrics.jsonl: No space left on device"):
        w.write({"t_env": 2, "loss": 0.5})
    w.f.write = real_write
    w.write({"t_env": 3})
    w.close()
    assert rows(tmp_path) == [{"t_env": 1}, {"t_env": 3}] and w.n_rows == 2


# ----------------------------------------------------------------------------- checkpoint
def test_full_disk_keeps_the_last_good_checkpoint_and_says_so(tmp_path, monkeypatch):
    """ENOSPC while writing the 2nd checkpoint: the partial tmp is removed, the first checkpoint
    is intact, the error says so; resuming after space is freed gives the uninterrupted run."""
    full = train(tiny_cfg(tmp_path, "full", t_max=150), make_env=fake_make_env, plots=False)
    cfg = tiny_cfg(tmp_path, "run", t_max=150, save_interval=5)
    real_save = torch.save
    calls = {"n": 0}

    def save(obj, f, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            f.write(b"PK\x03\x04 partial zip")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", save)
    with pytest.raises(RunDirError) as e:
        train(cfg, make_env=fake_make_env, plots=False)
    msg = str(e.value)
    assert "checkpoint.pt: No space left on device" in msg and "removed the partial checkpoint.pt.tmp" in msg
    assert "the last good checkpoint is kept (t_env=25)" in msg and "\n" not in msg
    out = Path(cfg.out)
    assert not (out / "checkpoint.pt.tmp").exists()
    assert rundir.load_checkpoint(out / "checkpoint.pt")["counters"] == {**rundir.load_checkpoint(out / "checkpoint.pt")["counters"], "t_env": 25, "episode": 5}
    monkeypatch.setattr(torch, "save", real_save)
    train(cfg, resume=True, make_env=fake_make_env, plots=False)
    assert strip_timing(rows(cfg.out)) == strip_timing(rows(full.out))


@pytest.mark.parametrize("content, message", [
    (b"", "is empty"),
    (b"\x00\x93NUMPY random bytes \xff" * 10, "is not a readable res-train checkpoint"),
    ("truncated", "is not a readable res-train checkpoint"),
    ("other dict", "is not a res-train checkpoint (expected the entries"),
])
def test_unusable_checkpoint_is_refused_with_one_line(tmp_path, content, message):
    cfg = tiny_cfg(tmp_path, t_max=50)
    train(cfg, make_env=fake_make_env, plots=False)
    ck = Path(cfg.out) / "checkpoint.pt"
    if content == "truncated":
        content = ck.read_bytes()[: ck.stat().st_size // 2]
    elif content == "other dict":
        torch.save({"state_dict": {"w": torch.zeros(2)}}, ck)
        content = ck.read_bytes()
    ck.write_bytes(content)
    before = {p.name: p.read_bytes() for p in Path(cfg.out).iterdir() if p.is_file()}
    with pytest.raises(RunDirError) as e:
        train(dataclasses.replace(cfg, t_max=100), resume=True, make_env=fake_make_env, plots=False)
    assert message in str(e.value) and "checkpoint.pt" in str(e.value) and "\n" not in str(e.value)
    after = {p.name: p.read_bytes() for p in Path(cfg.out).iterdir() if p.is_file()}
    assert after == before  # nothing written, nothing left behind


def test_resume_refuses_a_checkpoint_of_another_run_naming_the_fields(tmp_path):
    a = tiny_cfg(tmp_path, "a", t_max=50)
    b = tiny_cfg(tmp_path, "b", t_max=50, seed=3, algo="qmix", lr=1e-3)
    train(a, make_env=fake_make_env, plots=False)
    train(b, make_env=fake_make_env, plots=False)
    (Path(a.out) / "checkpoint.pt").write_bytes((Path(b.out) / "checkpoint.pt").read_bytes())
    with pytest.raises(RunDirError) as e:
        train(dataclasses.replace(a, t_max=100), resume=True, make_env=fake_make_env, plots=False)
    msg = str(e.value)
    assert "different run than" in msg and "config.json" in msg
    assert "algo: 'qmix' != 'res_qmix'" in msg and "seed: 3 != 0" in msg and "lr: 0.001 != 0.0005" in msg
    assert "t_max" not in msg  # resume-overridable: an extension is not a mismatch


# ----------------------------------------------------------------------------- --out
def test_out_refuses_a_foreign_directory_and_a_file(tmp_path):
    foreign = tmp_path / "mine"
    (foreign / "plots").mkdir(parents=True)
    (foreign / "plots" / "returns.png").write_bytes(b"my figure")
    (foreign / "config.json").write_text('{"model": "resnet"}')  # not a res-train config
    before = {p: p.read_bytes() for p in foreign.rglob("*") if p.is_file()}
    with pytest.raises(RunDirError, match=r"is a directory that is not a res-train run \(it holds config.json\)"):
        train(tiny_cfg(tmp_path, "mine", t_max=50), make_env=fake_make_env)
    assert {p: p.read_bytes() for p in foreign.rglob("*") if p.is_file()} == before
    only_plots = tmp_path / "plots_only"
    (only_plots / "plots").mkdir(parents=True)
    with pytest.raises(RunDirError, match="not a res-train run"):
        rundir.claim(only_plots, resume=False)
    a_file = tmp_path / "file"
    a_file.write_text("keep me")
    with pytest.raises(RunDirError, match="is a file, not a directory"):
        train(tiny_cfg(tmp_path, "file", t_max=50), make_env=fake_make_env)
    assert a_file.read_text() == "keep me"
    # a directory res-sweep prepared (its log only) and an empty one are fine
    prepared = tmp_path / "prepared"
    prepared.mkdir()
    (prepared / "train.log").write_text("===== res-sweep\n")
    rundir.claim(prepared, resume=False).release()
    (tmp_path / "empty").mkdir()
    rundir.claim(tmp_path / "empty", resume=False).release()


def test_lock_refuses_a_second_writer_and_is_released(tmp_path):
    cfg = tiny_cfg(tmp_path, t_max=50)
    train(cfg, make_env=fake_make_env, plots=False)
    lock = rundir.RunLock(Path(cfg.out))
    with pytest.raises(RunDirError, match=rf"{cfg.out} is being written by another process \(pid {os.getpid()} on"):
        train(dataclasses.replace(cfg, t_max=100), resume=True, make_env=fake_make_env, plots=False)
    lock.release()
    assert train(dataclasses.replace(cfg, t_max=100), resume=True, make_env=fake_make_env, plots=False).t_env == 100


def test_read_only_directory_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    real_open = os.open

    def refuse(path, *a, **k):
        if str(path).startswith(str(ro)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(os, "open", refuse)
    rc = res_train_main(["--env", "predator_prey", "--t-max", "25", "--batch-size", "1", "--buffer-size", "2",
                         "--test-nepisode", "0", "--no-progress", "--out", str(ro)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1] == f"res-train: cannot write in {ro}: Read-only file system (creating .lock)"
    assert list(ro.iterdir()) == []


# ----------------------------------------------------------------------------- extension = fresh run
@pytest.mark.parametrize("suite", ["mpe2", "paper"])
@pytest.mark.slow
def test_extending_a_finished_run_equals_a_fresh_run_to_the_new_budget(tmp_path, suite):
    """The issue's case: a run finished at X = 3000 steps, extended with --resume --t-max 6000,
    writes exactly the metrics of a straight 6000-step run (epsilon anneal and target updates
    included: the default settings, nothing given explicitly), on the stand-in mpe2 env and on the
    paper suite (8 episodes in lockstep per rollout)."""
    base = dict(env_suite=suite, batch_size=4, buffer_size=64, test_interval=500, log_interval=500, test_nepisode=2,
                save_interval=100, progress=False, rnn_hidden_dim=16, mixing_embed_dim=8, hypernet_embed=16)
    make_env = fake_make_env if suite == "mpe2" else None  # the paper suite's own envs
    straight = resolve(TrainConfig(t_max=6000, out=str(tmp_path / "straight"), **base))
    train(straight, make_env=make_env, plots=False)
    first = resolve(TrainConfig(t_max=3000, out=str(tmp_path / "extended"), **base))
    assert train(first, make_env=make_env, plots=False).reason == "t_max"
    assert json.loads((tmp_path / "extended" / "done.json").read_text())["t_env"] == 3000
    extended, resume = build_config(["--resume", str(tmp_path / "extended"), "--t-max", "6000"])
    assert resume and extended.t_max == 6000
    train(extended, resume=True, make_env=make_env, plots=False)
    want, got = strip_timing(rows(straight.out)), strip_timing(rows(extended.out))
    step = 500 if suite == "mpe2" else 600  # a log line after the first rollout reaching each interval (200 steps each)
    assert [r["t_env"] for r in got] == list(range(step, 6001, step))
    assert got == want
    for r in got:  # appendix E.1's 50000-step anneal, whatever t_max is
        assert r["epsilon"] == pytest.approx(1.0 - 0.95 * r["t_env"] / 50_000)


# ----------------------------------------------------------------------------- sizes
def test_buffer_and_network_sizes_match_what_is_allocated():
    # predator_prey's team: n = 3, K = 5, obs 16, state 62, T = 25; by hand, bytes per episode:
    # obs 26*3*16*4 + state 26*62*4 + avail 26*3*5*1 + actions 25*3*8 + reward/terminated/filled 3*25*4
    assert replay_buffer_bytes(1, 3, 5, 16, 62, 25) == 4992 + 6448 + 390 + 600 + 300
    buf = ReplayBuffer(7, 3, 5, 16, 62, 25)
    assert sum(t.nbytes for t in buf.data.values()) == replay_buffer_bytes(7, 3, 5, 16, 62, 25)
    for algo in ("res_qmix", "vdn"):
        cfg = resolve(TrainConfig(algo=algo, rnn_hidden_dim=24, mixing_embed_dim=8, hypernet_embed=16))
        L = Learner(cfg, 3, 5, 16, 62)
        n_params = sum(p.numel() for m in (L.agent, L.mixer) for p in m.parameters())
        assert network_parameter_count(cfg, 3, 5, 16, 62) == n_params, algo


def test_memory_check_refuses_absurd_sizes():
    cfg = resolve(TrainConfig(buffer_size=10**8))
    with pytest.raises(ConfigError, match=r"buffer_size=100000000 episodes .* more than this machine's 16.0 GiB of memory: lower --buffer-size"):
        check_memory(cfg, 3, 5, 16, 62, 25, memory_bytes=16 * 2**30)
    check_memory(resolve(TrainConfig()), 3, 5, 16, 62, 25, memory_bytes=16 * 2**30)  # the defaults fit
    # the limit is 2 x buffer + networks: just above it refused, at it accepted
    small = resolve(TrainConfig(buffer_size=100, batch_size=32))
    need = 2 * replay_buffer_bytes(100, 3, 5, 16, 62, 25) + 16 * network_parameter_count(small, 3, 5, 16, 62)
    check_memory(small, 3, 5, 16, 62, 25, memory_bytes=need)
    with pytest.raises(ConfigError):
        check_memory(small, 3, 5, 16, 62, 25, memory_bytes=need - 1)


# ----------------------------------------------------------------------------- JSON files
@pytest.mark.parametrize("content, message", [
    (b"{", "is not valid JSON"), (b"[1]", "must hold a JSON object"), (b'{"a": "\xff"}', "is not UTF-8 text (byte 7)"),
])
def test_json_readers_name_the_file(tmp_path, content, message):
    (tmp_path / "config.json").write_bytes(content)
    with pytest.raises(RunDirError, match=re.escape(f"run config {tmp_path / 'config.json'} {message}")):
        rundir.read_config(tmp_path)
    (tmp_path / "sweep.json").write_bytes(content)
    with pytest.raises(RunDirError, match=re.escape(f"sweep spec {tmp_path / 'sweep.json'} {message}")):
        rundir.read_sweep_spec(tmp_path)


def test_sweep_spec_runs_are_checked(tmp_path):
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": [{"dir": "a", "env": "e", "algo": "q", "seed": 0}, {"dir": "b"}]}))
    with pytest.raises(RunDirError, match=r"runs\[1\] must be an object with dir, env, algo and seed"):
        rundir.read_sweep_spec(tmp_path)
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": [{"dir": "../elsewhere", "env": "e", "algo": "q", "seed": 0}]}))
    with pytest.raises(RunDirError, match="must be a directory name inside the sweep"):
        rundir.read_sweep_spec(tmp_path)


def test_preset_labels_cover_every_preset():
    from res_core.app import PRESETS
    assert set(metrics.PRESET_LABELS) == set(PRESETS)
    assert metrics.preset_label("res_qmix") == "RES-QMIX" and metrics.task_label("predator_prey") == "predator-prey"


# ----------------------------------------------------------------------------- res-sweep across invocations
SWEEP_OPTS = ["--batch-size", "4", "--buffer-size", "16", "--test-nepisode", "1", "--log-interval", "50",
              "--test-interval", "50", "--save-interval", "10", "--no-progress"]


def _sweep_with_one_finished_run(tmp_path, t_max=100):
    """A sweep directory with one run finished at t_max, started the way res-sweep starts it."""
    out = tmp_path / "sweep"
    spec = sweep.RunSpec("predator_prey", "qmix", 0, out / "predator_prey-qmix-s0")
    cfg, _ = build_config(sweep.fresh_args(spec, t_max, SWEEP_OPTS))
    train(cfg, plots=False)  # the paper suite's own env
    return out, spec


def test_sweep_refuses_changed_passthrough_options_for_existing_runs(tmp_path, monkeypatch, capsys):
    out, spec = _sweep_with_one_finished_run(tmp_path)
    monkeypatch.setattr(sweep, "_import_ray", lambda: None)  # nothing may start
    argv = ["--envs", "predator_prey", "--algos", "qmix,vdn", "--t-max", "200", "--out", str(out)]
    rc = sweep.res_sweep_main(argv + [*SWEEP_OPTS, "--lr", "0.001", "--no-double-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "refusing to mix settings" in err
    assert "predator_prey-qmix-s0: config.json != this invocation: double_q: True != False; lr: 0.0005 != 0.001" in err
    # only the resume-overridable options differ: allowed; the resume passes them on
    problems, changes = sweep.check_existing_runs([spec], 200, [*SWEEP_OPTS, "--save-interval", "7", "--progress"])
    assert problems == [] and changes == {spec.name: [100, 200]}
    assert sweep.train_args(spec, 200, [*SWEEP_OPTS, "--save-interval=7", "--lr", "0.1"], "resume") == [
        "--resume", str(spec.dir), "--t-max", "200", "--save-interval", "7", "--no-progress"]


def test_sweep_records_a_changed_t_max_in_sweep_json(tmp_path, capsys):
    out, spec = _sweep_with_one_finished_run(tmp_path, t_max=100)
    rc = sweep.res_sweep_main(["--envs", "predator_prey", "--algos", "qmix", "--t-max", "50", "--out", str(out), *SWEEP_OPTS])
    assert rc == 0  # finished already (t_env 100 >= 50): nothing to run
    assert "t_max of 1 existing run(s) changes from 100 to 50" in capsys.readouterr().err
    manifest = rundir.read_sweep_spec(out)
    assert manifest["invocations"][-1]["t_max_changed"] == {spec.name: [100, 50]}
    (out / "sweep.json").write_text("{ not json")
    rc = sweep.res_sweep_main(["--envs", "predator_prey", "--algos", "qmix", "--t-max", "50", "--out", str(out), *SWEEP_OPTS])
    assert rc == 2 and f"sweep spec {out / 'sweep.json'} is not valid JSON" in capsys.readouterr().err


def test_normalized_bias_treats_a_float_residue_baseline_as_zero():
    """bias / |baseline|, except where the baseline is what cancelling rewards leave in float32."""
    from res_core.app.metrics import ZERO_BASELINE, normalized_bias

    assert normalized_bias(2.0, -4.0) == 0.5
    assert normalized_bias(-1.0, 2e-4) == -5000.0  # small but real: kept
    assert normalized_bias(1.7868847, 4.7683716530855236e-08) is None  # covert communication, QMIX s2
    assert normalized_bias(1.0, 0.0) is None and normalized_bias(1.0, -ZERO_BASELINE) is None
    assert normalized_bias(None, 1.0) is None and normalized_bias(1.0, None) is None
    assert normalized_bias(float("nan"), 1.0) is None and normalized_bias(1.0, float("inf")) is None
