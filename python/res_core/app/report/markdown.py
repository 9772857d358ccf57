"""REPORT.md: the runs found (missing and incomplete ones listed), their settings, the final-value
tables, the paper's claims checked against the data, the figures and how the numbers are computed.
Every level and quantile in the text follows ``confidence`` (``--confidence``).
"""
from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from res_core.app.metrics import BATTLE_WON_KEY, TRUE_VALUE_KEYS
from res_core.app.provenance import describe_commits, run_segments
from res_core.app.report.fifths import by_fifth_section, fights_battles
from res_core.app.report.aggregate import (PARTICLE_SUITES, Collection, ReportInputError, Run, collect, final_table,
                                       final_values, groups, measured_true_value, no_runs_message,
                                       second_half_values)
from res_core.app.report.claims import report_claims
from res_core.app.report.figures import (fig_ablation, fig_learning_curves, fig_normalized_bias,
                                     fig_normalized_returns, fig_value_estimates)
from res_core.app.report.labels import ABLATION, arm_preset, label, method_key, task_label
from res_core.app.report.stats import interval_side, level_text, mean_ci, quantile_text, welch_diff_ci

REPORT = "REPORT.md"
FIG_DIR = "figures"


def _pm(m: float, h: float, nd: int = 2) -> str:
    """'m ± h' with ``nd`` decimals; 'm' when h is NaN; '-' when m is NaN."""
    if not np.isfinite(m):
        return "-"
    if not np.isfinite(h):
        return f"{m:.{nd}f}"
    return f"{m:.{nd}f} ± {h:.{nd}f}"


def _cell(stat: tuple[float, float, int], n_runs: int, non_finite: Sequence[int] = ()) -> str:
    """A table cell of a (mean, half-width, n) over seeds: '_pm', '(n of N seeds)' appended when only
    some of the group's N runs have the value, 'n/a' when none has (a value-based column of runs
    without true_value); the seeds whose value was non-finite are named, never averaged away."""
    m, h, n = stat
    bad = f"non-finite in seed{'s' if len(non_finite) > 1 else ''} {', '.join(map(str, non_finite))}" if non_finite else ""
    if n == 0:
        return bad or "n/a"
    return _pm(m, h) + (f" ({n} of {n_runs} seeds{'; ' + bad if bad else ''})" if n < n_runs else "")


def cut_return_steps(gamma: float, limit: int) -> float:
    """The mean over an episode's T steps of the discounted steps left before the limit,
    (1/T) Σ_{m=1..T} (1 − γ^m)/(1 − γ) = (T − γ(1 − γ^T)/(1 − γ)) / (T(1 − γ)) (T at γ = 1): a team
    earning r̄ per step has a cut return of about that times r̄ (12 at γ = 0.99, T = 25)."""
    if gamma == 1.0:
        return (limit + 1) / 2
    return (limit - gamma * (1 - gamma ** limit) / (1 - gamma)) / (limit * (1 - gamma))


def _by_limit(runs: Sequence[Run]) -> dict[Optional[int], list[str]]:
    """{T: the tasks (display names) whose runs have that episode limit}, shortest T first, None
    (config.json does not record it) last."""
    out: dict[Optional[int], list[str]] = {}
    for r in runs:
        tasks = out.setdefault(r.episode_limit, [])
        if task_label(r.task) not in tasks:
            tasks.append(task_label(r.task))
    return dict(sorted(out.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))


def _steps(limit: Optional[int]) -> str:
    return f"{limit} steps" if limit is not None else "the env's own default, which config.json does not record,"


def limit_text(runs: Sequence[Run], noun: str = "limit") -> str:
    """The runs' episode limit as a phrase: 'the 25-step limit' when they share T; else 'the
    episode limit (25 steps on predator-prey; 100 steps on pursuit)'; a T config.json does not record
    is named as such, never guessed."""
    by_limit = _by_limit(runs)
    if len(by_limit) == 1:
        (limit,) = by_limit
        return f"the {limit}-step {noun}" if limit is not None else f"the env's own {noun} (its default; config.json does not record it)"
    return f"the episode's {noun} (" + "; ".join(f"{_steps(t)} on {', '.join(tasks)}" for t, tasks in by_limit.items()) + ")"


