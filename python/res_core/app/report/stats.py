"""Statistics of the report: Student-t confidence intervals over seeds (scipy.stats.t).

The interval of a mean over n seeds at level c is mean +- t_{(1+c)/2, n-1} s / sqrt(n), s the sample
standard deviation (ddof = 1); a difference of two means uses Welch's interval with the
Welch-Satterthwaite degrees of freedom. Every text that names the level or the quantile is written
with :func:`level_text` / :func:`quantile_text`, so it follows ``--confidence``.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
from scipy import stats as _scipy_stats


def t_quantile(p: float, df: float) -> float:
    """The p-quantile of Student's t with ``df`` (> 0, possibly fractional) degrees of freedom.

    Raises ValueError for p outside (0, 1) or df <= 0 (scipy would return NaN).
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if not df > 0:
        raise ValueError(f"df must be > 0, got {df}")
    return float(_scipy_stats.t.ppf(p, df))


def t_cdf(t: float, df: float) -> float:
    """CDF of Student's t with ``df`` (> 0, possibly fractional) degrees of freedom."""
    if not df > 0:
        raise ValueError(f"df must be > 0, got {df}")
    return float(_scipy_stats.t.cdf(t, df))


def two_sided_quantile(confidence: float) -> float:
    """The t-quantile level of a two-sided interval at ``confidence``: (1 + confidence) / 2."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return 0.5 + confidence / 2.0


def level_text(confidence: float) -> str:
    """``confidence`` as a percentage for report texts: 0.95 -> '95%', 0.9 -> '90%', 0.975 -> '97.5%'."""
    return f"{100.0 * confidence:.10g}%"


def quantile_text(confidence: float, df: str = "n-1") -> str:
    """The quantile of the interval for report texts: 0.95 -> 't(0.975, n-1)', 0.9 -> 't(0.95, n-1)'."""
    return f"t({two_sided_quantile(confidence):.10g}, {df})"


def _finite(values: Sequence[float]) -> np.ndarray:
    """float64 (m,) of the finite, non-None entries of ``values``."""
    return np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, int]:
    """(mean, half-width, n) of the finite values (None and NaN dropped), half-width
    t_{(1+c)/2, n-1} s / sqrt(n). Half-width NaN for n < 2; mean NaN for n = 0."""
    v = _finite(values)
    n = int(v.size)
    if n == 0:
        return float("nan"), float("nan"), 0
    m = float(v.mean())
    if n < 2:
        return m, float("nan"), n
    s = float(v.std(ddof=1))
    return m, t_quantile(two_sided_quantile(confidence), n - 1) * s / math.sqrt(n), n


def welch_diff_ci(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """mean(a) - mean(b) and the half-width of its Welch t-interval, t_{(1+c)/2, df} sqrt(va + vb) with
    va = s_a^2 / n_a, vb = s_b^2 / n_b and df = (va + vb)^2 / (va^2 / (n_a - 1) + vb^2 / (n_b - 1)).
    NaN half-width when a side has < 2 finite values; 0 when both sides are constant."""
    a = _finite(a)
    b = _finite(b)
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan")
    d = float(a.mean() - b.mean())
    if a.size < 2 or b.size < 2:
        return d, float("nan")
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0:
        return d, 0.0
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    return d, t_quantile(two_sided_quantile(confidence), df) * se


def interval_side(m: float, h: float) -> Optional[int]:
    """Where the interval m ± h lies, the one rule of every verdict in the reports: +1 above 0
    (m − h > 0), −1 below 0 (m + h < 0), 0 when it contains 0; None when there is no interval (h
    NaN: one sample) or no mean."""
    if not np.isfinite(m) or not np.isfinite(h):
        return None
    return 1 if m - h > 0 else -1 if m + h < 0 else 0


def mean_ci_text(values: Sequence[float], confidence: float = 0.95, nd: int = 2) -> str:
    """The mean of the finite ``values`` and its t-interval (:func:`mean_ci`) as a table cell:
    '+m ± h (n=N)' with ``nd`` decimals and the sign always written; '+m (n=1)' for one value;
    '-' for none."""
    m, h, n = mean_ci(values, confidence)
    if n == 0:
        return "-"
    if not np.isfinite(h):
        return f"{m:+.{nd}f} (n={n})"
    return f"{m:+.{nd}f} ± {h:.{nd}f} (n={n})"


def diff_ci_text(a: Sequence[float], b: Sequence[float], confidence: float = 0.95, nd: int = 2,
                 verdict: bool = True) -> str:
    """mean(a) - mean(b) and its Welch half-width (:func:`welch_diff_ci`) as '+d ± h', followed, when
    ``verdict``, by ', distinguishable' where the interval excludes 0 (|d| > h) and
    ', not distinguishable' where it contains 0. 'no data' when a side has no finite value;
    '+d, no interval' when a side has one."""
    d, h = welch_diff_ci(a, b, confidence)
    if not np.isfinite(d):
        return "no data"
    if not np.isfinite(h):
        return f"{d:+.{nd}f}, no interval"
    text = f"{d:+.{nd}f} ± {h:.{nd}f}"
    if not verdict:
        return text
    return text + (", distinguishable" if interval_side(d, h) else ", not distinguishable")
