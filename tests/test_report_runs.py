"""res-report on what a directory holds: which runs are one task, the episode limit the text names,
runs without metrics, nothing to report, and each run's starts and resumes.

Every run here is hand-built (config.json + metrics.jsonl), with numbers chosen so that the
expected text is computed by hand in the test.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import matplotlib  # noqa: F401  (required: part of the train extra)

from res_core.app.report import collect, groups, res_report_main

PURSUIT = "pettingzoo.sisl.pursuit_v6"
STEPS = (1000, 2000, 3000, 4000)


def make_run(root: Path, name: str, config: dict, returns=None, steps=STEPS, meta: dict | None = None) -> Path:
    """A run directory: config.json (t_max 4000, gamma 0.99 unless ``config`` says otherwise) and
    one metrics row per step, its greedy test return ``returns[i]`` (default 1, 2, 3, 4)."""
    d = root / name
    d.mkdir(parents=True)
    cfg = {"t_max": 4000, "gamma": 0.99, "target_update_interval": 200, "seed": 0, **config,
           "_meta": meta or {"versions": {"python": "3"}}}
    (d / "config.json").write_text(json.dumps(cfg))
    returns = returns or [float(i + 1) for i in range(len(steps))]
    rows = [{"t_env": t, "episode": t // 100, "test_t_env": t, "test_return_mean": r, "return_mean": r,
             "q_estimate": 2.0 * r, "true_return": r, "bias": r, "normalized_bias": 1.0} for t, r in zip(steps, returns)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    return d


def pettingzoo(algo: str, seed: int, **settings) -> dict:
    return {"env": PURSUIT, "env_suite": "pettingzoo", "algo": algo, "seed": seed, "env_kwargs": "{}",
            "team_reward": "sum", "episode_limit": None, "true_value_horizon": 0, **settings}


def report_text(*paths: Path, out: Path) -> str:
    assert res_report_main([*map(str, paths), "--out", str(out)]) == 0
    return (out / "REPORT.md").read_text()


# --------------------------------------------------------------------------- a pettingzoo task
def test_pettingzoo_runs_with_other_env_settings_are_other_tasks(tmp_path):
    """RES-QMIX at rew_scale 100 and QMIX at rew_scale 1 are two tasks: no difference of their
    returns is reported. env_kwargs spelled with other spacing or key order are the same task;
    team_reward and episode_limit split a task too."""
    root = tmp_path / "runs"
    for seed in (0, 1):
        make_run(root, f"res-s{seed}", pettingzoo("res_qmix", seed, env_kwargs='{"rew_scale": 100, "max_cycles": 50}'),
                 returns=[100.0 * (seed + 1)] * 4)
        make_run(root, f"qmix-s{seed}", pettingzoo("qmix", seed, env_kwargs='{"max_cycles":50,"rew_scale":1}'),
                 returns=[1.0 * (seed + 1)] * 4)
    col = collect([root])
    g = groups(col.runs)
    big, small = (f'{PURSUIT}[env_kwargs={{"max_cycles": 50, "rew_scale": {s}}}]' for s in (100, 1))
    assert sorted(g) == sorted([big, small])
    assert list(g[big]) == ["res_qmix"] and list(g[small]) == ["qmix"]
    assert [r.seed for r in g[small]["qmix"]] == [0, 1]
    text = report_text(root, out=tmp_path / "rep")
    assert "minus QMIX" not in text  # the two reward scales are never compared
    assert f"| {big.replace(PURSUIT, PURSUIT + ' ')} | RES-QMIX | 2 | 4000 | 150.00 ± " in text
    # the same kwargs in another spelling, and another team_reward / episode_limit
    root2 = tmp_path / "runs2"
    make_run(root2, "a", pettingzoo("qmix", 0, env_kwargs='{"max_cycles": 50, "rew_scale": 1}'))
    make_run(root2, "b", pettingzoo("qmix", 1, env_kwargs='{"rew_scale":1,  "max_cycles":50}'))
    make_run(root2, "c", pettingzoo("qmix", 2, env_kwargs='{"max_cycles": 50, "rew_scale": 1}', team_reward="mean"))
    make_run(root2, "d", pettingzoo("qmix", 3, env_kwargs='{"max_cycles": 50, "rew_scale": 1}', episode_limit=20))
    tasks = {r.seed: r.task for r in collect([root2]).runs}
    assert tasks[0] == tasks[1] == f'{PURSUIT}[episode_limit=null, team_reward="sum"]'
    assert tasks[2] == f'{PURSUIT}[episode_limit=null, team_reward="mean"]'
    assert tasks[3] == f'{PURSUIT}[episode_limit=20, team_reward="sum"]'


def test_particle_runs_stay_one_task_per_env(tmp_path):
    """Outside the pettingzoo suite a task is its env, whatever the runs' settings."""
    make_run(tmp_path, "a", {"env": "predator_prey", "env_suite": "paper", "algo": "qmix", "seed": 0, "res_beta": 1.0})
    make_run(tmp_path, "b", {"env": "predator_prey", "env_suite": "paper", "algo": "qmix", "seed": 1, "res_beta": 2.0})
    col = collect([tmp_path])
    assert [r.task for r in col.runs] == ["predator_prey", "predator_prey"]
    assert sorted(r.arm for r in col.runs) == ["qmix[res_beta=1.0]", "qmix[res_beta=2.0]"]