def _every_text(runs: Sequence[Run]) -> str:
    """'every 25 steps' of the runs that measure true_value (of all runs if none does)."""
    measuring = [r for r in runs if r.config.get("true_value_horizon")] or list(runs)
    by_limit = _by_limit(measuring)
    if len(by_limit) == 1 and None not in by_limit:
        return f"every {next(iter(by_limit))} steps"
    return "at every episode limit (" + "; ".join(f"{_steps(t)} on {', '.join(tasks)}" for t, tasks in by_limit.items()) + ")"


def _bootstrap_text(runs: Sequence[Run]) -> str:
    """What an unbiased estimator and the cut return tend to at the runs' γ and T."""
    pairs = sorted({(float(r.config.get("gamma", 0.99)), r.episode_limit) for r in runs},
                   key=lambda p: (p[0], p[1] if p[1] is not None else -1))

    def fold(gamma: float) -> str:
        return f"{1 / (1 - gamma):.3g}·r̄" if gamma < 1 else "∞"

    if len(pairs) == 1 and pairs[0][1] is not None:
        gamma, limit = pairs[0]
        return (f"with γ = {gamma:g} and a reward of about r̄ per step an estimator without any max-bias tends to "
                f"r̄/(1−γ) = {fold(gamma)} while the cut return averages about {cut_return_steps(gamma, limit):.3g}·r̄ "
                "over the episode's steps")
    cases = "; ".join(f"γ = {g:g}, T = {t}: {fold(g)} and {cut_return_steps(g, t):.3g}·r̄" if t is not None
                      else f"γ = {g:g}, T not recorded: {fold(g)}" for g, t in pairs)
    return ("with a reward of about r̄ per step an estimator without any max-bias tends to r̄/(1−γ) while the cut "
            "return averages about r̄·(T − γ(1−γ^T)/(1−γ))/(T(1−γ)) over the episode's T steps (" + cases + ")")


def baselines_text(runs: Sequence[Run]) -> str:
    """The two baselines of the value estimate, explained once (REPORT.md's "Two baselines"
    section), with the runs' own γ and episode limit."""
    return (
        "The estimate Q_tot is compared with two baselines. **Bias vs the cut return** (`bias` = Q_tot − "
        "`true_return`, the paper's section-4 measure) compares it with the discounted return cut off at "
        f"{limit_text(runs, 'time limit')}; but both learners bootstrap through that limit (the last step is not "
        f"terminal), so Q_tot estimates the return of the episode continued past it: {_bootstrap_text(runs)}, and "
        "this bias includes that time-limit bootstrapping effect. **Bias vs the continued value** "
        "(`bias_value` = Q_tot − `true_value`, the same greedy test episodes continued past the limit with the same "
        "policy until the neglected tail is below 1 %) removes it and isolates the overestimation the paper is about, "
        "once training is long enough to reach it: a frozen target network backs the value up by about one step per "
        "target update, so after k updates even an unbiased learner is at about r̄·(1−γ^k)/(1−γ), not r̄/(1−γ) "
        "(`res-analyze --horizon`). "
        f"With `true_value_recurrent=\"restart\"` (the default) the agents' recurrent state restarts {_every_text(runs)} "
        "of the continuation, as at an episode's start, while the world runs on, so the DRQN never runs longer on one "
        "state than it was trained to; with `carry` it runs on, and the policy's decay off its training horizon "
        "dominates the value (docs/results/defaults/README.md)." + (_battles_baseline_text() if fights_battles(runs) else ""))


def _battles_baseline_text() -> str:
    """What the cut return is where episodes are battles (smax): most end before the limit."""
    return (" **In battles** (these runs report a win rate) an episode ends, as a terminal step, when a team is "
            "dead. The cut return of such a battle is its whole return with nothing to bootstrap, so there the bias "
            "vs the cut return is the estimate's own error; the time-limit effect above enters only through the "
            "battles that reach the limit. The smax suite does not run a battle past the limit, so these runs "
            "measure no continued value.")

#: The paper's ablation (appendix E.5, theorem 3): pairs (better, worse) in return; in bias the
#: first should be the lower. RES-QMIX <= RE-QMIX <= QMIX is theorem 3's bias order.
ABLATION_PAIRS = (("res_qmix", "qmix"), ("res_qmix", "re_qmix"), ("res_qmix", "s_qmix"), ("re_qmix", "qmix"),
                  ("s_qmix", "qmix"))


