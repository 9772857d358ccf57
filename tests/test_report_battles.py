"""res-report on runs that fight battles (the smax suite): the win rate by fifth of the run, the
pairs of arms in each fifth, the win-rate figure and Claims rows; none of it for other runs.

The hand-made runs have test rounds every 1000 steps of a 10 000-step run, win rate
w(t) = base + seed / 10 + t / 100 000 (t = the test round's step), so each fifth [2000 k, 2000 (k+1))
holds the rounds at 2000 k and 2000 k + 1000 (the last fifth also 10 000), and every expected
mean and interval below is computed by hand from that formula.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from res_core.app.report import write_report
from res_core.app.report.fifths import fifth_bounds

T_MAX = 10_000
STEPS = range(1000, T_MAX + 1, 1000)
BASE = {"qmix": 0.1, "res_qmix": 0.3}
T975 = {2: 4.302652729749464}  # the t quantile for 3 seeds (2 degrees of freedom), tabulated


def win(algo: str, seed: int, t: int) -> float:
    return BASE[algo] + seed / 10 + t / 100_000


def make_run(root: Path, algo: str, seed: int, battles: bool = True, true_value: bool = False) -> None:
    d = root / f"3m-{algo}-s{seed}"
    d.mkdir(parents=True)
    cfg = {"env": "3m", "env_suite": "smax", "algo": algo, "seed": seed, "t_max": T_MAX, "gamma": 0.99,
           "reward_scale": 10.0, "out": str(d), "_meta": {"versions": {"python": "3"}, "torch_threads": 1}}
    (d / "config.json").write_text(json.dumps(cfg))
    rows = []
    for t in STEPS:
        row = {"t_env": t, "episode": t // 20, "return_mean": 1.0, "test_return_mean": 10 * win(algo, seed, t),
               "q_estimate": 5.0, "true_return": 4.0, "bias": 1.0, "normalized_bias": 0.25, "test_t_env": t,
               "final": t == T_MAX}
        if battles:
            row["test_battle_won_mean"] = win(algo, seed, t)
        if true_value:  # as a paper-suite run measures it
            row.update(true_value=4.5, bias_value=0.5, normalized_bias_value=0.5 / 4.5)
        rows.append(row)
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def fifth_mean(algo: str, seed: int, k: int) -> float:
    ts = [t for t in STEPS if 2000 * k <= t < (2000 * (k + 1) if k < 4 else math.inf)]
    return float(np.mean([win(algo, seed, t) for t in ts]))


def test_fifth_bounds_are_the_five_fifths():
    assert fifth_bounds(10.0) == [(0.0, 2.0), (2.0, 4.0), (4.0, 6.0), (6.0, 8.0), (8.0, math.inf)]


def test_the_report_has_the_win_rate_by_fifth_and_every_pair(tmp_path):
    for algo in BASE:
        for seed in range(3):
            make_run(tmp_path, algo, seed)
    text = write_report([tmp_path], tmp_path / "out").read_text()
    assert (tmp_path / "out" / "figures" / "win_rate.png").exists()
    section = text.split("## By fifth of the run")[1]
    for algo, name in (("qmix", "QMIX"), ("res_qmix", "RES-QMIX")):
        cells = []
        for k in range(5):
            v = [fifth_mean(algo, s, k) for s in range(3)]  # the seeds differ by 0.1: s = 0.1, h = t * 0.1 / sqrt(3)
            cells.append(f"{np.mean(v):+.2f} ± {T975[2] * np.std(v, ddof=1) / math.sqrt(3):.2f} (n=3)")
        assert f"| test win rate | {name} | " + " | ".join(cells) + " |" in section
    # RES-QMIX - QMIX = 0.2 in every fifth and seed; the Welch interval of two equal spreads
    # (s = 0.1 each, n = 3) has df = 4: h = 2.776 * sqrt(2 * 0.01 / 3) = 0.23, containing 0.2
    h = 2.7764451051977987 * math.sqrt(2 * 0.01 / 3)
    for k, head in enumerate(["0k–2k", "2k–4k", "4k–6k", "6k–8k", "8k–10k"]):
        row = (f"| test win rate | RES-QMIX − QMIX | fifth {k + 1} ({head}) | +0.20 ± {h:.2f} | not distinguishable | "
               "s0: +0.20, s1: +0.20, s2: +0.20 |")
        assert row in section, row
    # the final Claims list has the win rate too (the last test round: 0.2 apart as well)
    claims = text.split("## Claims")[1]
    assert f"| test win rate | RES-QMIX − QMIX | last test round | +0.20 ± {h:.2f} | not distinguishable |" in claims
    # and so do the plain statements, for the last round and the 2nd half (both 0.2 apart, the same h)
    prose = text.split("## The paper's claims against these runs")[1].split("## Claims")[0]
    assert (f"- RES-QMIX test win rate minus QMIX's: final 0.20 ± {h:.2f} (not distinguishable: the interval "
            f"contains 0), 2nd-half mean 0.20 ± {h:.2f} (not distinguishable: the interval contains 0).") in prose
    # no run measured the continued value: the statements leave it out (the final tables say why)
    assert "continued value" not in prose
    # the baselines section says what the cut return is in a battle
    baselines = text.split("## Two baselines")[1].split("## Final values")[0]
    assert "**In battles**" in baselines and "its whole return with nothing to bootstrap" in baselines


def test_runs_without_battles_have_no_battle_sections(tmp_path):
    for algo in BASE:
        for seed in range(3):
            make_run(tmp_path, algo, seed, battles=False)
    text = write_report([tmp_path], tmp_path / "out").read_text()
    assert "By fifth of the run" not in text and "win rate" not in text and "In battles" not in text
    assert not (tmp_path / "out" / "figures" / "win_rate.png").exists()


def final_section(text: str) -> str:
    return text.split("## Final values")[1].split("## The paper's claims")[0]


def test_the_final_tables_lead_with_the_win_rate_and_leave_out_the_unmeasured_value(tmp_path):
    for algo in BASE:
        for seed in range(3):
            make_run(tmp_path, algo, seed)
    text = write_report([tmp_path], tmp_path / "out").read_text()
    section = final_section(text)
    assert "| task | method | seeds | t_env | test win rate | greedy test return | training return (ε-greedy) |" in section
    assert "true value (continued)" not in section and "bias vs continued value" not in section
    assert "No run logged the continued value" in section
    # the runs' config.json records no env limit: the report names none (never the particle suites' 25)
    assert "smax-suite run: its episodes cannot run past the episode limit" in section
    assert "25-step" not in text
    assert "The authors' runner skips test runs on MPE" not in text  # said of particle-task runs only
    for algo, name in (("qmix", "QMIX"), ("res_qmix", "RES-QMIX")):
        last = [win(algo, s, T_MAX) for s in range(3)]  # the last test round, t = 10 000
        half = T975[2] * np.std(last, ddof=1) / math.sqrt(3)
        ret_half = T975[2] * np.std([10 * v for v in last], ddof=1) / math.sqrt(3)
        assert (f"| 3m | {name} | 3 | {T_MAX} | {np.mean(last):.2f} ± {half:.2f} | "
                f"{10 * np.mean(last):.2f} ± {ret_half:.2f} |") in section
        late = [np.mean([win(algo, s, t) for t in STEPS if t >= T_MAX / 2]) for s in range(3)]
        late_half = T975[2] * np.std(late, ddof=1) / math.sqrt(3)
        assert f"| 3m | {name} | {np.mean(late):.2f} ± {late_half:.2f} |" in section
    # one row per task in the value figure, one in the normalized bias, two in the ablation:
    # no panels for a value nobody measured (figsize rows x 3.0 / 3.5 / 3.2 inches at 110 dpi)
    figures = tmp_path / "out" / "figures"
    assert matplotlib.image.imread(figures / "value_estimates.png").shape[0] == round(3.0 * 110)
    assert matplotlib.image.imread(figures / "normalized_bias.png").shape[0] == round(3.5 * 110)
    assert matplotlib.image.imread(figures / "ablation.png").shape[0] == round(2 * 3.2 * 110)


def test_runs_that_measured_the_continued_value_keep_its_columns_and_panels(tmp_path):
    for algo in BASE:
        for seed in range(3):
            make_run(tmp_path, algo, seed, battles=False, true_value=True)
    text = write_report([tmp_path], tmp_path / "out").read_text()
    section = final_section(text)
    assert ("| greedy test return | training return (ε-greedy) | estimate Q_tot | true return (cut) | bias vs cut return | "
            "normalized | true value (continued) | bias vs continued value | normalized |") in section
    assert "test win rate" not in section and "No run logged the continued value" not in section
    assert "| 4.50 ± 0.00 | 0.50 ± 0.00 | 0.11 ± 0.00 |" in section
    # the plain statements keep the continued value: every arm's bias_value is 0.5 in every round
    prose = text.split("## The paper's claims against these runs")[1].split("## Claims")[0]
    assert prose.count("Bias vs the continued value (estimate - true value) over the 2nd half 0.50 ± 0.00") == 2
    assert "- RES-QMIX bias minus QMIX bias, vs the continued value (2nd half): 0.00" in prose
    figures = tmp_path / "out" / "figures"
    assert matplotlib.image.imread(figures / "value_estimates.png").shape[0] == round(2 * 3.0 * 110)
    assert matplotlib.image.imread(figures / "normalized_bias.png").shape[0] == round(2 * 3.5 * 110)
    assert matplotlib.image.imread(figures / "ablation.png").shape[0] == round(3 * 3.2 * 110)


def test_a_rates_band_is_cut_to_its_range():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from res_core.app.report.aggregate import Curve
    from res_core.app.report.figures import _band

    x = np.array([0.0, 1.0, 2.0])
    c = Curve(x=x, mean=np.array([0.2, 0.9, 0.5]), half=np.array([0.4, 0.3, 0.1]), n=np.full(3, 2), values=np.zeros((2, 3)))
    for bounds, lo, hi in ((None, -0.2, 1.2), ((0.0, 1.0), 0.0, 1.0)):
        fig, ax = plt.subplots()
        assert _band(ax, c, "red", "x", bounds=bounds)
        y = ax.collections[0].get_paths()[0].vertices[:, 1]
        assert y.min() == pytest.approx(lo) and y.max() == pytest.approx(hi)
        plt.close(fig)
