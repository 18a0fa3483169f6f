"""Bracketed rounds for the env benches: every side is timed between two runs of the raw simulator.

A round runs ``raw, side 1, raw, side 2, ..., side n, raw``. A side's overhead in that round is its time per step
over the mean of the two raw times just before and after it, minus 1, so a slow drift of the machine's speed (this
VM's rate moves by several % within seconds) hits both terms of every ratio alike. The figure reported is the median
over rounds, with a distribution-free 95 % confidence interval of that median (order statistics, :func:`median_ci`)
and the 25th and 75th percentiles as the spread of the rounds.

Imported by ``bench_metaworld_env.py`` and ``bench_robosuite_env.py`` (run as scripts from this folder).
"""
from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping


def bracketed_rounds(raw: Callable[[], float], sides: Mapping[str, Callable[[], float]], rounds: int) -> dict:
    """Run ``rounds`` bracketed rounds; ``raw()`` and each side return a rate (steps/s).

    Returns:
        ``{"raw": [raw rates], name: {"rates": [...], "overheads_pct": [...]}}``, one entry per round (``"raw"``
        holds every raw run, ``len(sides) + 1`` per round).

    Examples:
        >>> speeds = iter([100.0, 50.0, 200.0])  # raw, side, raw: the side's step time over the mean raw time
        >>> out = bracketed_rounds(lambda: next(speeds), {"side": lambda: next(speeds)}, 1)
        >>> out["side"]["overheads_pct"]  # 1/50 over mean(1/100, 1/200)
        [166.66666666666669]
    """
    out: dict = {"raw": []}
    for name in sides:
        out[name] = {"rates": [], "overheads_pct": []}
    for _ in range(rounds):
        before = raw()
        out["raw"].append(before)
        for name, side in sides.items():
            rate = side()
            after = raw()
            out["raw"].append(after)
            raw_time = (1.0 / before + 1.0 / after) / 2
            out[name]["rates"].append(rate)
            out[name]["overheads_pct"].append(100.0 * ((1.0 / rate) / raw_time - 1.0))
            before = after
    return out


def spread(values) -> tuple[float, float, float]:
    """``(median, 25th percentile, 75th percentile)`` of ``values`` (inclusive quartiles; a single value thrice).

    Examples:
        >>> spread([1.0, 2.0, 3.0, 4.0, 5.0])
        (3.0, 2.0, 4.0)
    """
    values = list(values)
    if len(values) < 2:
        return (values[0],) * 3
    q1, _, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return statistics.median(values), q1, q3


def median_ci(values, level: float = 0.95) -> tuple[float, float]:
    """A distribution-free confidence interval of the median of ``values``: ``(x_(j), x_(n+1-j))`` for the largest
    rank ``j`` with ``P(Binomial(n, 1/2) < j) <= (1 - level) / 2`` (at least ``level`` coverage for any continuous
    distribution of i.i.d. rounds). Fewer than 6 values cannot reach 95 %: then ``(min, max)``.

    Examples:
        >>> median_ci(range(1, 21))  # n = 20: the 6th and 15th order statistics
        (6, 15)
    """
    xs = sorted(values)
    n = len(xs)
    alpha = (1.0 - level) / 2
    j, below = 0, 0.0  # below = P(Binomial(n, 1/2) < j + 1)
    while True:
        below += math.comb(n, j) / 2 ** n
        if below > alpha:
            break
        j += 1
    if j == 0:
        return xs[0], xs[-1]
    return xs[j - 1], xs[n - j]