def _value_missing_lines(col: Collection) -> list[str]:
    """One '- why: task / method seeds s, ...; ...' line per reason (Run.true_value_missing_reason)
    for the runs without a true_value (empty if all have one)."""
    by_reason: dict[str, dict[tuple[str, str], list[int]]] = {}
    for r in col.runs:
        if not r.has_true_value:
            by_reason.setdefault(r.true_value_missing_reason() or "", {}).setdefault((r.task, r.arm), []).append(r.seed)
    return [f"- {why}: " + "; ".join(f"{env} / {algo} seed{'s' if len(seeds) > 1 else ''} {','.join(map(str, seeds))}"
                                     for (env, algo), seeds in runs.items())
            for why, runs in by_reason.items()]



def _common_settings(runs: Sequence[Run]) -> tuple[dict[str, Any], dict[tuple[str, str], dict[str, list[Any]]]]:
    """Settings shared by every run, and per (task, method) the others: each with every value its
    runs have (one value, unless the group's seeds ran with different settings)."""
    skip = {"out", "seed", "_meta", "progress", "env", "algo"}
    cfgs = [{k: v for k, v in r.config.items() if k not in skip} for r in runs]
    if not cfgs:
        return {}, {}
    keys = set().union(*cfgs)
    common = {k: cfgs[0].get(k) for k in sorted(keys) if all(c.get(k) == cfgs[0].get(k) for c in cfgs)}
    per_group: dict[tuple[str, str], dict[str, list[Any]]] = {}
    for r, c in zip(runs, cfgs):
        group = per_group.setdefault((r.task, r.arm), {})
        for k, v in c.items():
            if k not in common and v not in group.setdefault(k, []):
                group[k].append(v)
    order = sorted(per_group, key=lambda g: (g[0], method_key(g[1])))
    return common, {g: per_group[g] for g in order}


def _claims(col: Collection, confidence: float, window: int) -> list[str]:
    """Plain statements of the paper's claims against the data, per task: each arm's bias against
    both baselines, then RES-QMIX vs QMIX and the ablation pairs (ABLATION_PAIRS) present, then the
    arms of one preset (e.g. two betas) each against its first. The continued value's lines only
    when some run measured it (the final tables say why none did), the win rate's only when the
    runs fought battles."""
    out = []
    shown = _ClaimsShown(continued=measured_true_value(col.runs), battles=fights_battles(col.runs))
    for env, methods in groups(col.runs).items():
        lines = [f"**{task_label(env)}**"]
        if not _arms_of(methods, "qmix"):
            lines.append("- no QMIX runs: the claims against QMIX cannot be checked.")
        for a in [x for p in ("qmix", "res_qmix", "re_qmix", "s_qmix") for x in _arms_of(methods, p)]:
            lines.extend(_bias_lines(methods[a], label(a), confidence, window, shown.continued))
        for pa, pb in ABLATION_PAIRS:
            for a in _arms_of(methods, pa):
                for b in _arms_of(methods, pb):
                    lines.extend(_pair_lines(methods[a], methods[b], label(a), label(b), confidence, window, shown))
        for preset in dict.fromkeys(arm_preset(a) for a in methods):
            first, *others = _arms_of(methods, preset)
            for a in others:
                lines.extend(_pair_lines(methods[a], methods[first], label(a), label(first), confidence, window, shown))
        returns = {a: mean_ci(second_half_values(methods[a], "test_return_mean"), confidence)
                   for a in ABLATION[0] if a in methods}  # the QMIX family, each (mean, half-width, n)
        if len(returns) >= 3:
            order = sorted(returns, key=lambda a: -returns[a][0])
            lines.append("- Ablation order by 2nd-half mean greedy test return: " + " > ".join(
                f"{label(a)} {_pm(*returns[a][:2])}" for a in order)
                + " (the paper's figure 10: RES-QMIX best; the pairwise intervals above say which gaps are distinguishable).")
        out.append("\n".join(lines))
    return out


def _arms_of(methods: dict[str, list[Run]], preset: str) -> list[str]:
    """The arms of ``preset`` among ``methods`` (its name alone when its runs share every setting)."""
    return [a for a in methods if arm_preset(a) == preset]


@dataclass(frozen=True)
class _ClaimsShown:
    """Which optional lines the claims list has: the continued value's (some run measured it) and
    the win rate's (the runs fought battles)."""
    continued: bool
    battles: bool


