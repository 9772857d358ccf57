"""--use-tensorboard: the event file holds every metrics row, and a resumed run appends without
duplicating a step (what the stopped process logged after its checkpoint is purged)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from res_core.app import resolve, train
from res_core.app.cli import build_config
from res_core.app.config import from_dict
from res_core.app.tensorboard import TENSORBOARD_DIR, scalar_tag

from _fake_env import fake_make_env
from test_train import tiny_cfg

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = event_accumulator.EventAccumulator(str(run_dir / TENSORBOARD_DIR), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def check_matches(run_dir: Path) -> None:
    got, want = scalars(run_dir), rows(run_dir)
    for key in ("return_mean", "test_return_mean", "q_estimate", "loss", "epsilon", "n_updates"):
        expected = [(r["t_env"], r[key]) for r in want if isinstance(r.get(key), (int, float))]
        steps = [s for s, _ in got[scalar_tag(key)]]
        assert steps == sorted(set(steps)), f"{key}: a step logged twice: {steps}"
        assert [s for s, _ in got[scalar_tag(key)]] == [s for s, _ in expected], key
        for (_, v), (_, w) in zip(got[scalar_tag(key)], expected):
            assert math.isclose(v, w, rel_tol=1e-6, abs_tol=1e-6), (key, v, w)  # TensorBoard stores float32


def test_event_file_mirrors_metrics_and_resume_does_not_duplicate(tmp_path):
    cfg = tiny_cfg(tmp_path, "tb", t_max=250, use_tensorboard=True)
    first = train(cfg, make_env=fake_make_env, plots=False, stop_after_episodes=17)  # 85 steps: between log points
    assert first.reason == "signal" and rows(Path(cfg.out))[-1]["final"]  # a final row at 85, dropped on resume
    assert 85 in [s for s, _ in scalars(Path(cfg.out))[scalar_tag("return_mean")]]
    train(resolve(from_dict({"t_max": 250}, cfg)), resume=True, make_env=fake_make_env, plots=False)
    check_matches(Path(cfg.out))
    assert 85 not in [s for s, _ in scalars(Path(cfg.out))[scalar_tag("return_mean")]]  # purged with the final row
    assert {scalar_tag("test_return_mean"), scalar_tag("steps_per_s"), scalar_tag("loss")} <= set(scalars(Path(cfg.out)))


def test_tensorboard_flag_names_and_resume_override(tmp_path):
    cfg, _ = build_config(["--tensorboard", "--out", str(tmp_path / "a")])
    assert cfg.use_tensorboard is True
    cfg, _ = build_config(["--no-use-tensorboard", "--out", str(tmp_path / "b")])
    assert cfg.use_tensorboard is False
    run = tiny_cfg(tmp_path, "plain", t_max=100)
    train(run, make_env=fake_make_env, plots=False)
    resumed, is_resume = build_config(["--resume", run.out, "--t-max", "150", "--tensorboard"])
    assert is_resume and resumed.use_tensorboard  # may be switched on for a resumed run
    train(resumed, resume=True, make_env=fake_make_env, plots=False)
    steps = [s for s, _ in scalars(Path(run.out))[scalar_tag("return_mean")]]
    assert steps == [150]  # the rows from the resume on


def test_resume_from_a_checkpoint_written_before_any_row_purges_what_followed(tmp_path):
    """The stopped process logged rows after a checkpoint that kept none of them: the resumed run
    purges from the checkpoint's t_env, so no step appears twice."""
    cfg = tiny_cfg(tmp_path, "early", t_max=150, use_tensorboard=True)
    out = Path(cfg.out)
    train(cfg, make_env=fake_make_env, plots=False, stop_after_episodes=3)  # 15 steps: before the first row at 50
    early = (out / "checkpoint.pt").read_bytes()
    assert [r["final"] for r in rows(out)] == [True]  # only the final row, which a resume drops
    train(resolve(from_dict({"t_max": 150}, cfg)), resume=True, make_env=fake_make_env, plots=False,
          stop_after_episodes=14)  # on to 85: rows at 50 and a final one at 85 reach the event file
    assert {50, 85} <= {s for s, _ in scalars(out)[scalar_tag("return_mean")]}
    (out / "checkpoint.pt").write_bytes(early)  # as if the process had died right after them, its checkpoint at 15
    train(resolve(from_dict({"t_max": 150}, cfg)), resume=True, make_env=fake_make_env, plots=False)
    check_matches(out)  # every step once, equal to the rows kept and rewritten
    assert [s for s, _ in scalars(out)[scalar_tag("return_mean")]] == [r["t_env"] for r in rows(out)]