# --------------------------------------------------------------------------- the episode limit in the text
def brute_cut_steps(gamma: float, limit: int) -> float:
    """The mean over the T steps t of an episode of sum_{k < T - t} gamma^k, summed term by term."""
    return sum(sum(gamma ** k for k in range(limit - t)) for t in range(limit)) / limit


def test_cut_return_steps_by_brute_force():
    from res_core.app.report.markdown import cut_return_steps

    for gamma, limit in ((0.99, 25), (0.99, 100), (0.9, 7), (1.0, 5), (0.5, 1)):
        assert cut_return_steps(gamma, limit) == pytest.approx(brute_cut_steps(gamma, limit), rel=1e-12)
    assert f"{brute_cut_steps(0.99, 25):.3g}" == "12"


def baselines(text: str) -> str:
    return text.split("## Two baselines: which bias is which")[1].split("## Final values")[0]


def test_report_text_uses_the_runs_own_episode_limit(tmp_path):
    """pettingzoo runs cut at max_cycles 100 with gamma 0.9: the text says 100 steps, 1/(1-0.9) = 10
    and the cut-return factor computed by hand, never the particle suites' 25 steps and 12·r̄."""
    for seed in (0, 1):
        make_run(tmp_path / "runs", f"s{seed}", pettingzoo("qmix", seed, env_kwargs='{"max_cycles": 100}', gamma=0.9))
    text = report_text(tmp_path / "runs", out=tmp_path / "rep")
    expl = baselines(text)
    assert "cut off at the 100-step time limit" in expl
    assert f"r̄/(1−γ) = 10·r̄ while the cut return averages about {brute_cut_steps(0.9, 100):.3g}·r̄" in expl
    assert "with γ = 0.9 and" in expl and "restarts every 100 steps" in expl
    assert "25-step" not in text and "25 steps" not in text and "12·r̄" not in text and "100·r̄" not in text
    assert "true return cut at the 100-step limit" in text and "up to the 100-step limit" in text