def _bias_lines(rs: Sequence[Run], name: str, confidence: float, window: int, continued: bool) -> list[str]:
    """One arm's bias against the cut return and (if ``continued``) against the continued value:
    the 2nd-half mean and the last round's, each with its verdict."""
    b_fin = mean_ci(final_values(rs, "bias", window), confidence)
    b_half = mean_ci(second_half_values(rs, "bias"), confidence)
    nb_half = mean_ci(second_half_values(rs, "normalized_bias"), confidence)
    lines = [f"- {name} ({len(rs)} seed{'s' if len(rs) != 1 else ''}): bias vs the cut return (estimate - true return) over the 2nd half of training "
             f"{_pm(*b_half[:2])}, {_sign_verdict(*b_half[:2])} (normalized {_pm(*nb_half[:2])}); "
             f"at the last test round {_pm(*b_fin[:2])}, {_sign_verdict(*b_fin[:2])}."]
    if not continued:
        return lines
    v_fin = mean_ci(final_values(rs, "bias_value", window), confidence)
    v_half = mean_ci(second_half_values(rs, "bias_value"), confidence)
    nv_half = mean_ci(second_half_values(rs, "normalized_bias_value"), confidence)
    if v_fin[2] == 0:
        lines.append("  Bias vs the continued value: n/a (no run logged true_value).")
    else:
        seeds = f" ({v_fin[2]} of {len(rs)} seeds)" if v_fin[2] < len(rs) else ""
        lines.append(f"  Bias vs the continued value (estimate - true value){seeds} over the 2nd half "
                     f"{_pm(*v_half[:2])}, {_sign_verdict(*v_half[:2])} (normalized {_pm(*nv_half[:2])}); "
                     f"at the latest round that measured it {_pm(*v_fin[:2])}, {_sign_verdict(*v_fin[:2])}.")
    return lines


def _pair_lines(ra: Sequence[Run], rb: Sequence[Run], la: str, lb: str, confidence: float, window: int,
                shown: _ClaimsShown) -> list[str]:
    """Method A minus method B, 2nd half of training (and the final round for the rates and
    returns): the bias vs both baselines (the continued value's if ``shown``), the test win rate (if
    ``shown``), the greedy test return and the epsilon-greedy training return."""
    def diff(key: str, final: bool = False) -> tuple[float, float]:
        pick = (lambda rs: final_values(rs, key, window)) if final else (lambda rs: second_half_values(rs, key))
        return welch_diff_ci(pick(ra), pick(rb), confidence)

    hi, lo = f"{la} higher", f"{la} lower"
    out = []
    d, h = diff("bias")
    out.append(f"- {la} bias minus {lb} bias, vs the cut return (2nd half): {_pm(d, h)} ({_diff_verdict(d, h, hi, lo)}).")
    if shown.continued:
        d, h = diff("bias_value")
        out.append(f"- {la} bias minus {lb} bias, vs the continued value (2nd half): "
                   + (f"{_pm(d, h)} ({_diff_verdict(d, h, hi, lo)})." if np.isfinite(d) else "n/a (true_value not logged by both)."))
    rates = ((BATTLE_WON_KEY, "test win rate"),) if shown.battles else ()
    for key, name in (*rates, ("test_return_mean", "greedy test return"), ("return_mean", "training return (ε-greedy)")):
        d1, h1 = diff(key, final=True)
        d2, h2 = diff(key)
        out.append(f"- {la} {name} minus {lb}'s: final {_pm(d1, h1)} ({_diff_verdict(d1, h1, hi, lo)}), "
                   f"2nd-half mean {_pm(d2, h2)} ({_diff_verdict(d2, h2, hi, lo)}).")
    return out


def _sign_verdict(m: float, h: float) -> str:
    """A bias m ± h against 0 (stats.interval_side), in words."""
    if not np.isfinite(m):
        return "no data"
    side = interval_side(m, h)
    if side is None:
        return "over (one seed, no interval)" if m > 0 else "under (one seed, no interval)"
    return {1: "overestimation (interval above 0)", -1: "underestimation (interval below 0)",
            0: "not distinguishable from 0 (interval contains 0)"}[side]


def _diff_verdict(d: float, h: float, pos: str, neg: str) -> str:
    """A difference d ± h (stats.interval_side), in words: ``pos`` / ``neg`` the direction's names."""
    if not np.isfinite(d):
        return "no data"
    side = interval_side(d, h)
    if side is None:
        return f"{pos if d > 0 else neg}, no interval"
    return {1: f"{pos}, interval excludes 0", -1: f"{neg}, interval excludes 0",
            0: "not distinguishable: the interval contains 0"}[side]


