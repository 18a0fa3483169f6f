import itertools
import math
import random
from statistics import NormalDist

import numpy as np
import pytest

from torchrl_skills.evaluation.metrics import ResultsTable, s_cv, t_cv
from torchrl_skills.evaluation.stats import _table1_stats, bootstrap_ci, paired_test, table1_bootstrap, wilson_interval


# ---------------------------------------------------------------------- Wilson
def _slow_wilson(k, n, confidence):
    """The Wilson interval by its definition: {p : |k/n - p| <= z sqrt(p(1-p)/n)}, edges found by bisection."""
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    phat = k / n

    def inside(p):
        return abs(phat - p) <= z * math.sqrt(p * (1 - p) / n)

    def edge(lo, hi):  # inside(lo) != inside(hi)
        want = inside(hi)
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if inside(mid) == want else (mid, hi)
        return (lo + hi) / 2

    low = 0.0 if k == 0 else edge(0.0, phat)
    high = 1.0 if k == n else edge(phat, 1.0)
    return low, high


@pytest.mark.parametrize("k,n,conf", [(0, 10, 0.95), (3, 10, 0.95), (10, 10, 0.95), (17, 50, 0.9), (1, 3, 0.99)])
def test_wilson_matches_definition(k, n, conf):
    low, high = wilson_interval(k, n, conf)
    ref = _slow_wilson(k, n, conf)
    assert low == pytest.approx(ref[0], abs=1e-9) and high == pytest.approx(ref[1], abs=1e-9)
    assert low <= k / n <= high


def test_wilson_known_value_and_errors():
    assert wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)  # textbook value
    assert wilson_interval(np.int64(5), np.int64(10))[0] == pytest.approx(0.2366, abs=1e-4)
    with pytest.raises(ValueError, match="0 <= successes <= n, got successes=11, n=10"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="integer counts"):
        wilson_interval(0.5, 10)
    with pytest.raises(ValueError, match="confidence must lie strictly between 0 and 1"):
        wilson_interval(1, 10, confidence=95)


# ---------------------------------------------------------------------- bootstrap_ci
def test_bootstrap_ci_width_matches_normal_theory():
    rng = np.random.default_rng(0)
    x = rng.normal(2.0, 1.0, 400)
    ci = bootstrap_ci(x, n_boot=4000, seed=1)
    assert ci["estimate"] == pytest.approx(x.mean())
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)
    assert (ci["high"] - ci["low"]) / 2 == pytest.approx(half, rel=0.1)
    assert bootstrap_ci(x, n_boot=500, seed=3) == bootstrap_ci(x, n_boot=500, seed=3)
    med = bootstrap_ci(x, stat=np.median, n_boot=500)
    assert med["estimate"] == pytest.approx(np.median(x))


def test_bootstrap_ci_clusters_are_resampled_whole():
    # 6 cells of 30 rollouts, each cell all-success or all-failure: only the cells are independent
    values = np.repeat([1, 0, 1, 1, 0, 0], 30).astype(float)
    cells = np.repeat(np.arange(6), 30)
    iid = bootstrap_ci(values, n_boot=3000, seed=0)
    clustered = bootstrap_ci(values, n_boot=3000, seed=0, cluster=cells)
    assert (clustered["high"] - clustered["low"]) > 2.5 * (iid["high"] - iid["low"])
    # every clustered replicate is a mean of 6 whole cells: a multiple of 1/6
    assert clustered["low"] * 6 == pytest.approx(round(clustered["low"] * 6))
    assert bootstrap_ci([0.3, 0.3, 0.3], n_boot=50)["low"] == pytest.approx(0.3)


def test_bootstrap_ci_errors():
    with pytest.raises(ValueError, match="3 values but 2 cluster labels"):
        bootstrap_ci([1, 2, 3], cluster=["a", "b"])
    with pytest.raises(ValueError, match="at least one value"):
        bootstrap_ci([])
    with pytest.raises(ValueError, match="n_boot must be a positive integer"):
        bootstrap_ci([1.0], n_boot=0)