def test_report_text_names_each_limit_and_an_unrecorded_one(tmp_path):
    """A paper-suite task (T = 25) beside a pettingzoo one whose limit its env reported in
    config.json's record (60), and one whose limit config.json does not hold: each named."""
    root = tmp_path / "runs"
    make_run(root, "pp", {"env": "predator_prey", "env_suite": "paper", "algo": "qmix", "true_value_horizon": 458})
    make_run(root, "pz", pettingzoo("qmix", 0), meta={"env": {"info": {"episode_limit": 60, "n_agents": 8}}})
    make_run(root, "kaz", {**pettingzoo("qmix", 0), "env": "pettingzoo.butterfly.knights_archers_zombies_v10"})
    runs = {r.env: r for r in collect([root]).runs}
    assert runs["predator_prey"].episode_limit == 25 and runs[PURSUIT].episode_limit == 60
    assert runs["pettingzoo.butterfly.knights_archers_zombies_v10"].episode_limit is None
    expl = baselines(report_text(root, out=tmp_path / "rep"))
    assert ("cut off at the episode's time limit (25 steps on predator-prey; 60 steps on pettingzoo.sisl.pursuit_v6; "
            "the env's own default, which config.json does not record, on pettingzoo.butterfly.knights_archers_zombies_v10)") in expl
    assert (f"(γ = 0.99, T not recorded: 100·r̄; γ = 0.99, T = 25: 100·r̄ and {brute_cut_steps(0.99, 25):.3g}·r̄; "
            f"γ = 0.99, T = 60: 100·r̄ and {brute_cut_steps(0.99, 60):.3g}·r̄)") in expl
    assert "restarts every 25 steps" in expl  # the one run that continues past its limit


# --------------------------------------------------------------------------- runs without data, nothing to report
def test_a_run_without_metrics_is_listed(tmp_path, capsys):
    """A run directory with config.json and an empty (or no) metrics.jsonl, given beside one with
    metrics, is listed as missing; so is one whose config.json is not a JSON object."""
    good = make_run(tmp_path, "good", {"env": "world", "algo": "qmix"})
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.json").write_text(json.dumps({"env": "world", "algo": "res_qmix", "seed": 3, "t_max": 4000}))
    (empty / "metrics.jsonl").write_text("")
    never = tmp_path / "never"
    never.mkdir()
    (never / "config.json").write_text(json.dumps({"env": "world", "algo": "qmix", "seed": 4, "t_max": 4000}))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("[1, 2]")
    assert res_report_main([str(good), str(empty), str(never), str(broken), "--out", str(tmp_path / "rep")]) == 0
    assert "res-report: 1 runs, 3 missing;" in capsys.readouterr().out
    text = (tmp_path / "rep" / "REPORT.md").read_text()
    assert "**Missing runs (3)**" in text and "All expected runs are present and finished" not in text
    assert "- world / res_qmix / seed 3: no metrics yet (config.json but no metrics row)" in text
    assert "- world / qmix / seed 4: no metrics yet (config.json but no metrics row)" in text
    assert "- ? / ? / seed ?: config.json unreadable (not a JSON object)" in text


