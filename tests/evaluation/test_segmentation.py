import itertools
import json
import math

import numpy as np
import pytest
import torch

from torchrl_skills.evaluation.segmentation import (
    boundaries,
    boundary_f1,
    normalized_mutual_information,
    random_baseline,
    random_segmentation,
    score_segmentation,
)


# ---------------------------------------------------------------------- slow, independent references
def _slow_nmi(xs, ys, average="arithmetic"):
    """NMI from an explicit contingency table filled and summed with plain loops."""
    x = [int(v) for s in xs for v in s]
    y = [int(v) for s in ys for v in s]
    n = len(x)
    xl, yl = sorted(set(x)), sorted(set(y))
    table = [[0] * len(yl) for _ in xl]
    for a, b in zip(x, y):
        table[xl.index(a)][yl.index(b)] += 1
    rows = [sum(r) for r in table]
    cols = [sum(table[i][j] for i in range(len(xl))) for j in range(len(yl))]
    mi = 0.0
    for i in range(len(xl)):
        for j in range(len(yl)):
            if table[i][j]:
                mi += table[i][j] / n * math.log(n * table[i][j] / (rows[i] * cols[j]))
    hx = -sum(r / n * math.log(r / n) for r in rows)
    hy = -sum(c / n * math.log(c / n) for c in cols)
    if hx == 0 and hy == 0:
        return 1.0
    denom = {"arithmetic": (hx + hy) / 2, "geometric": math.sqrt(hx * hy), "max": max(hx, hy), "min": min(hx, hy)}
    return 0.0 if denom[average] == 0 else mi / denom[average]


def _slow_max_matching(bp, bt, tol):
    """Maximum one-to-one matching by brute force over injective assignments of predictions."""
    bp, bt = list(bp), list(bt)
    best = 0
    # each prediction picks a true boundary index or None; keep assignments that are injective and within tol
    for choice in itertools.product([None] + list(range(len(bt))), repeat=len(bp)):
        used = [c for c in choice if c is not None]
        if len(used) != len(set(used)):
            continue
        if all(c is None or abs(bp[i] - bt[c]) <= tol for i, c in enumerate(choice)):
            best = max(best, len(used))
    return best


def _runs(seq):
    seq = list(seq)
    out, start = [], 0
    for t in range(1, len(seq) + 1):
        if t == len(seq) or seq[t] != seq[start]:
            out.append(t - start)
            start = t
    return out


# ---------------------------------------------------------------------- boundaries
def test_boundaries_inputs():
    assert boundaries([0, 0, 1, 1, 3]).tolist() == [2, 4]
    assert boundaries(torch.tensor([4, 4, 4, 2])).tolist() == [3]
    assert boundaries(np.array([1.0, 2.0])).tolist() == [1]
    assert boundaries([]).tolist() == [] and boundaries([7]).tolist() == []
    with pytest.raises(ValueError, match="1-D"):
        boundaries(np.zeros((2, 3), np.int64))
    with pytest.raises(TypeError, match="non-integer"):
        boundaries([0.5, 1.0])


# ---------------------------------------------------------------------- boundary F1
def test_boundary_f1_hand_made_tolerance_0_vs_2():
    # true boundaries at 3 and 8; predicted at 2 (off by one), 8 (exact) and 12 (spurious)
    true = [[0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2]]
    pred = [[5, 5, 6, 6, 6, 6, 6, 6, 7, 7, 7, 7, 8, 8]]
    r0 = boundary_f1(pred, true, tolerance=0)
    assert (r0["matched"], r0["n_pred"], r0["n_true"]) == (1, 3, 2)
    assert r0["precision"] == pytest.approx(1 / 3) and r0["recall"] == pytest.approx(1 / 2)
    assert r0["f1"] == pytest.approx(2 * (1 / 3) * (1 / 2) / (1 / 3 + 1 / 2))
    r2 = boundary_f1(pred, true, tolerance=2)
    assert r2["matched"] == 2
    assert r2["precision"] == pytest.approx(2 / 3) and r2["recall"] == 1.0
    assert r2["f1"] == pytest.approx(0.8)


def test_boundary_f1_one_to_one_and_per_episode():
    # two predictions near one true boundary: only one may match
    r = boundary_f1([[0, 0, 1, 2, 2, 2]], [[0, 0, 0, 1, 1, 1]], tolerance=1)
    assert (r["matched"], r["n_pred"], r["n_true"]) == (1, 2, 1)
    # a boundary at the same step in another episode does not count
    r = boundary_f1([[0, 0, 1, 1], [0, 0, 0, 0]], [[0, 0, 0, 0], [0, 0, 1, 1]], tolerance=0)
    assert r["matched"] == 0 and r["f1"] == 0.0