# ---------------------------------------------------------------------- Table 1
def _rollouts(rng, tasks=("a", "b", "c"), seeds=(0, 1, 2), epochs=(1, 2), method="ps", n=None):
    rows = []
    for ti, task in enumerate(tasks):
        for s in seeds:
            p = 0.15 + 0.2 * ti + 0.1 * s
            for e in epochs:
                for _ in range(n if n is not None else int(rng.integers(1, 7))):  # unequal rollout counts
                    rows.append(dict(method=method, task=task, seed=s, epoch=e, success=int(rng.random() < p)))
    return rows


def _per_epoch_table(rows, method):
    """The Table-1 ResultsTable built by hand: one row per (task, seed, epoch) with its success rate."""
    acc = {}
    for r in rows:
        acc.setdefault((r["task"], r["seed"], r["epoch"]), []).append(r["success"])
    table = ResultsTable()
    for (task, seed, epoch), v in acc.items():
        table.add(method=method, task=task, seed=seed, epoch=epoch, success=sum(v) / len(v), num_rollouts=len(v))
    return table


def test_table1_point_estimate_equals_metrics():
    rows = _rollouts(np.random.default_rng(0))
    rows += _rollouts(np.random.default_rng(1), method="bc")
    out = table1_bootstrap(rows, "ps", n_boot=200)
    summary = _per_epoch_table([r for r in rows if r["method"] == "ps"], "ps").summary("ps")
    for stat in ("mean_success", "t_cv", "s_cv"):
        assert out[stat]["estimate"] == summary[stat]
        assert out[stat]["low"] <= out[stat]["estimate"] <= out[stat]["high"] or stat == "s_cv"
    assert out["num_tasks"] == 3 and out["num_seeds"] == 3
    assert out["num_rollouts"] == sum(r["method"] == "ps" for r in rows)
    # the per-replicate statistic is metrics.py's definition too: apply it to the observed seed successes
    pts = _per_epoch_table([r for r in rows if r["method"] == "ps"], "ps").per_task_seed("ps")
    observed = [np.array([list(seeds.values())]) for seeds in pts.values()]
    stats = _table1_stats(observed, ddof=1, zero_mean="nan")
    per_task = {t: float(np.mean(list(s.values()))) for t, s in pts.items()}
    assert stats["mean_success"][0] == pytest.approx(np.mean(list(per_task.values())), rel=1e-12)
    assert stats["t_cv"][0] == pytest.approx(t_cv(per_task), rel=1e-12)
    assert stats["s_cv"][0] == pytest.approx(s_cv(pts), rel=1e-12)


def test_table1_results_table_input_and_zero_mean_tasks():
    table = ResultsTable()
    for s, rate in enumerate([0.2, 0.4, 0.3]):
        table.add(method="m", task="x", seed=s, epoch=1, success=rate, num_rollouts=10)
        table.add(method="m", task="zero", seed=s, epoch=1, success=0.0, num_rollouts=10)
    out = table1_bootstrap(table, n_boot=300)
    summary = table.summary("m")
    assert out["s_cv"]["estimate"] == summary["s_cv"] == pytest.approx(t_cv([0.2, 0.4, 0.3]))
    assert out["num_rollouts"] == 60
    # task "zero" never succeeds: its CV is undefined in every replicate and left out, never nan overall here
    assert out["s_cv"]["n_undefined"] < 300


def test_table1_replicates_constant_when_nothing_varies():
    # every rollout of task a succeeds, every rollout of task b fails: seeds and rollouts are interchangeable,
    # so every replicate equals the point estimate (it would not if tasks were resampled)
    rows = [dict(method="m", task=t, seed=s, epoch=e, success=int(t == "a"))
            for t in "ab" for s in range(3) for e in range(2) for _ in range(4)]
    out = table1_bootstrap(rows, n_boot=200, return_replicates=True)
    assert out["mean_success"]["low"] == out["mean_success"]["high"] == 0.5
    assert out["t_cv"]["low"] == out["t_cv"]["high"] == pytest.approx(t_cv([1.0, 0.0]))
    assert out["s_cv"]["estimate"] == 0.0 and out["s_cv"]["high"] == 0.0
    assert out["replicates"]["mean_success"].shape == (200,)


