"""res-report on hand-made run directories whose means and confidence intervals are known in closed form.

The metrics are linear in t_env and in the seed, so every expected number below is computed here by
hand (Student-t quantiles are the tabulated constants, not res_core.app.report's own t_quantile).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import matplotlib  # noqa: F401  (required: part of the train extra)

from res_core.app import report  # noqa: E402
from res_core.app.report import collect, curve, final_table, normalized_return_curves, res_report_main, t_quantile  # noqa: E402

T975 = {1: 12.706204736174698, 2: 4.302652729749464, 3: 3.182446305284263, 4: 2.7764451051977987}
T_MAX = 4000
BASE = {("predator_prey", "qmix"): 0.0, ("predator_prey", "res_qmix"): 10.0,
        ("world", "qmix"): 5.0, ("world", "res_qmix"): 1.0}
STEPS = [1000, 2000, 3000, 4000]
# Exceptions to the regular grid: an incomplete run, a run logged at other steps, a missing run.
SHORT = ("predator_prey", "qmix", 2)  # stops at 3000
OFFGRID = ("predator_prey", "res_qmix", 1)  # logged at 1000, 2500, 4000
MISSING = ("world", "res_qmix", 2)


def ret(env, algo, seed, t):
    """The hand-made test return of a run at step t."""
    return BASE[(env, algo)] + seed + t / 1000.0


def make_run(root: Path, env: str, algo: str, seed: int) -> Path:
    d = root / f"{env}-{algo}-s{seed}"
    d.mkdir(parents=True)
    steps = STEPS
    if (env, algo, seed) == SHORT:
        steps = [1000, 2000, 3000]
    if (env, algo, seed) == OFFGRID:
        steps = [1000, 2500, 4000]
    cfg = {"env": env, "algo": algo, "seed": seed, "t_max": T_MAX, "lr": 5e-4, "gamma": 0.99,
           "res_lambda": 0.05 if algo.startswith("res") else 0.0, "out": str(d),
           "_meta": {"versions": {"python": "3", "torch": "2"}, "torch_threads": 1}}
    (d / "config.json").write_text(json.dumps(cfg))
    rows = []
    for t in steps:
        q, true = 10.0 + 2 * seed, 4.0 + seed  # bias 6 + seed, normalized (6 + seed) / (4 + seed)
        rows.append({"t_env": t, "episode": t // 25, "return_mean": 0.5 * ret(env, algo, seed, t), "test_return_mean": ret(env, algo, seed, t),
                     "q_estimate": q, "true_return": true, "bias": q - true, "normalized_bias": (q - true) / abs(true),
                     "test_t_env": t, "loss": 1.0, "td_error_abs": 0.5, "epsilon": 0.05, "steps_per_s": 100.0,
                     "update_ms": 5.0, "final": False})
    if (env, algo, seed) == ("world", "qmix", 0):
        # A final line repeating the last test round (same test_t_env): must not count twice.
        rows.append({**rows[-1], "t_env": 4000, "final": True})
    text = "".join(json.dumps(r) + "\n" for r in rows)
    if (env, algo, seed) == ("world", "qmix", 1):
        text += '{"t_env": 41'  # a torn last line of a killed run: ignored
    (d / "metrics.jsonl").write_text(text)
    return d


@pytest.fixture()
def sweep_dir(tmp_path) -> Path:
    root = tmp_path / "sweep"
    root.mkdir()
    runs = []
    for env in ("predator_prey", "world"):
        for algo in ("qmix", "res_qmix"):
            for seed in (0, 1, 2):
                runs.append({"env": env, "algo": algo, "seed": seed, "dir": f"{env}-{algo}-s{seed}", "t_max": T_MAX})
                if (env, algo, seed) != MISSING:
                    make_run(root, env, algo, seed)
    (root / "sweep.json").write_text(json.dumps({"envs": ["predator_prey", "world"], "algos": ["qmix", "res_qmix"],
                                                 "seeds": [0, 1, 2], "t_max": T_MAX, "runs": runs}))
    return root


def ci(values):
    v = np.asarray(values, float)
    n = v.size
    return v.mean(), T975[n - 1] * v.std(ddof=1) / math.sqrt(n)


def test_t_quantile_matches_tables():
    for df, q in T975.items():
        assert t_quantile(0.975, df) == pytest.approx(q, rel=1e-10)
    assert t_quantile(0.995, 10) == pytest.approx(3.169272672616, rel=1e-9)
    assert t_quantile(0.025, 3) == pytest.approx(-T975[3], rel=1e-10)


def test_collect_lists_missing_and_incomplete(sweep_dir):
    col = collect([sweep_dir])
    assert len(col.runs) == 11
    assert [(m["env"], m["algo"], m["seed"]) for m in col.missing] == [MISSING]
    incomplete = [(r.env, r.algo, r.seed) for r in col.runs if not r.finished]
    assert incomplete == [SHORT]
    w = next(r for r in col.runs if (r.env, r.algo, r.seed) == ("world", "qmix", 0))
    x, y = w.series("test_return_mean")
    assert list(x) == STEPS  # the repeated final test round is counted once


def test_curves_aligned_on_t_env_with_known_means_and_intervals(sweep_dir):
    col = collect([sweep_dir])
    g = report.groups(col.runs)
    # predator_prey / qmix: seed 2 stops at 3000, so 4000 has two seeds.
    c = curve(g["predator_prey"]["qmix"], "test_return_mean")
    assert list(c.x) == [1000, 2000, 3000, 4000]
    for j, t in enumerate([1000, 2000, 3000]):
        m, h = ci([ret("predator_prey", "qmix", s, t) for s in (0, 1, 2)])
        assert c.n[j] == 3 and c.mean[j] == pytest.approx(m) and c.half[j] == pytest.approx(h)
    m, h = ci([ret("predator_prey", "qmix", s, 4000) for s in (0, 1)])
    assert c.n[3] == 2 and c.mean[3] == pytest.approx(4.5) and c.half[3] == pytest.approx(h)
    assert h == pytest.approx(12.706204736174698 * math.sqrt(0.5) / math.sqrt(2))
    # predator_prey / res_qmix: seed 1 logged at 1000, 2500, 4000. The grid is the union; the others
    # are interpolated at 2500 and seed 1 at 2000 and 3000 (exact here: the metric is linear in t).
    c = curve(g["predator_prey"]["res_qmix"], "test_return_mean")
    assert list(c.x) == [1000, 2000, 2500, 3000, 4000]
    for j, t in enumerate(c.x):
        m, h = ci([ret("predator_prey", "res_qmix", s, t) for s in (0, 1, 2)])
        assert c.n[j] == 3 and c.mean[j] == pytest.approx(m) and c.half[j] == pytest.approx(h)
    assert c.mean[2] == pytest.approx(13.5) and c.half[2] == pytest.approx(T975[2] / math.sqrt(3))
    # bias: 6 + seed at every step -> 7 +- t(0.975, 2) / sqrt(3)
    c = curve(g["world"]["qmix"], "bias")
    assert np.allclose(c.mean, 7.0) and np.allclose(c.half, T975[2] / math.sqrt(3))


def test_final_table(sweep_dir):
    rows = {(r["env"], r["algo"]): r for r in final_table(collect([sweep_dir]), 0.95)}
    m, h, n = rows[("predator_prey", "qmix")]["test_return_mean"]
    em, eh = ci([4.0, 5.0, 5.0])  # last test rounds: seed 0 at 4000, seed 1 at 4000, seed 2 at 3000
    assert (n, m, h) == (3, pytest.approx(em), pytest.approx(eh))
    m, h, n = rows[("world", "res_qmix")]["test_return_mean"]
    em, eh = ci([5.0, 6.0])  # seeds 0 and 1 only (seed 2 missing)
    assert (n, m, h) == (2, pytest.approx(em), pytest.approx(eh))
    for key in rows:
        m, h, n = rows[key]["bias"]
        assert m == pytest.approx(7.0 if n == 3 else 6.5)
    # second half of training (t_env >= 2000): mean per run, then the interval over seeds
    m, h, n = rows[("predator_prey", "qmix")]["test_return_mean_2nd_half"]
    em, eh = ci([np.mean([2, 3, 4]), np.mean([3, 4, 5]), np.mean([4, 5])])
    assert m == pytest.approx(em) and h == pytest.approx(eh)
    # normalized bias over the second half: per run (mean estimate - mean true) / |mean true|
    m, h, n = rows[("world", "qmix")]["normalized_bias_2nd_half"]
    em, eh = ci([(6 + s) / (4 + s) for s in (0, 1, 2)])
    assert m == pytest.approx(em) and h == pytest.approx(eh)


def test_normalized_return_across_tasks(sweep_dir):
    grid, curves, bounds = normalized_return_curves(collect([sweep_dir]).runs)
    # predator_prey: min of the methods' mean curves = QMIX at 1000 (1 + 1), max = RES-QMIX at 4000 (11 + 4)
    assert bounds["predator_prey"] == pytest.approx((2.0, 15.0))
    # world: min = RES-QMIX (seeds 0, 1) at 1000 = 1 + 0.5 + 1, max = QMIX at 4000 = 5 + 1 + 4
    assert bounds["world"] == pytest.approx((2.5, 10.0))
    j = list(grid).index(2000)
    pp = [(ret("predator_prey", "qmix", s, 2000) - 2.0) / 13.0 for s in (0, 1, 2)]
    wo = [(ret("world", "qmix", s, 2000) - 2.5) / 7.5 for s in (0, 1, 2)]
    mean = (np.mean(pp) + np.mean(wo)) / 2
    half = T975[2] * math.sqrt(np.var(pp, ddof=1) / 3 + np.var(wo, ddof=1) / 3) / 2
    assert curves["qmix"].mean[j] == pytest.approx(mean)
    assert curves["qmix"].half[j] == pytest.approx(half)
    # RES-QMIX in world has 2 seeds: df = min(n_k) - 1 = 1
    pp = [(ret("predator_prey", "res_qmix", s, 2000) - 2.0) / 13.0 for s in (0, 1, 2)]
    wo = [(ret("world", "res_qmix", s, 2000) - 2.5) / 7.5 for s in (0, 1)]
    half = T975[1] * math.sqrt(np.var(pp, ddof=1) / 3 + np.var(wo, ddof=1) / 2) / 2
    assert curves["res_qmix"].mean[j] == pytest.approx((np.mean(pp) + np.mean(wo)) / 2)
    assert curves["res_qmix"].half[j] == pytest.approx(half)


@pytest.mark.slow
def test_report_names_the_commits_of_every_start_and_resume(sweep_dir):
    history = {0: [{"commit": "1" * 40, "dirty": False}], 1: [{"commit": "1" * 40, "dirty": False}, {"commit": "2" * 40, "dirty": True}]}
    for d in sweep_dir.glob("*-s[01]"):
        cfg = json.loads((d / "config.json").read_text())
        cfg["_meta"]["code_history"] = history[cfg["seed"]]
        (d / "config.json").write_text(json.dumps(cfg))
    assert res_report_main([str(sweep_dir)]) == 0
    text = (sweep_dir / "REPORT.md").read_text()
    assert f"commit(s) `{'1' * 12}`, `{'2' * 12} (dirty)`, `unrecorded` (every start" in text


def test_res_report_writes_report_and_figures(sweep_dir, capsys):
    assert res_report_main([str(sweep_dir), "--log-scale"]) == 0
    text = (sweep_dir / "REPORT.md").read_text()
    assert "Missing runs (1)" in text and "world / res_qmix / seed 2" in text
    assert "Incomplete runs (1)" in text and "predator_prey / qmix / seed 2: t_env 3000 of 4000" in text
    # the hand-made configs predate provenance: their code is unrecorded
    assert "Code: the runs came from res_core commit(s) `unrecorded`" in text
    m, h = ci([4.0, 5.0, 5.0])
    assert f"| predator-prey | QMIX | 3 | 3000-4000 | {m:.2f} ± {h:.2f} |" in text
    assert f"| world | RES-QMIX | 2 | 4000 | {5.5:.2f} ± {ci([5.0, 6.0])[1]:.2f} |" in text
    # the training return (half the test return here) next to it, from the last log row
    mt, ht = ci([2.0, 2.5, 2.5])
    assert f"| predator-prey | QMIX | 3 | 3000-4000 | {m:.2f} ± {h:.2f} | {mt:.2f} ± {ht:.2f} |" in text
    for name in ("learning_curves", "training_curves", "value_estimates", "value_estimates_log", "normalized_bias",
                 "normalized_returns", "ablation"):
        png = sweep_dir / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"(figures/{name}.png)" in text
    assert "The paper's claims" in text
    # predator_prey: RES-QMIX returns 10 above QMIX's with small spread; equal biases
    claims = text.split("The paper's claims")[1].split("## Figures")[0]
    pp = claims.split("**world**")[0]
    assert "RES-QMIX greedy test return minus QMIX's: final" in pp
    assert "RES-QMIX training return (ε-greedy) minus QMIX's: final" in pp
    # final and 2nd half, test and training return
    assert pp.count("(RES-QMIX higher, interval excludes 0)") == 4
    assert "RES-QMIX bias minus QMIX bias, vs the cut return (2nd half): " in pp and "not distinguishable" in pp.split("bias minus")[1].split("\n")[0]
    assert "QMIX (3 seeds): bias vs the cut return (estimate - true return) over the 2nd half of training 7.00 ± 2.48, overestimation" in pp


def test_smoothing_is_a_centred_moving_average():
    y = np.array([0.0, 3.0, 6.0, 0.0, 9.0])
    assert np.allclose(report.smooth_series(y, 3), [1.5, 3.0, 3.0, 5.0, 4.5])
    assert np.allclose(report.smooth_series(y, 1), y)


def test_res_report_on_run_dirs_with_notes(sweep_dir, tmp_path):
    notes = tmp_path / "notes.md"
    notes.write_text("## What it shows\n\nHand-written findings.\n")
    runs = [str(sweep_dir / "predator_prey-qmix-s0"), str(sweep_dir / "predator_prey-res_qmix-s0")]
    out = tmp_path / "rep"
    assert res_report_main(runs + ["--out", str(out), "--notes", str(notes), "--title", "Two runs", "--smooth", "3"]) == 0
    text = (out / "REPORT.md").read_text()
    assert text.startswith("# Two runs") and "Hand-written findings." in text
    assert "Missing runs" not in text and "All expected runs are present and finished." in text
    assert "moving average over 3 logged points" in text
    assert (out / "figures" / "ablation.png").exists()
    assert res_report_main([str(tmp_path / "nope")]) == 2


# --------------------------------------------------------------------------- other confidence levels
def t_closed_form(p: float, df: int) -> float:
    """Student-t quantiles in closed form: df = 1 is the Cauchy, tan(pi (p - 1/2)); df = 2 has the CDF
    1/2 + t / (2 sqrt(2 + t^2)), whose inverse is (2p - 1) / sqrt(2 p (1 - p))."""
    if df == 1:
        return math.tan(math.pi * (p - 0.5))
    if df == 2:
        return (2 * p - 1) / math.sqrt(2 * p * (1 - p))
    raise ValueError(df)


# Printed tables (e.g. NIST/SEMATECH e-Handbook 1.3.6.7.2), upper-tail quantiles for n = 2, 3 seeds.
T_TABLE = {(0.95, 1): 6.314, (0.95, 2): 2.920, (0.975, 1): 12.706, (0.975, 2): 4.303,
           (0.995, 1): 63.657, (0.995, 2): 9.925, (0.90, 1): 3.078, (0.90, 2): 1.886}


def test_t_quantiles_for_two_and_three_seeds_match_tables_and_closed_forms():
    for (p, df), table in T_TABLE.items():
        exact = t_closed_form(p, df)
        assert exact == pytest.approx(table, abs=5e-4)  # the closed form agrees with the printed table
        assert t_quantile(p, df) == pytest.approx(exact, rel=1e-12)
        assert t_quantile(1 - p, df) == pytest.approx(-exact, rel=1e-12)
    for bad_p in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="p must be in"):
            t_quantile(bad_p, 3)
    with pytest.raises(ValueError, match="df must be > 0"):
        t_quantile(0.9, 0)


def test_mean_ci_and_welch_at_other_levels_hand_computed():
    # n = 2: [1, 3]: mean 2, s = sqrt(2): half = t(0.95, 1) sqrt(2) / sqrt(2) = tan(0.45 pi)
    m, h, n = report.mean_ci([1.0, 3.0], 0.90)
    assert (m, n) == (2.0, 2) and h == pytest.approx(math.tan(0.45 * math.pi), rel=1e-12)
    # n = 3: [1, 2, 6]: mean 3, s^2 = (4 + 1 + 9) / 2 = 7: half = t(0.95, 2) sqrt(7 / 3)
    m, h, n = report.mean_ci([1.0, 2.0, 6.0, float("nan"), None], 0.90)
    assert (m, n) == (3.0, 3) and h == pytest.approx(0.9 / math.sqrt(0.095) * math.sqrt(7 / 3), rel=1e-12)
    # at 99%: t(0.995, 2) = 0.99 / sqrt(2 * 0.995 * 0.005)
    assert report.mean_ci([1.0, 2.0, 6.0], 0.99)[1] == pytest.approx(0.99 / math.sqrt(0.00995) * math.sqrt(7 / 3))
    assert math.isnan(report.mean_ci([4.0], 0.9)[1]) and report.mean_ci([4.0], 0.9)[0] == 4.0
    # Welch with equal sizes and variances: [0, 2] - [5, 7] = 1 - 6: va = vb = 1, se = sqrt(2), df = 4 / 2 = 2
    d, h = report.welch_diff_ci([0.0, 2.0], [5.0, 7.0], 0.95)
    assert d == -5.0 and h == pytest.approx(t_closed_form(0.975, 2) * math.sqrt(2), rel=1e-12)
    d, h = report.welch_diff_ci([0.0, 2.0], [5.0, 7.0], 0.90)
    assert h == pytest.approx(t_closed_form(0.95, 2) * math.sqrt(2), rel=1e-12)



def test_interval_texts_hand_computed():
    # [1, 2, 6]: mean 3, s^2 = 7: half = t(0.975, 2) sqrt(7 / 3) = 4.303 * 1.528 = 6.57
    half = t_closed_form(0.975, 2) * math.sqrt(7 / 3)
    assert report.mean_ci_text([1.0, 2.0, 6.0, float("nan")]) == f"+3.00 ± {half:.2f} (n=3)" == "+3.00 ± 6.57 (n=3)"
    assert report.mean_ci_text([-4.0]) == "-4.00 (n=1)"
    assert report.mean_ci_text([None, float("nan")]) == "-"
    # Welch [0, 2] - [5, 7]: d = -5, half = t(0.975, 2) sqrt(2) = 6.09: the interval contains 0
    half = t_closed_form(0.975, 2) * math.sqrt(2)
    assert report.diff_ci_text([0.0, 2.0], [5.0, 7.0]) == f"-5.00 ± {half:.2f}, not distinguishable"
    assert report.diff_ci_text([0.0, 2.0], [15.0, 17.0]) == f"-15.00 ± {half:.2f}, distinguishable"
    assert report.diff_ci_text([0.0, 2.0], [15.0, 17.0], verdict=False) == f"-15.00 ± {half:.2f}"
    assert report.diff_ci_text([0.0, 2.0], [15.0], nd=1) == "-14.0, no interval"
    assert report.diff_ci_text([], [1.0, 2.0]) == "no data"

@pytest.mark.slow
def test_report_text_follows_the_confidence_level(sweep_dir):
    assert res_report_main([str(sweep_dir), "--confidence", "0.9"]) == 0
    text = (sweep_dir / "REPORT.md").read_text()
    assert "90% Student-t confidence interval over seeds" in text
    assert "same 90% intervals" in text and "90% Welch t-intervals" in text
    assert "with the 90% confidence band" in text
    assert "mean ± t(0.95, n-1)·s/√n" in text
    assert "95%" not in text and "0.975" not in text
    # the table's half-widths are 90% ones: predator-prey QMIX final returns 4, 5, 5 (s^2 = 1/3)
    half = 0.9 / math.sqrt(0.095) * math.sqrt(1 / 3) / math.sqrt(3)
    assert f"| predator-prey | QMIX | 3 | 3000-4000 | {14 / 3:.2f} ± {half:.2f} |" in text
    assert res_report_main([str(sweep_dir), "--confidence", "0.975"]) == 0
    text = (sweep_dir / "REPORT.md").read_text()
    assert "97.5% Student-t" in text and "t(0.9875, n-1)" in text


def test_figure_titles_follow_the_confidence_level(sweep_dir, monkeypatch, tmp_path):
    from res_core.app.report import figures

    titles: list[str] = []
    real_save = figures._save

    def save(plt, fig, path):
        titles.extend(ax.get_title() for ax in fig.axes if ax.get_visible())
        return real_save(plt, fig, path)

    monkeypatch.setattr(figures, "_save", save)
    col = collect([sweep_dir])
    figures.fig_learning_curves(col, tmp_path / "lc.png", 0.9)
    figures.fig_normalized_returns(col, tmp_path / "nr.png", 0.9)
    figures.fig_normalized_returns(col, tmp_path / "nr.png", 0.975)
    assert titles == ["predator-prey (3 seeds, 90% CI)", "world (2/3 seeds, 90% CI)",
                      "mean normalized test return over 2 task(s), 90% CI",
                      "mean normalized test return over 2 task(s), 97.5% CI"]


# --------------------------------------------------------------------------- two baselines: true_value
# predator_prey runs are paper-suite runs measuring true_value in the rounds at 1000, 3000 and 4000
# (null at 2000, as with true_value_interval 2 and the final round). In seed s at a measured step t:
# q_estimate 10 + 2s, true_return 4 + s (bias 6 + s), true_value 7 + s + t/1000 (bias_value
# 3 + s - t/1000). RES-QMIX seed 1 ran with true_value_horizon 0 (all null); RES-QMIX seed 2 stopped at
# 2000, so its latest measured round is 1000. world runs: QMIX on the mpe2 suite (keys present, null),
# RES-QMIX a paper-suite run from before true_value (no keys, no true_value_horizon in config.json).
VALUE_MEASURED = (1000, 3000, 4000)


def tv(seed, t):
    return 7.0 + seed + t / 1000.0


def make_value_run(root: Path, env: str, algo: str, seed: int) -> Path:
    d = root / f"{env}-{algo}-s{seed}"
    d.mkdir(parents=True)
    suite = "mpe2" if env == "world" else "paper"
    cfg = {"env": env, "algo": algo, "seed": seed, "t_max": T_MAX, "gamma": 0.99, "env_suite": suite,
           "true_value_horizon": 0 if suite == "mpe2" or (algo, seed) == ("res_qmix", 1) else 458,
           "true_value_interval": 2}
    old = (env, algo) == ("world", "res_qmix")
    if old:  # a paper-suite run written before true_value existed
        cfg["env_suite"] = "paper"
        del cfg["true_value_horizon"], cfg["true_value_interval"]
    (d / "config.json").write_text(json.dumps(cfg))
    steps = [1000, 2000] if (env, algo, seed) == ("predator_prey", "res_qmix", 2) else STEPS
    rows = []
    for t in steps:
        q, true = 10.0 + 2 * seed, 4.0 + seed
        row = {"t_env": t, "test_t_env": t, "return_mean": 1.0, "test_return_mean": ret(env, algo, seed, t),
               "q_estimate": q, "true_return": true, "bias": q - true, "normalized_bias": (q - true) / true}
        if not old:
            measured = cfg["true_value_horizon"] > 0 and t in VALUE_MEASURED
            v = tv(seed, t)
            row.update({"true_value": v if measured else None, "bias_value": q - v if measured else None,
                        "normalized_bias_value": (q - v) / abs(v) if measured else None})
        rows.append(row)
        if t == 3000:  # a log line between test rounds repeats the last round (same test_t_env)
            rows.append({**row, "t_env": 3500})
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


@pytest.fixture()
def value_dir(tmp_path) -> Path:
    root = tmp_path / "values"
    root.mkdir()
    for env in ("predator_prey", "world"):
        for algo in ("qmix", "res_qmix"):
            for seed in (0, 1, 2):
                make_value_run(root, env, algo, seed)
    return root


def test_final_table_value_bias_uses_the_latest_measured_round(value_dir):
    rows = {(r["env"], r["algo"]): r for r in final_table(collect([value_dir]), 0.95)}
    q = rows[("predator_prey", "qmix")]
    # last measured round 4000 in every seed: true_value 11 + s, bias_value s - 1
    for key, per_seed in (("true_value", [tv(s, 4000) for s in (0, 1, 2)]),
                          ("bias_value", [10 + 2 * s - tv(s, 4000) for s in (0, 1, 2)]),
                          ("normalized_bias_value", [(s - 1) / (11 + s) for s in (0, 1, 2)])):
        m, h, n = q[key]
        em, eh = ci(per_seed)
        assert n == 3 and m == pytest.approx(em) and h == pytest.approx(eh), key
    assert q["bias_value"][0] == pytest.approx(0.0) and q["bias_value"][1] == pytest.approx(T975[2] / math.sqrt(3))
    # the cut-return bias stays what it was: 6 + s at the last test round
    assert q["bias"][0] == pytest.approx(7.0)
    # second half (t >= 2000): rounds 3000 and 4000 (the repeat at 3500 counts once):
    # true_value 10.5 + s, bias_value s - 0.5, normalized = mean bias / |mean true value|
    for key, per_seed in (("true_value", [10.5 + s for s in (0, 1, 2)]), ("bias_value", [s - 0.5 for s in (0, 1, 2)]),
                          ("normalized_bias_value", [(s - 0.5) / (10.5 + s) for s in (0, 1, 2)])):
        m, h, n = q[key + "_2nd_half"]
        em, eh = ci(per_seed)
        assert n == 3 and m == pytest.approx(em) and h == pytest.approx(eh), key
    r = rows[("predator_prey", "res_qmix")]
    # seed 0: measured at 4000 (bias -1); seed 1: none; seed 2: stopped at 2000 (null), latest 1000:
    # true_value 7 + 2 + 1 = 10, bias_value 14 - 10 = 4
    m, h, n = r["bias_value"]
    em, eh = ci([-1.0, 4.0])
    assert n == 2 and m == pytest.approx(1.5) and h == pytest.approx(eh)
    m, h, n = r["true_value"]
    assert n == 2 and m == pytest.approx(10.5) and h == pytest.approx(ci([11.0, 10.0])[1])
    # the cut bias of seed 2 is its last round (2000), the same 6 + s: 6, 7, 8
    assert r["bias"][:2] == (pytest.approx(7.0), pytest.approx(ci([6.0, 7.0, 8.0])[1]))
    # second half: only seed 0 measured a round at t >= 2000: one seed, no interval
    m, h, n = r["bias_value_2nd_half"]
    assert n == 1 and m == pytest.approx(-0.5) and math.isnan(h)
    assert r["n_true_value"] == 2 and list(r["no_true_value"]) == [1]
    for algo in ("qmix", "res_qmix"):
        w = rows[("world", algo)]
        assert w["n_true_value"] == 0
        for key in ("true_value", "bias_value", "normalized_bias_value"):
            assert w[key][2] == 0 and w[key + "_2nd_half"][2] == 0
        assert w["bias"][0] == pytest.approx(7.0)  # the cut bias is still there


@pytest.mark.slow
def test_report_shows_both_baselines_and_na(value_dir):
    assert res_report_main([str(value_dir), "--confidence", "0.9"]) == 0
    text = (value_dir / "REPORT.md").read_text()
    t90 = {2: 2.919985580355516, 1: 6.313751514675043}  # t(0.95, df)
    # predator-prey QMIX, final: test return 4 + s -> 5; Q 12; cut 5; bias 7; normalized (6+s)/(4+s);
    # true value 12; bias_value 0; normalized (s-1)/(11+s)
    h1 = t90[2] / math.sqrt(3)
    nb = [(6 + s) / (4 + s) for s in (0, 1, 2)]
    nbv = [(s - 1) / (11 + s) for s in (0, 1, 2)]
    cells = [f"{5.0:.2f} ± {h1:.2f}", f"{1.0:.2f} ± {0.0:.2f}", f"{12.0:.2f} ± {2 * h1:.2f}", f"{5.0:.2f} ± {h1:.2f}", f"{7.0:.2f} ± {h1:.2f}",
             f"{np.mean(nb):.2f} ± {t90[2] * np.std(nb, ddof=1) / math.sqrt(3):.2f}",
             f"{12.0:.2f} ± {h1:.2f}", f"{0.0:.2f} ± {h1:.2f}",
             f"{np.mean(nbv):.2f} ± {t90[2] * np.std(nbv, ddof=1) / math.sqrt(3):.2f}"]
    assert "| predator-prey | QMIX | 3 | 4000 | " + " | ".join(cells) + " |" in text
    # RES-QMIX: the value columns average the 2 seeds that have it, and say so
    bv = f"{1.5:.2f} ± {t90[1] * math.sqrt(12.5) / math.sqrt(2):.2f} (2 of 3 seeds)"
    assert f"| {bv} |" in text
    # world: cut-return columns filled, value-based ones n/a
    world = [line for line in text.splitlines() if line.startswith("| world |")]
    assert len(world) == 4 and all(line.endswith("| n/a | n/a | n/a |") for line in world)
    assert all(f"| {7.0:.2f} ± {h1:.2f} |" in line for line in world)
    # the reasons for n/a, from config.json
    assert "mpe2-suite run: its episodes cannot run past the 25-step limit: world / qmix seeds 0,1,2" in text
    assert ("written before res-train measured true_value (no true_value_horizon in its config.json): "
            "world / res_qmix seeds 0,1,2") in text
    assert "run with true_value_horizon=0 (not measured): predator_prey / res_qmix seed 1" in text
    assert "**n/a**: 7 of 12 runs logged no `true_value`" in text
    # particle-task runs: the training curves' caption says what the authors' MPE runner plots
    assert "The authors' runner skips test runs on MPE" in text
    # RES-QMIX seed 2's last test round (2000) did not measure true_value: the report says which step it used
    assert "- predator_prey / res_qmix / seed 2: true_value at t_env 1000, last test round at t_env 2000" in text
    assert "seed 0: true_value at" not in text
    # the text names both baselines and says which figure shows which
    expl = text.split("## Two baselines: which bias is which")[1].split("## Final values")[0]
    assert "**Bias vs the cut return**" in expl and "**Bias vs the continued value**" in expl
    assert "r̄/(1−γ) = 100·r̄" in expl and "12·r̄" in expl and "time-limit bootstrapping" in expl
    assert "isolates the overestimation" in expl and "bottom row" in expl
    assert "restarts every 25 steps" in expl
    claims = text.split("The paper's claims")[1].split("## Figures")[0]
    # QMIX bias vs the continued value over the 2nd half: s - 0.5 -> 0.5 ± t(0.95, 2)/sqrt(3)
    assert f"Bias vs the continued value (estimate - true value) over the 2nd half {0.5:.2f} ± {h1:.2f}" in claims
    assert "Bias vs the continued value: n/a (no run logged true_value)." in claims.split("**world**")[1]
    for name in ("value_estimates", "normalized_bias"):
        png = value_dir / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"(figures/{name}.png)" in text
    fig_text = text.split("## Figures")[1]
    assert "dotted with markers: the true value" in fig_text and "bottom row: bias vs the continued value" in fig_text


def _captured_axes(monkeypatch, module):
    """The axes of every figure ``module._save`` writes (its signature (plt, fig, path))."""
    axes: list = []
    real_save = module._save

    def save(plt, fig, path):
        axes.extend(ax for ax in fig.axes if ax.get_visible())
        return real_save(plt, fig, path)

    monkeypatch.setattr(module, "_save", save)
    return axes


def test_value_figures_draw_both_baselines(value_dir, monkeypatch, tmp_path):
    from res_core.app.report import figures

    axes = _captured_axes(monkeypatch, figures)
    col = collect([value_dir])
    figures.fig_value_estimates(col, tmp_path / "ve.png", 0.95)
    panels = {ax.get_title().split(" (")[0]: ax for ax in axes}
    ax = panels["QMIX, predator-prey"]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert set(lines) == {"estimate Q_tot", "true return (cut at the episode limit)"}  # their own axis
    continued = {ln.get_label(): ln for ln in panels["QMIX, predator-prey, continued past the limit"].get_lines()}
    assert set(continued) == {"estimate Q_tot", "true value (episode continued past the limit)"}
    assert np.allclose(continued["estimate Q_tot"].get_ydata(), lines["estimate Q_tot"].get_ydata())
    v = continued["true value (episode continued past the limit)"]
    assert list(v.get_xdata()) == list(VALUE_MEASURED) and v.get_marker() == "o"
    assert np.allclose(v.get_ydata(), [np.mean([tv(s, t) for s in (0, 1, 2)]) for t in VALUE_MEASURED])
    assert np.allclose(lines["true return (cut at the episode limit)"].get_ydata(), 5.0)
    assert "true value (episode continued past the limit) (2 of 3 seeds)" in [
        ln.get_label() for ln in panels["RES-QMIX, predator-prey, continued past the limit"].get_lines()]
    w = panels["QMIX, world, continued past the limit"]
    assert "true value (episode continued past the limit)" not in [ln.get_label() for ln in w.get_lines()]
    assert any("n/a" in t.get_text() for t in w.texts)
    axes.clear()
    figures.fig_normalized_bias(col, tmp_path / "nb.png", 0.95)
    top, bottom = [a for a in axes if "predator-prey" in a.get_title()]
    assert "vs the return cut at the limit" in top.get_title() and "vs the value continued past the limit" in bottom.get_title()
    q = next(ln for ln in bottom.get_lines() if ln.get_label().startswith("QMIX"))
    assert list(q.get_xdata()) == list(VALUE_MEASURED)
    assert np.allclose(q.get_ydata(), [np.mean([(10 + 2 * s - tv(s, t)) / tv(s, t) for s in (0, 1, 2)]) for t in VALUE_MEASURED])
    assert [ln.get_label() for ln in bottom.get_lines() if not ln.get_label().startswith("_")] == ["RES-QMIX (n=2)", "QMIX (n=3)"]
    world_bottom = [a for a in axes if "world" in a.get_title()][1]
    assert all(ln.get_label().startswith("_") for ln in world_bottom.get_lines())  # only the unlabelled zero line
    assert any("n/a" in t.get_text() for t in world_bottom.texts)


def test_report_recomputes_normalized_bias_of_old_rows(tmp_path):
    """A row logged before the zero-baseline rule (true return 5e-8, normalized 3.6e7) reads as
    undefined; an ordinary row keeps bias / |baseline|, and the second-half ratio follows suit."""
    d = tmp_path / "covert_communication-qmix-s0"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"env": "covert_communication", "algo": "qmix", "seed": 0, "t_max": 4000}))
    rows = [{"t_env": 1000, "test_t_env": 1000, "test_return_mean": 1.0, "q_estimate": 3.0, "true_return": 2.0, "bias": 1.0,
             "normalized_bias": 0.5},
            {"t_env": 2000, "test_t_env": 2000, "test_return_mean": 0.0, "q_estimate": 1.8, "true_return": 5e-8,
             "bias": 1.8 - 5e-8, "normalized_bias": (1.8 - 5e-8) / 5e-8, "true_value": 5.7e-16, "bias_value": 1.8,
             "normalized_bias_value": 1.8 / 5.7e-16}]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    run = report.load_run(d)
    assert [r["normalized_bias"] for r in run.rows] == [0.5, None]
    assert run.rows[1]["normalized_bias_value"] is None
    # The second half (t_env >= 2000) has only the residue round: no ratio.
    assert math.isnan(report.second_half_values([run], "normalized_bias")[0])
    # The final value is the last round's ratio: undefined there, not the earlier round's 0.5.
    assert math.isnan(report.final_values([run], "normalized_bias")[0])
    assert report.final_values([run], "bias")[0] == pytest.approx(1.8 - 5e-8)


def test_a_row_takes_all_its_values_from_one_round_and_non_finite_is_shown(tmp_path):
    """The last test round (t_env 3000) had a NaN test return and an inf Q_tot (written as null and
    named in non_finite): the final row must not fill them from the round before, and its cut
    return must be round 3000's; the seed is named as non-finite."""
    from res_core.app.rundir import MetricsWriter

    root = tmp_path / "sweep"
    for seed in (0, 1):
        d = root / f"world-qmix-s{seed}"
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"env": "world", "algo": "qmix", "seed": seed, "t_max": 3000,
                                                   "gamma": 0.99, "target_update_interval": 800}))
        w = MetricsWriter(d / "metrics.jsonl", keep_rows=None)
        for t in (1000, 2000, 3000):
            bad = seed == 1 and t == 3000
            q, true = (float("inf") if bad else 10.0 + t / 1000), 4.0 + t / 1000
            w.write({"t_env": t, "episode": t // 25, "test_t_env": t, "return_mean": 1.0,
                     "test_return_mean": float("nan") if bad else 5.0 + t / 1000, "q_estimate": q,
                     "true_return": true, "bias": q - true, "normalized_bias": (q - true) / true})
        w.close()
    rows = [json.loads(line) for line in (root / "world-qmix-s1" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["test_return_mean"] is None and set(rows[-1]["non_finite"]) == {"test_return_mean", "q_estimate", "bias",
                                                                                     "normalized_bias"}
    col = collect([root])
    runs = sorted(col.runs, key=lambda r: r.seed)
    assert report.final_values(runs, "true_return") == [7.0, 7.0]  # round 3000's cut return in both
    assert report.final_values(runs, "test_return_mean") == [8.0, math.inf]  # not seed 1's 7.0 of round 2000
    assert report.final_values(runs, "bias")[1] == math.inf
    assert res_report_main([str(root)]) == 0
    text = (root / "REPORT.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("| world | QMIX | 2 | 3000 |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[4] == "8.00 (1 of 2 seeds; non-finite in seed 1)"  # greedy test return
    assert cells[6] == "13.00 (1 of 2 seeds; non-finite in seed 1)"  # Q_tot: seed 0's 13, not seed 1's 12 of round 2000
    assert cells[7].startswith("7.00")  # the cut return of round 3000, both seeds


def test_settings_are_listed_per_task_and_method(sweep_dir):
    """Per-task settings (here the world runs' res_lambda) are shown for their own task, never the
    last run's values for every task."""
    for d in sweep_dir.glob("world-res_qmix-s*"):
        cfg = json.loads((d / "config.json").read_text())
        (d / "config.json").write_text(json.dumps({**cfg, "res_lambda": 0.5}))
    assert res_report_main([str(sweep_dir)]) == 0
    text = (sweep_dir / "REPORT.md").read_text()
    assert "- predator-prey, RES-QMIX (`res_qmix`): `res_lambda=0.05`" in text
    assert "- world, RES-QMIX (`res_qmix`): `res_lambda=0.5`" in text
    assert "- predator-prey, QMIX (`qmix`): `res_lambda=0.0`" in text


def test_seeds_run_with_different_settings_are_different_arms(sweep_dir):
    """Seeds of one task and preset that differ in a setting (res_beta) are two arms with their own
    intervals, never pooled; settings that do not change what a run computes (threads, t_max) do
    not split a group."""
    for seed in (0, 1, 2):
        d = sweep_dir / f"predator_prey-res_qmix-s{seed}"
        cfg = json.loads((d / "config.json").read_text())
        (d / "config.json").write_text(json.dumps({**cfg, "res_beta": 5.0 if seed == 0 else 0.05, "threads": 1 + seed}))
    col = collect([sweep_dir])
    rows = {(r["env"], r["arm"]): r for r in final_table(col, 0.95)}
    assert sorted(a for e, a in rows if e == "predator_prey") == ["qmix", "res_qmix[res_beta=0.05]",
                                                                 "res_qmix[res_beta=5.0]"]
    sharp, soft = rows[("predator_prey", "res_qmix[res_beta=5.0]")], rows[("predator_prey", "res_qmix[res_beta=0.05]")]
    assert sharp["algo"] == soft["algo"] == "res_qmix"
    assert (sharp["seeds"], soft["seeds"]) == ([0], [1, 2])
    assert sharp["test_return_mean"][:2] == (pytest.approx(14.0), pytest.approx(float("nan"), nan_ok=True))
    em, eh = ci([15.0, 16.0])  # the last test rounds of seeds 1 (logged at 4000) and 2
    assert soft["test_return_mean"] == (pytest.approx(em), pytest.approx(eh), 2)
    assert rows[("world", "res_qmix")]["seeds"] == [0, 1]  # the other task's runs are not split
    assert res_report_main([str(sweep_dir)]) == 0
    text = (sweep_dir / "REPORT.md").read_text()
    assert "- predator-prey, RES-QMIX [res_beta=5.0] (`res_qmix[res_beta=5.0]`): " in text
    assert "| predator-prey | RES-QMIX [res_beta=0.05] | 2 |" in text
    claims = text.split("## ", 1)[1]
    assert "- RES-QMIX [res_beta=5.0] bias minus RES-QMIX [res_beta=0.05] bias, vs the cut return" in claims
    assert "- RES-QMIX [res_beta=0.05] bias minus QMIX bias, vs the cut return" in claims


def test_window_values_average_the_rounds_inside_each_window(sweep_dir):
    """A window's value is the mean of a run's rounds at start <= t_env < stop: the fifths of a run
    and the second half by hand, including the off-grid and the short run."""
    methods = report.groups(collect([sweep_dir]).runs)["predator_prey"]
    q = methods["qmix"]  # seeds 0, 1 at 1000..4000; seed 2 stops at 3000; return = seed + t/1000
    assert report.window_values(q, "test_return_mean", 1000, 3000) == [1.5, 2.5, 3.5]
    last = report.window_values(q, "test_return_mean", 3000)
    assert last[:2] == [3.5, 4.5] and last[2] == 5.0
    assert math.isnan(report.window_values(q, "test_return_mean", 0, 1000)[0])  # no round before 1000
    r = methods["res_qmix"]  # seed 1 logged at 1000, 2500, 4000: 10 + 1 + t/1000
    assert report.window_values(r, "test_return_mean", 2000, 4000)[1] == 13.5
    assert report.second_half_values(r, "test_return_mean")[1] == pytest.approx((13.5 + 15.0) / 2)
    # normalized bias: the ratio of the window's means, (mean q - mean true) / |mean true|
    assert report.window_values(q, "normalized_bias", 0)[1] == pytest.approx(7.0 / 5.0)