def _figures(col: Collection, fig_dir: Path, confidence: float, log_scale: bool, smooth: int) -> list[tuple[str, Path, str]]:
    """Draw the figures into fig_dir: (title, path, caption) of each."""
    continued = measured_true_value(col.runs)
    figs: list[tuple[str, Path, str]] = []
    figs.append(("Learning curves (greedy test return)", fig_learning_curves(col, fig_dir / "learning_curves.png", confidence, smooth=smooth),
                 f"Mean greedy test return (ε = 0, `test_nepisode` episodes per test round) over seeds with the "
                 f"{level_text(confidence)} confidence band, per task and method."))
    if fights_battles(col.runs):
        figs.append(("Test win rate", fig_learning_curves(col, fig_dir / "win_rate.png", confidence, key=BATTLE_WON_KEY,
                                                          ylabel="test win rate", smooth=smooth, bounds=(0.0, 1.0)),
                     f"The share of the greedy test episodes of each test round won (SMAC's test win rate), mean over "
                     f"seeds with the {level_text(confidence)} confidence band (cut to [0, 1])."))
    figs.append(("Learning curves (training return, ε-greedy)",
                 fig_learning_curves(col, fig_dir / "training_curves.png", confidence, key="return_mean",
                                     ylabel="training return (ε-greedy)", smooth=smooth),
                 "Mean return of the training episodes (ε-greedy, ε annealed to its floor, then at it) of each "
                 "`log_interval`, over seeds."
                 + (" The authors' runner skips test runs on MPE, so the paper's MPE curves are most likely this "
                    "return, not the greedy one." if any(r.suite in PARTICLE_SUITES for r in col.runs)
                    else "")))
    figs.append(("Value estimates against both baselines (paper's figure 9)",
                 fig_value_estimates(col, fig_dir / "value_estimates.png", confidence, smooth=smooth),
                 "Solid: the mixer's Q_tot of the joint actions taken in greedy test episodes; dashed: the "
                 f"true return cut at {limit_text(col.runs)} (the discounted return collected from the same steps up to "
                 "the limit; the gap to it is the bias vs the cut return)"
                 + ("; dotted with markers: the true value of the same episodes continued past the limit, measured "
                    "only in every `true_value_interval`-th test round (the gap to it is the bias vs the continued "
                    "value, the overestimation itself)." if continued else ".")))
    if log_scale:
        figs.append(("Value estimates, symmetric log scale",
                     fig_value_estimates(col, fig_dir / "value_estimates_log.png", confidence, log_scale=True, smooth=smooth), ""))
    figs.append(("Normalized bias", fig_normalized_bias(col, fig_dir / "normalized_bias.png", confidence, log_scale, smooth),
                 ("Top row: bias" if continued else "Bias") + " vs the cut return, (q_estimate - true_return) / "
                 "|true_return|, at each test round (includes the time-limit bootstrapping effect)"
                 + ("; bottom row: bias vs the continued value, (q_estimate - true_value) / |true_value|, at the "
                    "rounds that measured true_value (markers)" if continued else "")
                 + ". Undefined, so absent, where the baseline is 0."))
    figs.append(("Mean normalized return across tasks (paper's figure 7)",
                 fig_normalized_returns(col, fig_dir / "normalized_returns.png", confidence, smooth),
                 "Each task's test returns min-max normalized with the minimum and maximum of the methods' mean "
                 "curves in that task, then averaged over tasks."))
    abl = fig_ablation(col, fig_dir / "ablation.png", confidence, smooth)
    if abl is not None:
        figs.append(("Ablation RES / RE / S / QMIX (paper's figure 10)", abl,
                     "Top: greedy test return; " + ("middle: bias of the value estimate vs the cut return; bottom: vs "
                                                    "the continued value (markers: the rounds that measured it)."
                                                    if continued else "bottom: bias of the value estimate vs the cut return.")))

    return figs