def _slow_hierarchical(rows, n_boot, seed):
    """Direct two-level bootstrap with Python lists: seeds within task, then rollouts within (seed, epoch)."""
    rnd = random.Random(seed)
    data = {}
    for r in rows:
        data.setdefault(r["task"], {}).setdefault(r["seed"], {}).setdefault(r["epoch"], []).append(r["success"])
    means = []
    for _ in range(n_boot):
        task_means = []
        for seeds in data.values():
            keys = list(seeds)
            seed_vals = []
            for _ in keys:
                epochs = seeds[rnd.choice(keys)]
                rates = [sum(rnd.choice(v) for _ in v) / len(v) for v in epochs.values()]
                seed_vals.append(sum(rates) / len(rates))
            task_means.append(sum(seed_vals) / len(seed_vals))
        means.append(sum(task_means) / len(task_means))
    return np.array(means)


def test_table1_resampling_matches_slow_two_level_bootstrap():
    rows = _rollouts(np.random.default_rng(3), tasks=("a", "b"), seeds=(0, 1, 2, 3), epochs=(1, 2))
    fast = table1_bootstrap(rows, n_boot=6000, seed=0, return_replicates=True)["replicates"]["mean_success"]
    slow = _slow_hierarchical(rows, 3000, seed=0)
    assert fast.mean() == pytest.approx(slow.mean(), abs=0.01)
    assert fast.std() == pytest.approx(slow.std(), rel=0.08)


def test_table1_width_includes_both_levels():
    # one task, 8 seeds of one epoch with n rollouts; replicate mean variance = (Var_s(p) + E_s[p(1-p)]/n) / S
    ps = np.linspace(0.1, 0.8, 8)
    n = 6
    rows = []
    for s, p in enumerate(ps):
        k = int(round(p * n))
        rows += [dict(method="m", task="t", seed=s, epoch=0, success=int(i < k)) for i in range(n)]
    rates = np.array([round(p * n) / n for p in ps])
    var = (rates.var() + np.mean(rates * (1 - rates)) / n) / len(ps)
    rep = table1_bootstrap(rows, n_boot=20000, seed=0, return_replicates=True)["replicates"]["mean_success"]
    assert rep.std() == pytest.approx(math.sqrt(var), rel=0.05)
    assert rep.std() > 1.2 * math.sqrt(rates.var() / len(ps))  # more than the seed level alone


def test_table1_errors():
    rows = _rollouts(np.random.default_rng(0), method="ps") + _rollouts(np.random.default_rng(0), method="bc")
    with pytest.raises(ValueError, match=r"several methods \['ps', 'bc'\]; pass method="):
        table1_bootstrap(rows)
    with pytest.raises(ValueError, match="no records for method='x'"):
        table1_bootstrap(rows, "x")
    with pytest.raises(ValueError, match="record 0 has success=0.5 over num_rollouts=1"):
        table1_bootstrap([dict(method="m", task="t", seed=0, epoch=0, success=0.5)])
    with pytest.raises(KeyError, match=r"record 0 has no field\(s\) \['epoch'\]"):
        table1_bootstrap([dict(method="m", task="t", seed=0, success=1)])


# ---------------------------------------------------------------------- paired tests
def _enumerated_p(d):
    obs = abs(sum(d))
    hits = 0
    for signs in itertools.product([1, -1], repeat=len(d)):
        hits += abs(sum(s * v for s, v in zip(signs, d))) >= obs - 1e-12
    return hits / 2 ** len(d)


def test_permutation_exact_matches_enumeration():
    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 9, 12):
        a = rng.random(n)
        b = a - rng.normal(0.05, 0.2, n)
        r = paired_test(a, b)
        assert r["exact"] and r["n_pairs"] == n
        assert r["p_value"] == pytest.approx(_enumerated_p(list(a - b)), abs=1e-12)
        assert r["mean_diff"] == pytest.approx(np.mean(a - b))


