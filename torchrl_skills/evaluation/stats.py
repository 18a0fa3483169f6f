"""Honest statistics for Paper A's Table 1: intervals for success rates, T-CV and S-CV, and paired tests.

Table 1 reports, per method, the mean success over tasks and two coefficients of variation (T-CV across tasks,
S-CV across seeds; defined in :mod:`torchrl_skills.evaluation.metrics`) from 3 seeds × 20 epochs × a few rollouts.
Those numbers are noisy, so this module gives them error bars and tests:

* :func:`wilson_interval` — the Wilson score interval of one success rate ``k / n``.
* :func:`bootstrap_ci` — a percentile bootstrap of any statistic, optionally resampling whole clusters.
* :func:`table1_bootstrap` — a hierarchical bootstrap of a Table-1 row: within each task, resample seeds with
  replacement; within each drawn (task, seed, epoch) cell, resample its rollouts with replacement. Tasks and
  epochs are the fixed design and are not resampled. The statistics are exactly those of
  :meth:`ResultsTable.summary <torchrl_skills.evaluation.metrics.ResultsTable.summary>`.
* :func:`paired_test` — a paired comparison of two methods over matched units (e.g. per (task, seed) success):
  an exact sign-flip permutation test (Monte Carlo above ``exact_max_pairs`` pairs), a Wilcoxon signed-rank test
  (needs scipy) or a sign test.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §4.3 and Table 1.
    Wilson, "Probable inference, the law of succession, and statistical inference", JASA 1927.

Examples:
    >>> low, high = wilson_interval(3, 10)
    >>> type(low), low < 0.3 < high
    (<class 'float'>, True)
    >>> sorted(paired_test([0.5, 0.6, 0.7], [0.1, 0.2, 0.4]))
    ['exact', 'mean_diff', 'method', 'n_nonzero', 'n_pairs', 'p_value']
"""
from __future__ import annotations

import math
from collections import defaultdict
from statistics import NormalDist
from typing import Any, Callable, Iterable, Literal, Mapping, Sequence

import numpy as np

from torchrl_skills.evaluation.metrics import ResultsTable, SuccessRecord, ZeroMean

__all__ = ["wilson_interval", "bootstrap_ci", "table1_bootstrap", "paired_test"]

PairedMethod = Literal["permutation", "wilcoxon", "sign"]


def _check_confidence(confidence: float) -> float:
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must lie strictly between 0 and 1 (e.g. 0.95), got {confidence!r}")
    return float(confidence)


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