def _runs_section(col: Collection) -> list[str]:
    """## Runs: what is present, missing and incomplete."""
    L: list[str] = []
    g = groups(col.runs)
    L.append("## Runs")
    L.append("")
    if not col.runs:
        L.append("No runs with metrics found.")
    for env, methods in g.items():
        L.append(f"- {task_label(env)} (`{env}`): " + "; ".join(
            f"{label(a)} seeds {','.join(str(r.seed) for r in rs)} (t_env {min(r.t_env for r in rs)}"
            + (f"-{max(r.t_env for r in rs)}" if min(r.t_env for r in rs) != max(r.t_env for r in rs) else "") + ")"
            for a, rs in methods.items()))
    incomplete = [r for r in col.runs if not r.finished]
    if col.missing:
        L.append("")
        L.append(f"**Missing runs ({len(col.missing)})**, expected but without data:")
        for m in col.missing:
            L.append(f"- {m.get('env')} / {m.get('algo')} / seed {m.get('seed')}: {m['why']} (`{m['dir']}`)")
    if incomplete:
        L.append("")
        L.append(f"**Incomplete runs ({len(incomplete)})**, included up to the step they reached "
                 "(curves average the seeds present at each step):")
        for r in incomplete:
            L.append(f"- {r.task} / {r.arm} / seed {r.seed}: t_env {r.t_env} of {r.t_max}")
    if not col.missing and not incomplete and col.runs:
        L.append("")
        L.append("All expected runs are present and finished.")
    L.append("")

    return L


def _resumes_section(col: Collection) -> list[str]:
    """## Starts and resumes: every run's segments (provenance.run_segments) with their commits,
    so that no resume goes unmentioned; the runs that never resumed in one line per commit."""
    resumed, once, unrecorded = [], {}, {}
    for r in col.runs:
        segments = run_segments(r.config.get("_meta"), r.t_env)
        if segments is None:
            unrecorded.setdefault((r.task, r.arm), []).append(r.seed)
        elif len(segments) > 1 or segments[0].start != 0:
            resumed.append((r, segments))
        else:
            once.setdefault(segments[0].commit, []).append(r)
    L = ["## Starts and resumes", ""]
    L.append(f"{len(resumed)} of {len(col.runs)} runs were resumed. A segment is what one process trained: from "
             "the run's start or a resume to the checkpoint the next resume continued from (rows a stopped process "
             "had logged past that checkpoint were dropped, and those steps trained again), on the commit it ran.")
    L.append("")
    for r, segments in resumed:
        first = "" if segments[0].start == 0 else " (its earlier starts are not recorded)"
        commits = {s.commit for s in segments}
        spans = ", ".join(f"{s.start}–{s.stop}" + ("" if len(commits) == 1 else f" on `{s.commit}`") for s in segments)
        L.append(f"- {r.task} / {r.arm} / seed {r.seed}{first}: resumed at t_env "
                 + ", ".join(str(s.start) for s in segments[1:]) + f"; segments {spans}"
                 + (f", all on `{segments[0].commit}`" if len(commits) == 1 else "") + ".")
    for commit, runs in once.items():
        who = f"All {len(runs)} runs" if len(runs) == len(col.runs) > 1 else f"{len(runs)} run{'s' if len(runs) != 1 else ''}"
        L.append(f"- {who} in one segment from t_env 0, never resumed, on `{commit}`"
                 + (f": {', '.join(f'{r.task} / {r.arm} / seed {r.seed}' for r in runs)}" if len(runs) <= 3 else "") + ".")
    if unrecorded:
        L.append("- Not recorded (written before res-train recorded its starts and resumes): " + "; ".join(
            f"{task} / {arm} seed{'s' if len(seeds) > 1 else ''} {','.join(map(str, seeds))}"
            for (task, arm), seeds in unrecorded.items()) + ".")
    L.append("")
    return L


def _settings_section(col: Collection) -> list[str]:
    """## Settings: shared and per-method settings, versions, the code's commits."""
    L: list[str] = []
    common, per_method = _common_settings(col.runs)
    if common:
        L.append("## Settings")
        L.append("")
        L.append("Shared by every run: " + ", ".join(f"`{k}={json.dumps(v)}`" for k, v in common.items()) + ".")
        L.append("")
        if per_method:
            L.append("Per task and method (several values: the seeds of that group differ):")
            for (env, a), d in per_method.items():
                L.append(f"- {task_label(env)}, {label(a)} (`{a}`): " + ", ".join(
                    f"`{k}={json.dumps(v[0]) if len(v) == 1 else ' | '.join(json.dumps(x) for x in v)}`"
                    for k, v in sorted(d.items())))
            L.append("")
        metas = [r.config.get("_meta", {}) for r in col.runs]
        if metas and metas[0]:
            v = metas[0].get("versions", {})
            L.append("Versions: " + ", ".join(f"{k} {val}" for k, val in v.items())
                     + f"; torch threads per run {metas[0].get('torch_threads')}; {metas[0].get('platform', '')}.")
            L.append("")
        if metas:
            L.append("Code: the runs came from res_core commit(s) " + ", ".join(f"`{c}`" for c in describe_commits(metas))
                     + " (every start and resume of every run; `unrecorded`: written before runs recorded their commit, or not run from a checkout).")
            L.append("")

    return L