def test_boundary_f1_matching_is_maximum():
    # greedy-by-distance would pair 5<->4 (distance 1) and leave 3 and 7 unmatched; the optimum pairs 3-4, 5-7
    r = boundary_f1([[0, 0, 0, 1, 1, 2, 2, 2]], [[0, 0, 0, 0, 1, 1, 1, 2]], tolerance=2)
    assert boundaries([0, 0, 0, 1, 1, 2, 2, 2]).tolist() == [3, 5]
    assert boundaries([0, 0, 0, 0, 1, 1, 1, 2]).tolist() == [4, 7]
    assert r["matched"] == 2
    rng = np.random.default_rng(0)
    for _ in range(150):
        T = int(rng.integers(2, 16))
        pred = rng.integers(0, 3, T)
        true = rng.integers(0, 3, T)
        bp, bt = boundaries(pred), boundaries(true)
        if len(bp) > 6:
            continue
        tol = int(rng.integers(0, 3))
        assert boundary_f1([pred], [true], tolerance=tol)["matched"] == _slow_max_matching(bp, bt, tol)


def test_boundary_f1_edge_cases():
    none_none = boundary_f1([[1, 1, 1]], [[0, 0, 0]], tolerance=0)
    assert (none_none["precision"], none_none["recall"], none_none["f1"]) == (1.0, 1.0, 1.0)
    no_pred = boundary_f1([[1, 1, 1]], [[0, 1, 1]], tolerance=0)
    assert (no_pred["precision"], no_pred["recall"], no_pred["f1"]) == (1.0, 0.0, 0.0)
    no_true = boundary_f1([[0, 1, 1]], [[0, 0, 0]], tolerance=0)
    assert (no_true["precision"], no_true["recall"], no_true["f1"]) == (0.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="episode 1: 2 predicted steps but 3 true steps"):
        boundary_f1([[0], [0, 1]], [[0], [0, 1, 1]])
    with pytest.raises(ValueError, match="2 predicted episodes but 1 true"):
        boundary_f1([[0], [0]], [[0]])
    with pytest.raises(ValueError, match="tolerance"):
        boundary_f1([[0]], [[0]], tolerance=-1)


# ---------------------------------------------------------------------- NMI
@pytest.mark.parametrize("average", ["arithmetic", "geometric", "max", "min"])
def test_nmi_matches_slow_contingency_table(average):
    rng = np.random.default_rng(1)
    for _ in range(10):
        lens = rng.integers(1, 30, size=3)
        true = [rng.integers(0, 4, n) for n in lens]
        pred = [np.where(rng.random(n) < 0.7, t % 3, rng.integers(0, 5, n)) for t, n in zip(true, lens)]
        got = normalized_mutual_information(pred, true, average)
        assert got == pytest.approx(_slow_nmi(pred, true, average), abs=1e-12)
        assert 0.0 < got < 1.0


def test_nmi_perfect_relabelled_and_random():
    true = [np.repeat([0, 1, 2, 3], [5, 7, 3, 9]), np.repeat([0, 2, 3], [4, 4, 4])]
    relabel = {0: 6, 1: 2, 2: 0, 3: 4}
    pred = [torch.tensor([relabel[int(v)] for v in t]) for t in true]
    assert normalized_mutual_information(pred, true) == pytest.approx(1.0)
    assert boundary_f1(pred, true, tolerance=0)["f1"] == 1.0
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 5, 20000), rng.integers(0, 5, 20000)
    assert normalized_mutual_information([x], [y]) < 0.01


def test_nmi_edge_cases():
    assert normalized_mutual_information([[3, 3]], [[1, 1]]) == 1.0  # both constant
    assert normalized_mutual_information([[3, 3, 3, 3]], [[0, 0, 1, 1]]) == 0.0  # prediction constant
    assert normalized_mutual_information([[0, 1, 0, 1]], [[2, 2, 2, 2]], "geometric") == 0.0
    with pytest.raises(ValueError, match="at least one step"):
        normalized_mutual_information([[]], [[]])
    with pytest.raises(ValueError, match="average must be one of"):
        normalized_mutual_information([[0]], [[0]], average="mean")


