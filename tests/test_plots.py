"""res-plot's figures on hand-made run directories: the value-estimate figure draws q_estimate against
both baselines, true_return (cut at the episode limit) and the sparse true_value (the episode
continued past the limit), at the steps written in the fixture's metrics.jsonl."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import matplotlib  # noqa: F401  (required: part of the train extra)

from res_core.app import plots
from res_core.app.cli import res_plot_main

CUT = "true return (cut at the episode limit)"
CONTINUED = "true value (episode continued past the limit)"
PNG = b"\x89PNG\r\n\x1a\n"


def write_run(d: Path, cfg: dict, rows: list[dict]) -> Path:
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


def paper_rows() -> list[dict]:
    """Log lines every 500 steps, test rounds every 1000 (the lines between repeat the last round);
    true_value measured in the rounds at 1000 and 3000 (and 4000, the final one), null at 2000."""
    rows = []
    for t in range(500, 4001, 500):
        test_t = 1000 * (t // 1000)
        if test_t == 0:
            rows.append({"t_env": t, "return_mean": 0.1, "test_return_mean": None, "q_estimate": None,
                         "true_return": None, "true_value": None, "bias_value": None, "test_t_env": None})
            continue
        q, cut = 3.0 + test_t / 1000, 0.5
        value = 2.0 * test_t / 1000 if test_t in (1000, 3000, 4000) else None
        rows.append({"t_env": t, "return_mean": 0.1, "test_return_mean": 1.0, "q_estimate": q, "true_return": cut,
                     "bias": q - cut, "true_value": value, "bias_value": None if value is None else q - value,
                     "test_t_env": test_t, "final": t == 4000})
    return rows


@pytest.fixture()
def two_runs(tmp_path):
    paper = write_run(tmp_path / "pp-qmix-s0", {"algo": "qmix", "env": "predator_prey", "seed": 0, "env_suite": "paper"},
                      paper_rows())
    # an mpe2-suite run: no true_value keys at all (as older runs), one test round per log line
    old_rows = [{"t_env": t, "return_mean": 0.2, "test_return_mean": 2.0, "q_estimate": 9.0 - t / 1000,
                 "true_return": 1.0, "test_t_env": t} for t in (1000, 2000)]
    mpe2 = write_run(tmp_path / "pp-res-s1", {"algo": "res_qmix", "env": "predator_prey", "seed": 1, "env_suite": "mpe2"},
                     old_rows)
    return paper, mpe2


def capture_figures(monkeypatch) -> list:
    """(file name, [{label: line} of each axis], [title of each axis]) of every figure plots saves."""
    figs = []
    real_save = plots._save

    def save(fig, path):
        figs.append((Path(path).name, [{ln.get_label(): ln for ln in ax.get_lines()} for ax in fig.axes],
                     [ax.get_title() for ax in fig.axes]))
        real_save(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    return figs


def test_value_figure_shows_both_baselines(two_runs, tmp_path, monkeypatch):
    """Q_tot and the cut return share the top axis; the continued value (much larger in practice)
    has its own panel below, with Q_tot again for reference, for the runs that measured it."""
    figs = capture_figures(monkeypatch)
    paths = plots.plot_runs(two_runs, tmp_path / "out")
    assert [p.name for p in paths] == ["returns.png", "value_estimates.png"]
    assert all(p.read_bytes()[:8] == PNG for p in paths)
    name, (top, low), titles = figs[1]
    assert name == "value_estimates.png"
    a, b = "qmix predator_prey s0: ", "res_qmix predator_prey s1: "
    assert set(top) == {a + "estimate Q_tot", a + CUT, b + "estimate Q_tot", b + CUT}
    assert set(low) == {a + CONTINUED, a + "estimate Q_tot"}  # the mpe2 run measured no true_value
    # each test round once, at its test_t_env (the repeated lines in between do not count)
    q = top[a + "estimate Q_tot"]
    assert list(q.get_xdata()) == [1000, 2000, 3000, 4000] and list(q.get_ydata()) == [4.0, 5.0, 6.0, 7.0]
    assert list(top[a + CUT].get_ydata()) == [0.5] * 4
    # true_value: only the rounds that measured it, with markers
    v = low[a + CONTINUED]
    assert list(v.get_xdata()) == [1000, 3000, 4000] and list(v.get_ydata()) == [2.0, 6.0, 8.0]
    assert v.get_marker() == "o" and v.get_linestyle() == ":"
    assert list(top[b + "estimate Q_tot"].get_ydata()) == [8.0, 7.0]
    assert "return cut at the limit" in titles[0] and "continued past the limit" in titles[1]
    returns_title = figs[0][2][0]
    assert "greedy test" in returns_title and "ε-greedy training" in returns_title


def test_value_figure_without_a_continued_value_has_one_panel(two_runs, tmp_path, monkeypatch):
    figs = capture_figures(monkeypatch)
    plots.plot_runs([two_runs[1]], tmp_path / "out")
    assert len(figs[1][1]) == 1


def test_res_plot_cli_writes_the_figures(two_runs, tmp_path, capsys):
    out = tmp_path / "cli"
    assert res_plot_main([str(two_runs[0]), "--out", str(out), "--log-scale"]) == 0
    for name in ("returns.png", "value_estimates.png"):
        assert (out / name).read_bytes()[:8] == PNG
    assert "value_estimates.png" in capsys.readouterr().out
