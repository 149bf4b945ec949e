"""Statistics of the closed-loop study: t-intervals over training seeds, a crossed bootstrap.

A closed-loop result of one variant is a matrix ``Y[s, e]``: training seed ``s`` (a model)
on held-out episode ``e``. The same episodes are driven by every model, so seeds and
episodes are *crossed*, not nested; two sources of variation enter a mean:

* training seeds: :func:`t_interval` over the per-seed means (the episodes fixed), and
  :func:`welch_interval` for the difference of two variants' seed means;
* both: :func:`crossed_bootstrap` resamples seeds and episodes independently and applies
  the *same* episode resample to every seed (and, in :func:`crossed_bootstrap_diff`, to
  both variants), so the shared episodes are not counted as independent per seed.

numpy only (no scipy): :func:`t_quantile` inverts the Student-t CDF numerically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = [
    "Interval",
    "contrast_interval",
    "crossed_bootstrap",
    "crossed_bootstrap_contrast",
    "crossed_bootstrap_diff",
    "sign_test",
    "t_cdf",
    "t_interval",
    "t_quantile",
    "welch_interval",
]


class Interval(NamedTuple):
    """A point estimate with a two-sided interval; ``n`` = the number of units behind it."""

    mean: float
    low: float
    high: float
    n: int

    def as_dict(self) -> dict[str, float]:
        """JSON-friendly copy."""
        return {"mean": self.mean, "low": self.low, "high": self.high, "n": self.n}


def t_cdf(x: float, df: float) -> float:
    """The Student-t CDF with ``df`` (> 0, may be fractional) degrees of freedom.

    Through the regularised incomplete beta function, ``I_{df/(df+x^2)}(df/2, 1/2)``,
    evaluated by its continued fraction (Lentz), accurate to ~1e-12.
    """
    if df <= 0:
        raise ValueError(f"`df` must be > 0, got {df}")
    if x == 0:
        return 0.5
    z = df / (df + x * x)
    tail = 0.5 * _betainc(0.5 * df, 0.5, z)
    return 1.0 - tail if x > 0 else tail


def _betainc(a: float, b: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    log_front += a * math.log(x) + b * math.log1p(-x)
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _betainc(b, a, 1.0 - x)
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 500):
        for num in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * f / a


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (bisection on t_cdf).

    Example: ``t_quantile(0.975, 4)`` is 2.7764 (the 95 % two-sided value for 5 seeds).
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"`p` must be in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def t_interval(values: Sequence[float], level: float = 0.95) -> Interval:
    """Mean and t-interval of independent values (e.g. one mean per training seed).

    ``mean +- t_{(1+level)/2, n-1} * sd / sqrt(n)`` with the sample standard deviation
    (``ddof=1``). One value gives ``low = high = mean`` is not claimed: the interval is
    (-inf, inf) then, an honest "unknown"; no values give NaNs.
    """
    x = np.asarray(values, dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(x.mean())
    if n == 1:
        return Interval(mean, -math.inf, math.inf, 1)
    half = t_quantile(0.5 + level / 2.0, n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


def welch_interval(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Interval:
    """Interval of ``mean(a) - mean(b)`` for two independent samples (Welch-Satterthwaite).

    ``n`` is ``min(len(a), len(b))``. With fewer than two values on a side, or both
    variances zero, the interval is (-inf, inf) (zero spread is not evidence of none) unless
    the two samples are identical constants.
    """
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size == 0 or y.size == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    diff = float(x.mean() - y.mean())
    n = int(min(x.size, y.size))
    if x.size < 2 or y.size < 2:
        return Interval(diff, -math.inf, math.inf, n)
    va, vb = float(x.var(ddof=1)) / x.size, float(y.var(ddof=1)) / y.size
    se = math.sqrt(va + vb)
    if se == 0.0:
        return (
            Interval(diff, diff, diff, n) if diff == 0.0 else Interval(diff, -math.inf, math.inf, n)
        )
    df = (va + vb) ** 2 / (
        (va**2 / (x.size - 1) if va > 0 else 0.0) + (vb**2 / (y.size - 1) if vb > 0 else 0.0)
    )
    half = t_quantile(0.5 + level / 2.0, df) * se
    return Interval(diff, diff - half, diff + half, n)


def contrast_interval(
    groups: Sequence[Sequence[float]], weights: Sequence[float], level: float = 0.95
) -> Interval:
    """Interval of ``sum_k w_k * mean(groups[k])`` for independent groups (Satterthwaite).

    The generalisation of :func:`welch_interval` (``weights = (1, -1)``) to any linear
    contrast, e.g. the interaction ``(1, -1, -1, 1)`` of a 2 x 2 design: standard error
    ``sqrt(sum_k w_k^2 s_k^2 / n_k)``, degrees of freedom
    ``(sum_k v_k)^2 / sum_k v_k^2 / (n_k - 1)`` with ``v_k = w_k^2 s_k^2 / n_k``.

    ``n`` is the smallest group. A group with fewer than two values gives (-inf, inf);
    zero spread everywhere gives a point interval only when the estimate is exactly 0.
    """
    if len(groups) != len(weights) or not groups:
        raise ValueError(
            f"`groups` ({len(groups)}) and `weights` ({len(weights)}) must be equally long, >= 1"
        )
    xs = [np.asarray(g, dtype=np.float64) for g in groups]
    if any(x.size == 0 for x in xs):
        return Interval(math.nan, math.nan, math.nan, 0)
    est = float(sum(w * x.mean() for w, x in zip(weights, xs, strict=True)))
    n = int(min(x.size for x in xs))
    if any(x.size < 2 for x in xs):
        return Interval(est, -math.inf, math.inf, n)
    v = [w * w * float(x.var(ddof=1)) / x.size for w, x in zip(weights, xs, strict=True)]
    se = math.sqrt(sum(v))
    if se == 0.0:
        return Interval(est, est, est, n) if est == 0.0 else Interval(est, -math.inf, math.inf, n)
    df = sum(v) ** 2 / sum(vk**2 / (x.size - 1) for vk, x in zip(v, xs, strict=True) if vk > 0)
    half = t_quantile(0.5 + level / 2.0, df) * se
    return Interval(est, est - half, est + half, n)


def _as_matrix(y: np.ndarray | Sequence[Sequence[float]], name: str) -> np.ndarray:
    m = np.asarray(y, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] == 0 or m.shape[1] == 0:
        raise ValueError(f"`{name}` must be a non-empty (seeds, episodes) matrix, got {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"`{name}` holds non-finite values")
    return m


def _percentile_interval(stats: np.ndarray, point: float, level: float, n: int) -> Interval:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return Interval(point, float(lo), float(hi), n)


def crossed_bootstrap(
    y: np.ndarray | Sequence[Sequence[float]],
    *,
    n: int = 4000,
    level: float = 0.95,
    seed: int = 0,
) -> Interval:
    """Percentile interval of the grand mean of ``y[s, e]`` (seeds x the same episodes).

    Each replicate draws ``S`` seeds and ``E`` episodes with replacement, independently,
    and averages ``y[seeds][:, episodes]``: every resampled seed is scored on the same
    resampled episodes (a crossed design, Owen's "pigeonhole" bootstrap).

    Args:
        y: (S, E) per-seed, per-episode values (e.g. 0/1 success).
        n: replicates.
        level: interval level.
        seed: randomness of the resampling.

    Returns:
        :class:`Interval` with the grand mean and ``n = S`` (the seeds).
    """
    m = _as_matrix(y, "y")
    rng = np.random.default_rng(seed)
    s, e = m.shape
    rows = rng.integers(0, s, size=(n, s))
    cols = rng.integers(0, e, size=(n, e))
    # mean over the S x E resampled cells = (row weights) . m . (column weights)
    rw = np.stack([np.bincount(r, minlength=s) for r in rows]) / s
    cw = np.stack([np.bincount(c, minlength=e) for c in cols]) / e
    stats = np.einsum("bs,se,be->b", rw, m, cw)
    return _percentile_interval(stats, float(m.mean()), level, s)


def crossed_bootstrap_diff(
    a: np.ndarray | Sequence[Sequence[float]],
    b: np.ndarray | Sequence[Sequence[float]],
    *,
    n: int = 4000,
    level: float = 0.95,
    seed: int = 0,
) -> Interval:
    """Percentile interval of ``mean(a) - mean(b)`` on the same episodes (columns).

    The seeds of ``a`` and of ``b`` are different models and are resampled independently;
    the episodes are shared, so one episode resample is applied to both (the pairing that
    removes the episodes' common difficulty from the difference).

    Args:
        a: (Sa, E) values of variant A.
        b: (Sb, E) values of variant B, the same E episodes in the same column order.
        n: replicates.
        level: interval level.
        seed: resampling randomness.

    Returns:
        :class:`Interval` with ``n = min(Sa, Sb)``.
    """
    ma, mb = _as_matrix(a, "a"), _as_matrix(b, "b")
    if ma.shape[1] != mb.shape[1]:
        raise ValueError(f"`a` and `b` must share the episodes: {ma.shape} vs {mb.shape}")
    rng = np.random.default_rng(seed)
    sa, sb, e = ma.shape[0], mb.shape[0], ma.shape[1]
    ra = rng.integers(0, sa, size=(n, sa))
    rb = rng.integers(0, sb, size=(n, sb))
    cols = rng.integers(0, e, size=(n, e))
    wa = np.stack([np.bincount(r, minlength=sa) for r in ra]) / sa
    wb = np.stack([np.bincount(r, minlength=sb) for r in rb]) / sb
    cw = np.stack([np.bincount(c, minlength=e) for c in cols]) / e
    stats = np.einsum("bs,se,be->b", wa, ma, cw) - np.einsum("bs,se,be->b", wb, mb, cw)
    return _percentile_interval(stats, float(ma.mean() - mb.mean()), level, min(sa, sb))


def crossed_bootstrap_contrast(
    groups: Sequence[np.ndarray | Sequence[Sequence[float]]],
    weights: Sequence[float],
    *,
    n: int = 4000,
    level: float = 0.95,
    seed: int = 0,
) -> Interval:
    """Percentile interval of ``sum_k w_k * mean(groups[k])`` on the same episodes.

    :func:`crossed_bootstrap_diff` for any linear contrast: each group's seeds (its own
    models) are resampled independently, one episode resample is shared by all groups.

    Args:
        groups: (S_k, E) values of each group, the same E episodes in the same order.
        weights: the contrast's weight per group.
        n: replicates.
        level: interval level.
        seed: resampling randomness.

    Returns:
        :class:`Interval` with ``n`` = the smallest group's seeds.
    """
    if len(groups) != len(weights) or not groups:
        raise ValueError(
            f"`groups` ({len(groups)}) and `weights` ({len(weights)}) must be equally long, >= 1"
        )
    ms = [_as_matrix(g, f"groups[{k}]") for k, g in enumerate(groups)]
    e = ms[0].shape[1]
    if any(m.shape[1] != e for m in ms):
        raise ValueError(f"every group must share the episodes: {[m.shape for m in ms]}")
    rng = np.random.default_rng(seed)
    cols = rng.integers(0, e, size=(n, e))
    cw = np.stack([np.bincount(c, minlength=e) for c in cols]) / e
    stats = np.zeros(n)
    for w, m in zip(weights, ms, strict=True):
        s = m.shape[0]
        rows = rng.integers(0, s, size=(n, s))
        rw = np.stack([np.bincount(r, minlength=s) for r in rows]) / s
        stats += w * np.einsum("bs,se,be->b", rw, m, cw)
    point = float(sum(w * m.mean() for w, m in zip(weights, ms, strict=True)))
    return _percentile_interval(stats, point, level, min(m.shape[0] for m in ms))


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign-test p-value for ``wins`` against ``losses`` (ties dropped)."""
    k, m = int(wins), int(wins) + int(losses)
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(0, min(k, m - k) + 1)) / 2.0**m
    return float(min(1.0, 2.0 * tail))