def test_permutation_identical_shifted_and_zeros():
    x = np.linspace(0.1, 0.9, 9)
    assert paired_test(x, x)["p_value"] == 1.0
    shifted = paired_test(x + 0.3, x)
    assert shifted["p_value"] == pytest.approx(2 / 2**9)
    d = [0.0, 0.0, 0.2, 0.3, -0.1, 0.25]
    with_zeros = paired_test(d, [0.0] * 6)
    assert with_zeros["n_nonzero"] == 4 and with_zeros["n_pairs"] == 6
    assert with_zeros["p_value"] == pytest.approx(_enumerated_p(d))
    assert with_zeros["p_value"] == pytest.approx(_enumerated_p([0.2, 0.3, -0.1, 0.25]))  # zeros do not matter


def test_permutation_monte_carlo_close_to_exact():
    rng = np.random.default_rng(1)
    d = rng.normal(0.08, 0.3, 21)
    exact = paired_test(d, np.zeros(21), exact_max_pairs=21)
    mc = paired_test(d, np.zeros(21), n_permutations=20000, seed=2)
    assert exact["exact"] and not mc["exact"]
    assert mc["p_value"] == pytest.approx(exact["p_value"], abs=0.015)
    far = paired_test(np.ones(30), np.zeros(30), n_permutations=999)
    assert far["p_value"] == pytest.approx(1 / 1000)


def _enumerated_wilcoxon_p(d):
    ranks = np.argsort(np.argsort(np.abs(d))) + 1
    w = ranks[np.asarray(d) > 0].sum()
    dist = [sum(r for r, s in zip(ranks, signs) if s) for signs in itertools.product([0, 1], repeat=len(d))]
    lower = np.mean([v <= w for v in dist])
    upper = np.mean([v >= w for v in dist])
    return min(1.0, 2 * min(lower, upper))


def test_wilcoxon_and_sign():
    d = [0.31, -0.05, 0.22, 0.14, -0.12, 0.4, 0.07, 0.18]
    r = paired_test(d, [0.0] * 8, method="wilcoxon")
    assert r["method"] == "wilcoxon" and r["exact"]
    assert r["p_value"] == pytest.approx(_enumerated_wilcoxon_p(d))
    assert paired_test([1, 2], [1, 2], method="wilcoxon")["p_value"] == 1.0
    # sign test: 7 positive, 1 negative, 2 zeros -> 2 * P(Bin(8, 1/2) <= 1)
    s = paired_test([1, 1, 1, 1, 1, 1, 1, -1, 0, 0], [0] * 10, method="sign")
    assert s["p_value"] == pytest.approx(2 * (1 + 8) / 256) and s["n_nonzero"] == 8


def test_paired_mappings_and_errors():
    a = {"t1": {0: 0.5, 1: 0.6}, "t2": {0: 0.2, 1: 0.3}}
    b = {"t2": {1: 0.1, 0: 0.2}, "t1": {1: 0.6, 0: 0.1}}  # same units, other order
    r = paired_test(a, b)
    assert r["n_pairs"] == 4 and r["mean_diff"] == pytest.approx((0.4 + 0.0 + 0.0 + 0.2) / 4)
    assert r["p_value"] == pytest.approx(_enumerated_p([0.4, 0.0, 0.0, 0.2]))
    with pytest.raises(ValueError, match=r"only in a: \[\('t1', 1\)\]"):
        paired_test({"t1": {0: 0.5, 1: 0.6}}, {"t1": {0: 0.5}})
    with pytest.raises(TypeError, match=r"as mappings \(matched by key\) or both as sequences"):
        paired_test({"t": 1.0}, [1.0])
    with pytest.raises(ValueError, match=r"same length, got shapes \(2,\) and \(3,\)"):
        paired_test([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="method must be"):
        paired_test([1], [2], method="ttest")
    with pytest.raises(ValueError, match="at least one pair"):
        paired_test([], [])