# ---------------------------------------------------------------------- random baseline
def test_random_segmentation_keeps_segment_lengths():
    pred = [np.repeat([0, 1, 0, 2, 3], [4, 1, 6, 2, 5]), np.array([2, 2, 2]), np.array([], np.int64)]
    for k in (2, 4, 7):
        out = random_segmentation(pred, k, rng=np.random.default_rng(k))
        for p, r in zip(pred, out):
            assert r.shape == p.shape and r.dtype == np.int64
            assert sorted(_runs(r)) == sorted(_runs(p))  # no two neighbours merged, nothing split
            assert r.size == 0 or (r.min() >= 0 and r.max() < k)
    # the order does get shuffled and the labels do get redrawn
    seen_orders = {tuple(_runs(random_segmentation(pred[:1], 4, rng=s)[0])) for s in range(30)}
    assert len(seen_orders) > 5
    assert random_segmentation([[0, 0, 0]], 1, rng=0)[0].tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="num_skills must be a positive integer, got 0"):
        random_segmentation([[0, 3]], 0, rng=0)


def test_random_baseline_statistics():
    true = [np.repeat([0, 1, 2, 3], [10, 12, 8, 10]) for _ in range(4)]
    rb = random_baseline(true, true, num_skills=8, n=40, seed=0, tolerance=0)
    assert rb["n"] == 40
    assert 0.0 < rb["nmi_mean"] < 0.8 and rb["nmi_std"] > 0
    assert rb["f1_mean"] < 1.0 and rb["f1_std"] > 0
    assert random_baseline(true, true, 8, n=40, seed=0, tolerance=0) == rb  # seeded
    with pytest.raises(ValueError, match="positive number"):
        random_baseline(true, true, 8, n=0)


# ---------------------------------------------------------------------- score_segmentation
def test_score_segmentation_keys_values_and_json():
    true = [np.repeat([0, 1, 2], [6, 6, 6]), np.repeat([0, 1, 2], [5, 9, 4]), np.repeat([0, 3], [9, 9])]
    pred = [np.repeat([4, 1, 0], [6, 6, 6]), np.repeat([4, 1, 0], [5, 9, 4]), np.repeat([4, 2], [9, 9])]
    pred[0][0] = 2  # one stray step: 1 extra boundary in episode 0
    out = score_segmentation(pred, true, 5, tolerance=0, task_ids=["lift", "lift", "stack"], n_random=20, seed=1)
    assert json.loads(json.dumps(out)) == out
    assert out["n_true_boundaries"] == 5 and out["n_pred_boundaries"] == 6
    assert out["recall"] == 1.0 and out["precision"] == pytest.approx(5 / 6)
    assert out["nmi"] == pytest.approx(_slow_nmi(pred, true))
    assert out["random_nmi_mean"] < out["nmi"] and out["random_f1_mean"] < out["f1"]
    assert out["mean_segment_length_true"] == pytest.approx(54 / 8)
    assert out["mean_segment_length_pred"] == pytest.approx(54 / 9)
    assert out["segments_per_episode_pred"] == pytest.approx(3.0)
    # lift: skills 4, 1, 0 (skill 2 covers 1 of 36 steps = 2.8 % > 1 %) ; stack: 4, 2
    assert out["skills_used_per_task"] == {"lift": 4, "stack": 2}
    assert out["mean_skills_used_per_task"] == 3.0
    strict = score_segmentation(pred, true, 5, task_ids=["lift", "lift", "stack"], n_random=0, usage_threshold=0.05)
    assert strict["skills_used_per_task"] == {"lift": 3, "stack": 2}
    assert strict["random_nmi_mean"] is None and strict["skills_used_per_task"] is not None
    assert score_segmentation(pred, true, 5, n_random=0)["skills_used_per_task"] is None


def test_score_segmentation_errors():
    with pytest.raises(ValueError, match="2 episodes but 1 task_ids"):
        score_segmentation([[0], [1]], [[0], [1]], 2, task_ids=["a"], n_random=0)
    with pytest.raises(ValueError, match=r"pred_seqs\[1\]: skill labels must lie in \[0, num_skills=2\)"):
        score_segmentation([[0], [2]], [[0], [1]], 2, n_random=0)
    with pytest.raises(ValueError, match="non-empty episode"):
        score_segmentation([[]], [[]], 2, n_random=0)
    with pytest.raises(TypeError, match="list of per-episode"):
        score_segmentation(torch.tensor([0, 1]), [[0, 1]], 2)
