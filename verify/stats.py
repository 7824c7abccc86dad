"""Group comparisons for the experiment (DESIGN §10 "Statistics"), straight from scipy.stats.

One-way ANOVA (``scipy.stats.f_oneway``), Tukey HSD (``scipy.stats.tukey_hsd``) and
Levene (``scipy.stats.levene``, median-centred, i.e. Brown–Forsythe) on named groups of
samples, e.g. ``{"dqn": final-50 shaped returns of every seed, "hybrid-d3qn": ...}``.

Degenerate tables are answered, not raised: fewer than two groups with data, or every
group constant, gives NaN statistics and a ``note`` saying why (scipy itself returns NaN
with a warning in the constant case; the note keeps the report readable).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats as st

from shieldkit.synthesis.errors import ConfigError


@dataclass(frozen=True)
class TukeyPair:
    """One pair of Tukey's table: ``diff`` = mean(a) − mean(b), with its p and 95 % CI."""

    a: str
    b: str
    diff: float
    pvalue: float
    low: float
    high: float


@dataclass(frozen=True)
class GroupStats:
    """ANOVA, Tukey HSD and Levene on the same groups (group order = insertion order)."""

    groups: tuple[str, ...]
    n: tuple[int, ...]
    means: tuple[float, ...]
    stds: tuple[float, ...]  # sample std (ddof = 1; NaN for a single sample)
    anova_f: float
    anova_p: float
    df_between: int
    df_within: int
    levene_w: float
    levene_p: float
    tukey: tuple[TukeyPair, ...]
    note: str = ""

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("groups", "n", "means", "stds", "anova_f", "anova_p",
                                             "df_between", "df_within", "levene_w", "levene_p", "note")}
        out["tukey"] = [vars(p) for p in self.tukey]
        return _json_safe(out)


def _json_safe(obj):
    """NaN/inf → None, tuples → lists, numpy scalars → floats, recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _clean(groups: Mapping[str, Sequence[float]]) -> dict[str, np.ndarray]:
    out = {}
    for name, vals in groups.items():
        a = np.asarray(vals, dtype=float).ravel()
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"statistics: group {name!r} has non-finite values")
        if a.size:
            out[str(name)] = a
    return out


def compare_groups(groups: Mapping[str, Sequence[float]]) -> GroupStats:
    """ANOVA + Tukey HSD + Levene on ``{name: samples}``; empty groups are dropped."""
    g = _clean(groups)
    names = tuple(g)
    arrays = [g[k] for k in names]
    n = tuple(int(a.size) for a in arrays)
    means = tuple(float(a.mean()) for a in arrays)
    stds = tuple(float(a.std(ddof=1)) if a.size > 1 else math.nan for a in arrays)
    k, total = len(arrays), sum(n)
    nan = math.nan
    base = dict(groups=names, n=n, means=means, stds=stds, df_between=max(k - 1, 0),
                df_within=max(total - k, 0))
    if k < 2:
        return GroupStats(**base, anova_f=nan, anova_p=nan, levene_w=nan, levene_p=nan, tukey=(),
                          note="fewer than two groups with data")
    if total - k < 1:
        return GroupStats(**base, anova_f=nan, anova_p=nan, levene_w=nan, levene_p=nan, tukey=(),
                          note="one sample per group: no within-group variance")
    if all(np.ptp(a) == 0 for a in arrays):
        # scipy returns NaN (0/0) here; say so instead of printing a warning per call
        return GroupStats(**base, anova_f=nan, anova_p=nan, levene_w=nan, levene_p=nan, tukey=(),
                          note="every group is constant: the tests are undefined")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        an = st.f_oneway(*arrays)
        lev = st.levene(*arrays)
        tk = st.tukey_hsd(*arrays)
    ci = tk.confidence_interval(confidence_level=0.95)
    pairs = tuple(
        TukeyPair(names[i], names[j], float(tk.statistic[i, j]), float(tk.pvalue[i, j]),
                  float(ci.low[i, j]), float(ci.high[i, j]))
        for i in range(k) for j in range(i + 1, k)
    )
    return GroupStats(**base, anova_f=float(an.statistic), anova_p=float(an.pvalue),
                      levene_w=float(lev.statistic), levene_p=float(lev.pvalue), tukey=pairs)


def final_window(values: Sequence[float], n: int = 50) -> np.ndarray:
    """The last ``n`` entries (all of them when there are fewer)."""
    a = np.asarray(values, dtype=float).ravel()
    if n < 1:
        raise ConfigError(f"statistics: window must be >= 1 episode, got {n}")
    return a[-n:]


def markdown(res: GroupStats, what: str) -> str:
    """A short Markdown block: the ANOVA/Levene line and Tukey's pairs."""
    def f(v: float, fmt: str = ".4g") -> str:
        return "n/a" if not math.isfinite(v) else format(v, fmt)

    lines = [f"**{what}** — groups: " + ", ".join(f"{g} (n={m})" for g, m in zip(res.groups, res.n, strict=True)), ""]
    if res.note:
        lines.append(f"Tests not defined: {res.note}.")
        return "\n".join(lines) + "\n"
    lines.append(f"- one-way ANOVA: F({res.df_between}, {res.df_within}) = {f(res.anova_f)}, "
                 f"p = {f(res.anova_p, '.3g')}")
    lines.append(f"- Levene (median-centred): W = {f(res.levene_w)}, p = {f(res.levene_p, '.3g')}")
    lines += ["", "| a | b | mean(a) − mean(b) | 95 % CI | Tukey p |", "|---|---|---:|---|---:|"]
    for p in res.tukey:
        lines.append(f"| {p.a} | {p.b} | {f(p.diff)} | [{f(p.low)}, {f(p.high)}] | {f(p.pvalue, '.3g')} |")
    return "\n".join(lines) + "\n"