# ---------------------------------------------------------------------- one success rate
def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a success probability from ``successes`` out of ``n`` rollouts.

    The interval is the set of ``p`` with ``|k/n - p| <= z * sqrt(p (1 - p) / n)``, ``z`` the two-sided normal
    quantile; unlike the normal (Wald) interval it stays inside ``[0, 1]`` and is not empty at 0 or n successes.

    Args:
        successes: number of successful rollouts ``k``, ``0 <= k <= n``.
        n: number of rollouts, at least 1.
        confidence: coverage, e.g. 0.95.

    Returns:
        ``(low, high)`` floats, with ``low = 0`` when ``k = 0`` and ``high = 1`` when ``k = n``.

    Raises:
        ValueError: non-integer counts, ``n < 1``, ``k`` outside ``[0, n]`` or a confidence outside ``(0, 1)``.

    Examples:
        >>> wilson_interval(0, 10)[0], wilson_interval(10, 10)[1]
        (0.0, 1.0)
    """
    if not (_is_int(successes) and _is_int(n)):
        raise ValueError(f"wilson_interval needs integer counts, got successes={successes!r}, n={n!r}")
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval needs n >= 1 and 0 <= successes <= n, got successes={successes}, n={n}")
    z = NormalDist().inv_cdf(1.0 - (1.0 - _check_confidence(confidence)) / 2.0)
    p = successes / n
    denom = 1.0 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == n else min(1.0, center + half)
    return float(low), float(high)


# ---------------------------------------------------------------------- generic bootstrap
def bootstrap_ci(
    values,
    stat: Callable[[np.ndarray], float] = np.mean,
    n_boot: int = 10000,
    confidence: float = 0.95,
    seed: int = 0,
    cluster: Sequence[Any] | None = None,
) -> dict:
    """Percentile bootstrap interval of ``stat(values)``.

    Without ``cluster``, each replicate draws ``len(values)`` rows of ``values`` (along axis 0) with replacement.
    With ``cluster`` (one label per row), each replicate draws as many **clusters** as there are, with
    replacement, and concatenates all their rows; use it when rows are not independent, e.g. rollouts of one
    (task, seed) cell share a policy, so pass ``cluster=[(task, seed) of each rollout]``.

    Args:
        values: the data, an array-like whose first axis indexes the units.
        stat: maps a resampled array to a number (default ``np.mean``).
        n_boot: number of bootstrap replicates.
        confidence: coverage of the interval.
        seed: seed of the ``numpy.random.Generator``.
        cluster: optional per-row cluster labels (any hashables).

    Returns:
        ``{"estimate": stat(values), "low", "high", "n_boot", "confidence"}``; ``low`` / ``high`` are the
        ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the replicates.

    Raises:
        ValueError: no values, ``n_boot < 1``, a bad confidence or ``cluster`` of another length.

    Examples:
        >>> ci = bootstrap_ci([0, 1, 1, 0, 1], n_boot=200)
        >>> sorted(ci), ci["low"] <= ci["estimate"] <= ci["high"]
        (['confidence', 'estimate', 'high', 'low', 'n_boot'], True)
        >>> ci = bootstrap_ci([0, 1, 1, 1], cluster=["a", "a", "b", "b"], n_boot=200)
        >>> ci["low"], ci["high"]  # only two clusters: replicates are a+a, a+b or b+b
        (0.5, 1.0)
    """
    arr = np.asarray(values)
    if arr.ndim == 0 or arr.shape[0] == 0:
        raise ValueError(f"bootstrap_ci needs at least one value, got shape {arr.shape}")
    if not _is_int(n_boot) or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot!r}")
    confidence = _check_confidence(confidence)
    rng = np.random.default_rng(seed)
    n = arr.shape[0]
    reps = np.empty(n_boot, dtype=np.float64)
    if cluster is None:
        idx = rng.integers(0, n, size=(n_boot, n))
        for b in range(n_boot):
            reps[b] = stat(arr[idx[b]])
    else:
        labels = list(cluster)
        if len(labels) != n:
            raise ValueError(f"bootstrap_ci: {n} values but {len(labels)} cluster labels; pass one label per value")
        groups: dict[Any, list[int]] = defaultdict(list)
        for i, c in enumerate(labels):
            groups[c].append(i)
        members = [np.asarray(g) for g in groups.values()]
        draws = rng.integers(0, len(members), size=(n_boot, len(members)))
        for b in range(n_boot):
            reps[b] = stat(arr[np.concatenate([members[c] for c in draws[b]])])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(reps, [alpha, 1.0 - alpha])
    return {
        "estimate": float(stat(arr)),
        "low": float(low),
        "high": float(high),
        "n_boot": int(n_boot),
        "confidence": confidence,
    }


# ---------------------------------------------------------------------- Table 1
def _field(row, name, default=None):
    if isinstance(row, Mapping):
        return row.get(name, default)
    return getattr(row, name, default)


def _cells(records, method: str | None) -> dict[str, dict[Any, dict[Any, list[int]]]]:
    """``{task: {seed: {epoch: [successes, rollouts]}}}`` of one method."""
    rows = records.records if isinstance(records, ResultsTable) else list(records)
    methods = list(dict.fromkeys(_field(r, "method") for r in rows))
    if method is None:
        if len(methods) > 1:
            raise ValueError(f"table1_bootstrap: records hold several methods {methods}; pass method=...")
    elif method not in methods:
        raise ValueError(f"table1_bootstrap: no records for method={method!r} (methods: {methods})")
    cells: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(lambda: [0, 0])))
    for i, r in enumerate(rows):
        if method is not None and _field(r, "method") != method:
            continue
        missing = [f for f in ("task", "seed", "epoch", "success") if _field(r, f) is None]
        if missing:
            raise KeyError(
                f"table1_bootstrap: record {i} has no field(s) {missing}; each needs task, seed, epoch, success"
            )
        success = float(_field(r, "success"))
        n = int(_field(r, "num_rollouts", 0) or 0)
        n = n if n > 0 else 1
        k = success * n
        if not 0.0 <= success <= 1.0 or abs(k - round(k)) > 1e-6:
            raise ValueError(
                f"table1_bootstrap: record {i} has success={success} over num_rollouts={n}, which is not a count of "
                "successes; pass one record per rollout with success 0/1, or rates with their num_rollouts"
            )
        cell = cells[_field(r, "task")][_field(r, "seed")][_field(r, "epoch")]
        cell[0] += int(round(k))
        cell[1] += n
    if not cells:
        raise ValueError("table1_bootstrap: no records")
    return cells


def _cv(std: np.ndarray, mean: np.ndarray, zero_mean: ZeroMean) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        cv = std / mean
    return np.where(mean == 0.0, np.nan if zero_mean == "nan" else 0.0, cv)


def _table1_stats(seed_values: list[np.ndarray], *, ddof: int, zero_mean: ZeroMean) -> dict[str, np.ndarray]:
    """Mean success, T-CV and S-CV per replicate from ``[(B, num_seeds_of_task) per task]`` seed successes.

    The same definitions as :meth:`ResultsTable.summary`: task success = mean over seeds; Mean = mean over tasks;
    T-CV = std(task successes, ddof) / Mean; S-CV = mean over tasks with a defined CV of std(seeds, ddof) / mean.
    """
    task_means = np.stack([v.mean(axis=1) for v in seed_values], axis=1)  # (B, T)
    mean = task_means.mean(axis=1)
    b = task_means.shape[0]
    if task_means.shape[1] > ddof:
        tcv = _cv(task_means.std(axis=1, ddof=ddof), mean, zero_mean)
    else:
        tcv = np.full(b, np.nan)
    if min(v.shape[1] for v in seed_values) > ddof:
        cvs = np.stack([_cv(v.std(axis=1, ddof=ddof), v.mean(axis=1), zero_mean) for v in seed_values], axis=1)
        defined = ~np.isnan(cvs)
        count = defined.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            scv = np.where(count > 0, np.where(defined, cvs, 0.0).sum(axis=1) / count, np.nan)
    else:
        scv = np.full(b, np.nan)
    return {"mean_success": mean, "t_cv": tcv, "s_cv": scv}


def table1_bootstrap(
    records: ResultsTable | Iterable[Mapping[str, Any] | SuccessRecord],
    method: str | None = None,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    ddof: int = 1,
    zero_mean: ZeroMean = "nan",
    return_replicates: bool = False,
) -> dict:
    """Hierarchical-bootstrap intervals for one Table-1 row: mean success, T-CV and S-CV.

    **Data.** ``records`` are rollouts: mappings or objects with ``method``, ``task``, ``seed``, ``epoch`` and
    ``success`` (0/1). A record with ``num_rollouts = n > 0`` stands for ``n`` rollouts with ``success * n``
    successes, so a :class:`ResultsTable` whose rows carry ``num_rollouts`` works as is. Records sharing a
    (task, seed, epoch) are pooled into one cell with rate ``successes / rollouts``.

    **Point estimate.** Exactly :meth:`ResultsTable.summary` of the table with one row per cell holding that rate:
    each seed's success is the mean over its epochs, each task's the mean over its seeds; ``mean_success`` is the
    mean over tasks, ``t_cv`` the CV (std with ``ddof`` / mean) of the task successes and ``s_cv`` the per-task CV
    across seeds averaged over the tasks where it is defined (see :mod:`~torchrl_skills.evaluation.metrics`).

    **Replicates.** Within every task independently, draw as many seeds as it has, with replacement; for every
    drawn seed and each of its epochs, draw that cell's rollouts with replacement (for 0/1 outcomes this is
    exactly a Binomial(n, k/n) count, which is how it is computed). Each drawn seed copy gets its own rollout
    resample. Tasks and epochs are fixed (they are the benchmark's design, not samples), so the intervals speak
    to "other seeds and rollouts on these tasks".

    **Caveats.** The interval is the plain percentile interval, not bias-corrected. With 3 seeds per task the seed
    level has only 10 distinct resamples per task, and resampled seed sets repeat seeds, which shrinks the
    expected seed variance by ``(n-1)/n`` (std by about 0.82 for 3 seeds) while the rollout level adds noise: the
    S-CV interval is coarse and need not be centred on the estimate.
    Replicates where a CV is undefined (zero mean with ``zero_mean="nan"``) are left out of the quantiles and
    counted in ``n_undefined``.

    Args:
        records: per-rollout records (or a :class:`ResultsTable` with ``num_rollouts``).
        method: which method's records to use; needed when several are present.

    Keyword Args:
        n_boot: number of bootstrap replicates.
        confidence: coverage of the intervals.
        seed: seed of the ``numpy.random.Generator``.
        ddof: delta degrees of freedom of both CVs' std (1, as in Table 1).
        zero_mean: what a CV with zero mean gives, ``"nan"`` or ``"zero"`` (as in metrics.py).
        return_replicates: also return ``"replicates": {stat: float64 array [n_boot]}`` (e.g. for a histogram).

    Returns:
        ``{"mean_success": {...}, "t_cv": {...}, "s_cv": {...}, "n_boot", "confidence", "num_tasks",
        "num_seeds", "num_rollouts"}``, each statistic a dict ``{"estimate", "low", "high", "n_undefined"}``
        (``low`` / ``high`` are ``nan`` when no replicate is defined). ``num_seeds`` is the largest seed count of a
        task.

    Raises:
        ValueError: no records, several methods and no ``method``, a success that is not a count, bad settings.
        KeyError: a record without task / seed / epoch / success.

    Examples:
        >>> rows = [dict(method="skills", task=t, seed=s, epoch=1, success=int((s + r + len(t)) % 3 == 0))
        ...         for t in ("Bread", "Cereal") for s in range(3) for r in range(10)]
        >>> out = table1_bootstrap(rows, n_boot=100)
        >>> sorted(out["t_cv"]), out["num_tasks"], out["num_seeds"], out["num_rollouts"]
        (['estimate', 'high', 'low', 'n_undefined'], 2, 3, 60)
    """
    if not _is_int(n_boot) or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot!r}")
    if not _is_int(ddof) or ddof < 0:
        raise ValueError(f"ddof must be a non-negative integer, got {ddof!r}")
    if zero_mean not in ("nan", "zero"):
        raise ValueError(f"zero_mean must be 'nan' or 'zero', got {zero_mean!r}")
    confidence = _check_confidence(confidence)
    cells = _cells(records, method)
    name = method if method is not None else "_"

    # point estimate: metrics.py on the per-cell rates
    table = ResultsTable()
    for task, seeds in cells.items():
        for s, epochs in seeds.items():
            for e, (k, n) in epochs.items():
                table.add(method=name, task=str(task), seed=s, epoch=e, success=k / n, num_rollouts=n)
    point = table.summary(name, ddof=ddof, zero_mean=zero_mean)

    rng = np.random.default_rng(seed)
    seed_values = []
    for task, seeds in cells.items():
        seed_keys = list(seeds)
        epoch_keys = sorted({e for ep in seeds.values() for e in ep}, key=repr)
        counts = np.zeros((len(seed_keys), len(epoch_keys)), dtype=np.int64)
        rates = np.zeros_like(counts, dtype=np.float64)
        for i, s in enumerate(seed_keys):
            for j, e in enumerate(epoch_keys):
                if e in seeds[s]:
                    k, n = seeds[s][e]
                    counts[i, j], rates[i, j] = n, k / n
        draw = rng.integers(0, len(seed_keys), size=(n_boot, len(seed_keys)))  # seeds within task
        n_sel, p_sel = counts[draw], rates[draw]  # (B, S, E)
        k_sel = rng.binomial(n_sel, p_sel)  # rollouts within cell
        present = n_sel > 0
        epoch_rates = np.where(present, k_sel / np.maximum(n_sel, 1), 0.0)
        seed_values.append(epoch_rates.sum(axis=2) / present.sum(axis=2))
    reps = _table1_stats(seed_values, ddof=ddof, zero_mean=zero_mean)

    alpha = (1.0 - confidence) / 2.0
    out: dict = {}
    for stat, values in reps.items():
        finite = values[~np.isnan(values)]
        low, high = np.quantile(finite, [alpha, 1.0 - alpha]) if finite.size else (math.nan, math.nan)
        out[stat] = {
            "estimate": float(point[stat]),
            "low": float(low),
            "high": float(high),
            "n_undefined": int(values.size - finite.size),
        }
    out.update(
        n_boot=int(n_boot),
        confidence=confidence,
        num_tasks=int(point["num_tasks"]),
        num_seeds=int(point["num_seeds"]),
        num_rollouts=int(sum(n for seeds in cells.values() for ep in seeds.values() for _, n in ep.values())),
    )
    if return_replicates:
        out["replicates"] = reps
    return out


# ---------------------------------------------------------------------- paired tests
def _flatten(m: Mapping) -> dict:
    flat = {}
    for k, v in m.items():
        if isinstance(v, Mapping):
            for k2, v2 in v.items():
                flat[(k, k2)] = v2
        else:
            flat[k] = v
    return flat


def _paired_arrays(a, b) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(a, Mapping) != isinstance(b, Mapping):
        raise TypeError("paired_test: pass both a and b as mappings (matched by key) or both as sequences")
    if isinstance(a, Mapping):
        fa, fb = _flatten(a), _flatten(b)
        only_a, only_b = [k for k in fa if k not in fb], [k for k in fb if k not in fa]
        if only_a or only_b:
            raise ValueError(
                f"paired_test: units must match; only in a: {only_a[:5]}, only in b: {only_b[:5]}"
            )
        keys = list(fa)
        a, b = [fa[k] for k in keys], [fb[k] for k in keys]
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"paired_test needs two 1-D sequences of the same length, got shapes {x.shape} and {y.shape}")
    if x.size == 0:
        raise ValueError("paired_test needs at least one pair")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("paired_test: values must be finite (found nan or inf)")
    return x, y


def _all_signed_sums(d: np.ndarray) -> np.ndarray:
    """``sum_i s_i d_i`` for all ``2^n`` sign vectors ``s`` (meet in the middle: two halves, then an outer sum)."""

    def half(x):
        sums = np.zeros(1)
        for v in x:
            sums = np.concatenate([sums + v, sums - v])
        return sums

    m = d.size // 2
    return (half(d[:m])[:, None] + half(d[m:])[None, :]).ravel()


def paired_test(
    a,
    b,
    *,
    method: PairedMethod = "permutation",
    n_permutations: int = 10000,
    seed: int = 0,
    exact_max_pairs: int = 20,
) -> dict:
    """Two-sided paired comparison of ``a`` and ``b`` over matched units, on the differences ``d = a - b``.

    * ``"permutation"``: the sign-flip test of the mean difference. Under H0 (exchangeable pairs) each ``d_i`` is
      as likely to be ``-d_i``; the p-value is the fraction of sign vectors with ``|mean(s * d)| >= |mean(d)|``.
      With ``n <= exact_max_pairs`` all ``2^n`` sign vectors are enumerated (exact); otherwise ``n_permutations``
      random ones, with ``p = (1 + hits) / (1 + n_permutations)``. Zero differences stay in (they flip to
      themselves and count in ``n``).
    * ``"wilcoxon"``: ``scipy.stats.wilcoxon`` on ``d`` (``zero_method="wilcox"``: zero differences are dropped;
      scipy's ``method="auto"``: exact for small samples, normal approximation for large ones). Needs scipy.
    * ``"sign"``: exact binomial test of the number of positive among the non-zero differences.

    Every method returns ``p = 1`` when all differences are zero.

    Args:
        a: per unit, the first method's value (e.g. success per (task, seed)): a sequence, or a mapping
            ``{unit: value}`` / ``{task: {seed: value}}`` such as :meth:`ResultsTable.per_task_seed`.
        b: the second method's values, on the same units (mappings are matched by key).

    Keyword Args:
        method: ``"permutation"``, ``"wilcoxon"`` or ``"sign"``.
        n_permutations: random sign vectors of the Monte Carlo permutation test.
        seed: seed of the Monte Carlo test.
        exact_max_pairs: largest number of pairs enumerated exactly.

    Returns:
        ``{"mean_diff": mean(a - b), "p_value", "n_pairs", "n_nonzero", "method", "exact"}``; ``exact`` says
        whether the p-value is exact (False for Monte Carlo and for Wilcoxon's normal approximation).

    Raises:
        ValueError: no pairs, mismatched units or lengths, non-finite values, an unknown method.
        TypeError: one of ``a`` / ``b`` is a mapping and the other is not.
        ImportError: ``method="wilcoxon"`` without scipy.

    Examples:
        >>> r = paired_test({"t": {0: 0.5, 1: 0.4}}, {"t": {0: 0.2, 1: 0.1}})
        >>> r["n_pairs"], r["exact"], r["p_value"]  # 2 pairs: 2 of the 4 sign vectors are as extreme
        (2, True, 0.5)
        >>> paired_test([0.2, 0.3], [0.2, 0.3], method="sign")["p_value"]
        1.0
    """
    if method not in ("permutation", "wilcoxon", "sign"):
        raise ValueError(f"method must be 'permutation', 'wilcoxon' or 'sign', got {method!r}")
    x, y = _paired_arrays(a, b)
    d = x - y
    n = d.size
    nonzero = d[d != 0.0]
    out = {"mean_diff": float(d.mean()), "n_pairs": int(n), "n_nonzero": int(nonzero.size), "method": method}
    if nonzero.size == 0:
        return {**out, "p_value": 1.0, "exact": True}

    if method == "permutation":
        observed = abs(d.sum())
        tol = 1e-9 * max(1.0, float(np.abs(d).sum()))  # sums equal up to round-off count as "as extreme"
        if n <= exact_max_pairs:
            sums = _all_signed_sums(d)
            p, exact = float(np.mean(np.abs(sums) >= observed - tol)), True
        else:
            if not _is_int(n_permutations) or n_permutations < 1:
                raise ValueError(f"n_permutations must be a positive integer, got {n_permutations!r}")
            rng = np.random.default_rng(seed)
            hits, done = 0, 0
            while done < n_permutations:
                chunk = min(4096, n_permutations - done)
                signs = rng.choice(np.array([-1.0, 1.0]), size=(chunk, n))
                hits += int(np.sum(np.abs(signs @ d) >= observed - tol))
                done += chunk
            p, exact = (1 + hits) / (1 + n_permutations), False
    elif method == "wilcoxon":
        try:
            from scipy import stats as sps
        except ImportError as err:  # pragma: no cover - scipy is a dependency of the test environment
            raise ImportError("paired_test(method='wilcoxon') needs scipy: pip install scipy") from err
        res = sps.wilcoxon(d, zero_method="wilcox", alternative="two-sided")
        p = float(res.pvalue)
        ranks_tied = np.unique(np.abs(nonzero)).size < nonzero.size
        # scipy's method="auto": exact null distribution without ties/zeros up to 50 pairs; with ties or zeros a
        # complete (deterministic) permutation distribution up to 13 pairs; the normal approximation otherwise
        exact = (n <= 50 and not ranks_tied and nonzero.size == n) or n <= 13
    else:  # sign test
        m = int(nonzero.size)
        low = int(min((nonzero > 0).sum(), (nonzero < 0).sum()))
        p = min(1.0, 2.0 * sum(math.comb(m, i) for i in range(low + 1)) / 2.0**m)
        exact = True
    return {**out, "p_value": float(min(1.0, p)), "exact": exact}