#: The final and second-half tables' columns: metric key -> header (``_table_columns`` picks them).
VALUE_COLUMNS = {BATTLE_WON_KEY: "test win rate", "test_return_mean": "greedy test return",
                 "return_mean": "training return (ε-greedy)", "q_estimate": "estimate Q_tot", "true_return": "true return (cut)",
                 "bias": "bias vs cut return", "normalized_bias": "normalized", "true_value": "true value (continued)",
                 "bias_value": "bias vs continued value", "normalized_bias_value": "normalized"}


def _table_columns(runs: Sequence[Run]) -> list[str]:
    """The tables' columns: the win rate only for runs that fight battles, the continued value's
    only when some run measured it (a column of n/a in every row says nothing the text does not)."""
    left_out = set() if fights_battles(runs) else {BATTLE_WON_KEY}
    if not measured_true_value(runs):
        left_out |= set(TRUE_VALUE_KEYS)
    return [k for k in VALUE_COLUMNS if k not in left_out]


def _value_notes(col: Collection, final_window: int) -> list[str]:
    """Which test round the value-based columns come from, and the runs without them and why."""
    L: list[str] = []
    missing_value = _value_missing_lines(col)
    if not measured_true_value(col.runs):
        L.append("No run logged the continued value (`true_value`), so the tables have no columns for it. Why:")
        L.extend(missing_value)
        return L
    L.append("The value-based columns (true value, bias vs continued value) are taken at each run's latest test "
             f"round{'s' if final_window > 1 else ''} that measured `true_value` (it is measured only every "
             "`true_value_interval`-th round and at the end; the other rows log null).")
    stale = [(r, r.series("true_value")[0][-1], r.series("q_estimate")[0][-1]) for r in col.runs
             if r.has_true_value and r.series("q_estimate")[0].size
             and r.series("true_value")[0][-1] < r.series("q_estimate")[0][-1]]
    if stale:
        L.append("In these runs the latest round that measured `true_value` is before the last test round "
                 "(its last round was not a measuring one), so their value-based columns are from that earlier step:")
        L.extend(f"- {r.task} / {r.arm} / seed {r.seed}: true_value at t_env {int(tv_t)}, last test round at "
                 f"t_env {int(q_t)}" for r, tv_t, q_t in stale)
    if missing_value:
        L.append("")
        n_missing = sum(not r.has_true_value for r in col.runs)
        L.append(f"**n/a**: {n_missing} of {len(col.runs)} runs logged no `true_value`, so their value-based "
                 "columns are n/a (or average the other seeds, as noted). Why:")
        L.extend(missing_value)
    return L


def _figures_text(runs: Sequence[Run]) -> str:
    """Which baseline each figure draws."""
    if not measured_true_value(runs):
        return (" In the figures, the value estimates show Q_tot with the cut return (dashed), and the normalized "
                "bias and the ablation's bias are vs the cut return.")
    return (" In the figures, the value estimates show Q_tot with both baselines (dashed: cut return; dotted with "
            "markers: continued value); the normalized-bias figure shows the bias vs the cut return in its top row "
            "and vs the continued value in its bottom row; the ablation's bias is vs the cut return.")