def test_nothing_to_report_exits_2_and_writes_nothing(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert res_report_main([str(empty)]) == 2
    err = capsys.readouterr().err
    assert err == f"res-report: no run directories (config.json) in {empty}\n"
    assert os.listdir(empty) == []
    # a sweep none of whose runs has logged a row: the same, naming what it found
    sweep = tmp_path / "sweep"
    (sweep / "a").mkdir(parents=True)
    (sweep / "a" / "config.json").write_text(json.dumps({"env": "world", "algo": "qmix", "seed": 0, "t_max": 10}))
    (sweep / "sweep.json").write_text(json.dumps({"runs": [{"dir": "a", "env": "world", "algo": "qmix", "seed": 0},
                                                           {"dir": "b", "env": "world", "algo": "qmix", "seed": 1}]}))
    before = sorted(p.name for p in sweep.rglob("*"))
    assert res_report_main([str(sweep), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"res-report: no run in {sweep} has a metrics row (")
    assert "b: run directory not found" in err and "a: no metrics yet" in err
    assert sorted(p.name for p in sweep.rglob("*")) == before and not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- starts and resumes
def entry(commit: str, t_env, dirty: bool = False) -> dict:
    return {"res_core": "0.1.0", "commit": commit, "dirty": dirty, "t_env": t_env, "time": "2026-12-22T11:16:27+0000"}


A, B = "a" * 40, "b" * 40


def test_run_segments_by_hand():
    from res_core.app.provenance import Segment, run_segments

    meta = {"code_history": [entry(A, 0), entry(A, 1500), entry(B, 3000, dirty=True)]}
    assert run_segments(meta, 4000) == [Segment(0, 1500, A[:12]), Segment(1500, 3000, A[:12]),
                                        Segment(3000, 4000, B[:12] + " (dirty)")]
    assert run_segments({"versions": {}}, 4000) is None and run_segments(None, 10) is None
    # an entry without t_env starts where the one before did; a wheel's commit is unrecorded
    assert run_segments({"code_history": [entry(A, 0), {"commit": None}]}, 50) == [Segment(0, 0, A[:12]),
                                                                                  Segment(0, 50, "unrecorded")]


def test_report_lists_every_resume(tmp_path):
    """A run resumed twice (at 1500 on commit A, at 3000 on a dirty B), one never resumed, one from
    before starts were recorded: each is listed with its segments and commits."""
    root = tmp_path / "runs"
    make_run(root, "twice", {"env": "world", "algo": "qmix", "seed": 0},
             meta={"code_history": [entry(A, 0), entry(A, 1500), entry(B, 3000, dirty=True)]})
    make_run(root, "once", {"env": "world", "algo": "qmix", "seed": 1}, meta={"code_history": [entry(A, 0)]})
    make_run(root, "old", {"env": "world", "algo": "qmix", "seed": 2})
    text = report_text(root, out=tmp_path / "rep")
    section = text.split("## Starts and resumes")[1].split("\n## ")[0]
    assert "1 of 3 runs were resumed." in section
    assert (f"- world / qmix / seed 0: resumed at t_env 1500, 3000; segments 0–1500 on `{A[:12]}`, "
            f"1500–3000 on `{A[:12]}`, 3000–4000 on `{B[:12]} (dirty)`.") in section
    assert f"- 1 run in one segment from t_env 0, never resumed, on `{A[:12]}`: world / qmix / seed 1." in section
    assert "- Not recorded (written before res-train recorded its starts and resumes): world / qmix seed 2." in section


def test_committed_budget_stage_lists_its_resumes():
    """The committed 1M stage of the budget runs: QMIX seed 0 resumed at 490k and seed 1 at 179.6k."""
    from res_core.app.report.markdown import _resumes_section

    stage = Path(__file__).resolve().parents[1] / "docs/results/paper/budget/stage_1M/sweep"
    section = "\n".join(_resumes_section(collect([stage])))
    assert "2 of 6 runs were resumed." in section
    assert "- predator_prey / qmix / seed 0: resumed at t_env 490000; segments 0–490000, 490000–1000000, all on `972aed3b6d7d`." in section
    assert "- predator_prey / qmix / seed 1: resumed at t_env 179600; segments 0–179600, 179600–1000000, all on `972aed3b6d7d`." in section
    assert "- 4 runs in one segment from t_env 0, never resumed, on `972aed3b6d7d`." in section


# --------------------------------------------------------------------------- the Claims list
T975_2 = 4.302652729749464  # t(0.975, 2), tabulated


def test_interval_side_and_claim_rows_by_hand():
    from res_core.app.report import interval_side
    from res_core.app.report.claims import every_pair, one_arm, pair

    assert [interval_side(*x) for x in ((3.0, 2.0), (-3.0, 2.0), (1.0, 2.0), (2.0, 2.0), (1.0, float("nan")))] == \
        [1, -1, 0, 0, None]
    # [1, 2, 6]: mean 3, s^2 = 7, h = t(0.975, 2) sqrt(7 / 3) = 6.57: contains 0
    assert one_arm("bias", "QMIX", "2nd half", {0: 1.0, 1: 2.0, 2: 6.0}) == \
        "| bias | QMIX | 2nd half | +3.00 ± 6.57 (n=3) | contains 0, not distinguishable | s0: +1.00, s1: +2.00, s2: +6.00 |"
    # [10, 11, 12]: mean 11, s = 1, h = 4.303 / sqrt(3) = 2.48: above 0
    assert one_arm("bias", "QMIX", "w", {0: 10.0, 1: 11.0, 2: 12.0}).split(" | ")[3:5] == \
        [f"+11.00 ± {T975_2 / 3 ** 0.5:.2f} (n=3)", "above 0"]
    assert one_arm("bias", "QMIX", "w", {0: -4.0}).split(" | ")[3:5] == ["-4.00 (n=1)", "one seed, no interval"]
    # Welch [0, 2] - [15, 17]: va = vb = 1, df = 2, h = t(0.975, 2) sqrt(2) = 6.09
    half = T975_2 * 2 ** 0.5
    assert pair("return", "RES-QMIX", "QMIX", "final", {0: 0.0, 1: 2.0}, {0: 15.0, 1: 17.0}) == \
        f"| return | RES-QMIX − QMIX | final | -15.00 ± {half:.2f} | distinguishable (RES-QMIX lower) | s0: -15.00, s1: -15.00 |"
    assert pair("return", "A", "B", "final", {0: 0.0, 1: 2.0}, {0: 5.0, 1: 7.0}).split(" | ")[3:5] == \
        [f"-5.00 ± {half:.2f}", "not distinguishable"]
    rows = every_pair("return", "final", {"QMIX": {0: 1.0, 1: 2.0}, "RE-QMIX": {0: 2.0, 1: 4.0}, "RES-QMIX": {0: 3.0, 1: 3.0}})
    assert [r.split(" | ")[1] for r in rows] == ["RE-QMIX − QMIX", "RES-QMIX − QMIX", "RES-QMIX − RE-QMIX"]


def test_report_claims_list_holds_the_tables_numbers(tmp_path):
    """RES-QMIX's greedy test return is 10 + seed + t/1000, QMIX's seed + t/1000 (seeds 0, 1, 2):
    the difference is +10 at every window with per-seed +10; RES-QMIX's bias is 5 + seed (above 0),
    QMIX's seed - 1 (contains 0), their difference +6 (distinguishable)."""
    root = tmp_path / "runs"
    for seed in (0, 1, 2):
        for algo, base, bias in (("res_qmix", 10.0, 5.0 + seed), ("qmix", 0.0, seed - 1.0)):
            d = make_run(root, f"{algo}-s{seed}", {"env": "world", "algo": algo, "seed": seed},
                         returns=[base + seed + t / 1000 for t in STEPS])
            rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
            (d / "metrics.jsonl").write_text("".join(json.dumps({**r, "bias": bias}) + "\n" for r in rows))
    text = report_text(root, out=tmp_path / "rep")
    claims = text.split("## Claims")[1].split("\n## ")[0]
    assert "### world" in claims
    seeds = "s0: +10.00, s1: +10.00, s2: +10.00"
    # equal spreads: the Welch half-width of a constant difference is t(df) * sqrt(2 * var / 3) > 0,
    # var = 1 (seed spread): df = 4
    half = 2.7764451051977987 * (2 / 3) ** 0.5
    assert (f"| greedy test return | RES-QMIX − QMIX | last test round | +10.00 ± {half:.2f} | "
            f"distinguishable (RES-QMIX higher) | {seeds} |") in claims
    assert f"| greedy test return | RES-QMIX − QMIX | 2nd half (t_env ≥ t_max/2) | +10.00 ± {half:.2f} |" in claims
    assert (f"| bias vs the cut return (Q_tot − true_return) | RES-QMIX | 2nd half (t_env ≥ t_max/2) | "
            f"+6.00 ± {T975_2 / 3 ** 0.5:.2f} (n=3) | above 0 | s0: +5.00, s1: +6.00, s2: +7.00 |") in claims
    assert (f"| bias vs the cut return (Q_tot − true_return) | QMIX | last test round | "
            f"+0.00 ± {T975_2 / 3 ** 0.5:.2f} (n=3) | contains 0, not distinguishable |") in claims
    assert (f"| bias vs the cut return (Q_tot − true_return) | RES-QMIX − QMIX | 2nd half (t_env ≥ t_max/2) | "
            f"+6.00 ± {half:.2f} | distinguishable (RES-QMIX higher) | s0: +6.00, s1: +6.00, s2: +6.00 |") in claims
    assert "bias vs the continued value" not in claims  # no run measured true_value
    # the prose claims state the same difference
    assert f"RES-QMIX greedy test return minus QMIX's: final 10.00 ± {half:.2f} (RES-QMIX higher, interval excludes 0)" in text
