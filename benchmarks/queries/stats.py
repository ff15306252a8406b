"""The statistics bench-queries reports: bootstrap intervals of the mean and IQM, the probability
of improvement, paired seed-by-seed differences with the sign-flip test, Holm's correction and
the verdict it gives, and Spearman's rank correlation with its interval."""

from __future__ import annotations

import math

import numpy as np

from .curves import final_scores, return_at, scored_by_success
from .runner import Run

BOOTSTRAP_REPS = 10_000  # fewer make the endpoints of a five-seed interval move with the draw


def interval(scores: np.ndarray, statistic: str, seed: int = 0) -> tuple[float, float, float]:
    """The statistic over seeds (mean, or IQM: the mean of the middle half) and its 95% percentile
    bootstrap interval (scipy; with one task this is rliable's stratified bootstrap)."""
    from scipy import stats

    fn = np.mean if statistic == "mean" else (lambda x, axis=-1: stats.trim_mean(x, 0.25, axis=axis))
    value = float(fn(scores))
    if len(scores) < 2:
        return value, math.nan, math.nan
    if np.ptp(scores) == 0:  # every seed alike (a success rate of 0 on each): every resample is too
        return value, value, value
    ci = stats.bootstrap(
        (scores,), fn, n_resamples=BOOTSTRAP_REPS, method="percentile", random_state=np.random.default_rng(seed)
    ).confidence_interval
    return value, float(ci.low), float(ci.high)


def poi(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """P(A > B) over all pairs of a run of each along the last axis, ties a half."""
    diff = a[..., :, None] - b[..., None, :]
    return ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(-1, -2))


def probability_of_improvement(x: np.ndarray, y: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """P(X > Y) for a run of each (ties count a half: the Mann-Whitney U over n m, as rliable
    computes it), with a 95% percentile bootstrap interval resampling each side's seeds."""
    if len(x) < 2 or len(y) < 2:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    draws = poi(
        x[rng.integers(0, len(x), (BOOTSTRAP_REPS, len(x)))], y[rng.integers(0, len(y), (BOOTSTRAP_REPS, len(y)))]
    )
    return float(poi(x, y)), float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (one method set against several):
    the k-th smallest times (m - k + 1), made monotone, capped at 1; in the input's order."""
    p = np.asarray(p_values, dtype=np.float64)
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate(p[order] * (len(p) - np.arange(len(p)))))
    out = np.empty_like(adjusted)
    out[order] = adjusted
    return [float(x) for x in out]


def verdict(mean_difference: float, p_ahead: float, p_behind: float, alpha: float = 0.05) -> str:
    """The word a comparison earns: resolved only where the corrected one-sided test says so."""
    if p_ahead < alpha:
        return "ahead (resolved)"
    if p_behind < alpha:
        return "behind (resolved)"
    if mean_difference == 0:
        return "no difference"
    return "leans ahead" if mean_difference > 0 else "leans behind"


def sign_flip_p(differences: np.ndarray) -> float:
    """One-sided p-value of a paired comparison: the share of the 2^n ways of flipping the
    differences' signs (each pair's two runs exchangeable if the schemes do not differ) whose mean
    is at least the observed one; exact up to 16 pairs, from 100,000 random patterns beyond."""
    d = np.asarray(differences, dtype=np.float64)
    if len(d) <= 16:
        signs = 1 - 2 * ((np.arange(2 ** len(d))[:, None] >> np.arange(len(d))) & 1)  # every +-1 pattern
    else:
        signs = np.random.default_rng(0).choice([-1.0, 1.0], size=(100_000, len(d)))
    return float(np.mean((signs * d).mean(axis=1) >= d.mean() - 1e-12))


def paired_stats(a: list[Run], b: list[Run], env: str, min_seeds: int = 2) -> tuple[np.ndarray, dict] | None:
    """a's final scores minus b's, seed by seed over the seeds both have: the differences (as an
    array and as text), their mean with a 95% bootstrap interval over seeds, the seeds a wins,
    the exact one-sided sign-flip p-value, and whether each pair's evaluations at 5000 steps
    are equal (the two runs shared their start, so the pairing was exact). None below
    `min_seeds` common seeds."""
    x, y = {r.seed: r for r in a}, {r.seed: r for r in b}
    seeds = sorted(set(x) & set(y))
    if len(seeds) < min_seeds:
        return None
    d = final_scores([x[s] for s in seeds]) - final_scores([y[s] for s in seeds])
    success = scored_by_success(env)
    digits = 3 if success else 1
    low = high = math.nan
    if len(d) >= 2:
        draws = d[np.random.default_rng(0).integers(0, len(d), (BOOTSTRAP_REPS, len(d)))].mean(axis=1)
        low, high = round(float(np.percentile(draws, 2.5)), digits), round(float(np.percentile(draws, 97.5)), digits)
    shared = [return_at(x[s], 5000) == return_at(y[s], 5000) for s in seeds]
    return d, {
        "seeds": len(seeds),
        "differences": " ".join(f"{v:.{2 if success else 0}f}" for v in d),
        "mean_difference": round(float(d.mean()), digits),
        "ci_low": low,
        "ci_high": high,
        "wins": int((d > 0).sum()),
        "sign_flip_p": round(sign_flip_p(d), 4),
        "first_5000_steps_shared": all(shared),
        # seed by seed: which pairs crossed hosts, and the wins among those that did not
        "seeds_compared": " ".join(map(str, seeds)),
        "other_host_seeds": " ".join(str(s) for s, same in zip(seeds, shared) if not same),
        "one_host_pairs": sum(shared),
        "one_host_wins": int(sum(v > 0 for v, same in zip(d, shared) if same)),
    }


def rank_correlation(
    x: np.ndarray, y: np.ndarray, seed: int = 0, bootstrap: bool = True
) -> tuple[float, float, float, float]:
    """Spearman's rho between paired values, its 95% percentile bootstrap interval (resampling
    the pairs; nans with bootstrap=False) and its p-value; nans with fewer than four pairs."""
    from scipy import stats

    if len(x) < 4 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan, math.nan, math.nan, math.nan
    result = stats.spearmanr(x, y)
    if not bootstrap:
        return float(result.statistic), math.nan, math.nan, float(result.pvalue)
    i = np.random.default_rng(seed).integers(0, len(x), (BOOTSTRAP_REPS, len(x)))
    low, high = np.nanpercentile(spearman_rows(x[i], y[i]), [2.5, 97.5])
    return float(result.statistic), float(low), float(high), float(result.pvalue)


def spearman_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman's rho of each row pair at once (Pearson's r of the rows' average ranks, as
    scipy's spearmanr computes it one pair at a time); nan for a row of one repeated value."""
    from scipy import stats

    rx, ry = (r - r.mean(axis=1, keepdims=True) for r in (stats.rankdata(x, axis=1), stats.rankdata(y, axis=1)))
    denominator = np.sqrt((rx**2).sum(axis=1) * (ry**2).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = (rx * ry).sum(axis=1) / denominator
    return np.where(denominator > 0, np.clip(rho, -1.0, 1.0), math.nan)