def _values_section(col: Collection, confidence: float, final_window: int) -> list[str]:
    """The baselines, the final and second-half tables, and the paper's claims."""
    pct = level_text(confidence)
    L: list[str] = []
    table = final_table(col, confidence, final_window)
    which = "last test round" if final_window == 1 else f"mean of the last {final_window} test rounds"
    L.append("## Two baselines: which bias is which")
    L.append("")
    L.append(baselines_text(col.runs) + _figures_text(col.runs))
    L.append("")
    L.append("## Final values")
    L.append("")
    L.append(f"Per run the {which}; mean ± half-width of the {pct} Student-t confidence interval over seeds.")
    L.append("")
    cols = _table_columns(col.runs)
    head = " | ".join(VALUE_COLUMNS[k] for k in cols)
    L.append(f"| task | method | seeds | t_env | {head} |")
    L.append("|---|---|---|---|" + "---|" * len(cols))
    for row in table:
        t_env = str(row["t_env_min"]) if row["t_env_min"] == row["t_env_max"] else f"{row['t_env_min']}-{row['t_env_max']}"
        L.append(f"| {task_label(row['env'])} | {label(row['arm'])} | {row['n']} | {t_env} | "
                 + " | ".join(_cell(row[k], row["n"], row[k + "_non_finite"]) for k in cols) + " |")
    L.append("")
    L.extend(_value_notes(col, final_window))
    L.append("")
    continued = (", for the continued value over the rounds that measured it" if measured_true_value(col.runs) else "")
    L.append(f"Averaged over each run's test rounds in the second half of training (t_env >= t_max / 2), less noisy "
             f"than a single round (normalized bias here: mean bias / |mean baseline| per run{continued}); same {pct} "
             "intervals:")
    L.append("")
    L.append(f"| task | method | {head} |")
    L.append("|---|---|" + "---|" * len(cols))
    for row in table:
        L.append(f"| {task_label(row['env'])} | {label(row['arm'])} | "
                 + " | ".join(_cell(row[k + "_2nd_half"], row["n"], row[k + "_2nd_half_non_finite"]) for k in cols) + " |")
    L.append("")
    L.append("## The paper's claims against these runs")
    L.append("")
    L.append(f"Computed from the tables above (differences: {pct} Welch t-intervals over seeds).")
    L.append("")
    L.extend(c + "\n" for c in _claims(col, confidence, final_window))
    L.extend(report_claims(col, confidence, final_window))
    return L


def _figures_section(figs: list[tuple[str, Path, str]], smooth: int) -> list[str]:
    if not figs:
        return []
    L: list[str] = []
    L.append("## Figures")
    L.append("")
    if smooth > 1:
        L.append(f"Every run's curve is a centred moving average over {smooth} logged points before the seeds are "
                 "aggregated (`--smooth`); the tables are not smoothed.")
        L.append("")
    for name, path, caption in figs:
        L.append(f"### {name}")
        L.append("")
        L.append(f"![{name}]({FIG_DIR}/{path.name})")
        L.append("")
        if caption:
            L.append(caption)
            L.append("")
    return L


def _method_section(col: Collection, confidence: float) -> list[str]:
    pct = level_text(confidence)
    L: list[str] = []
    L.append("## How the numbers are computed")
    L.append("")
    L.append("Curves are aligned on `t_env` (each run linearly interpolated on the union of logged steps, inside its own "
             f"range only), averaged over the seeds present at each step, with the {pct} Student-t interval "
             f"mean ± {quantile_text(confidence)}·s/√n. `q_estimate` / `true_return` come from the greedy test episodes of "
             "`res-train`: the mixer's Q_tot of each taken joint action against the discounted return collected "
             f"from that step up to {limit_text(col.runs)} (the paper's section 4 measure); `true_value` is the discounted "
             "return from the same steps over the episode continued past the limit with the same greedy policy "
             "(paper suite, every `true_value_interval`-th test round and the last), `bias_value` = q_estimate − true_value.")
    L.append("")
    return L


def write_report(paths: Sequence[str | Path], out: Optional[Path] = None, *, log_scale: bool = False,
                 confidence: float = 0.95, final_window: int = 1, notes: Optional[str] = None,
                 title: Optional[str] = None, command: Optional[str] = None, smooth: int = 1) -> Path:
    """Write OUT/REPORT.md and OUT/figures/*.png; return the REPORT.md path. ReportInputError
    (nothing written) when no run in ``paths`` has a metrics row."""
    col = collect(paths)
    if not col.runs:  # before anything is written: no figure of nothing, no REPORT.md of nothing
        raise ReportInputError(no_runs_message(col))
    out = Path(out) if out is not None else Path(paths[0])
    fig_dir = out / FIG_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    figs = _figures(col, fig_dir, confidence, log_scale, smooth)
    L = [f"# {title or 'Results'}", "",
         f"Generated by `res-report` on {_dt.datetime.now().isoformat(timespec='seconds')} from "
         + ", ".join(f"`{s}`" for s in col.sources) + "."]
    if command:
        L.append(f"Regenerate with `{command}`.")
    L.append("")
    if notes:
        L += [notes.rstrip(), ""]
    L += _runs_section(col) + _resumes_section(col) + _settings_section(col)
    if col.runs:
        L += _values_section(col, confidence, final_window)
    if fights_battles(col.runs):
        L += by_fifth_section(col, confidence)
    L += _figures_section(figs, smooth) + _method_section(col, confidence)
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPORT
    path.write_text("\n".join(L))
    return path
