"""Scoring a skill segmentation against the scripted experts' ground-truth phases.

Paper A segments each demonstration into discrete skills, ``k_t = argmax_k q(k_t)``. Our scripted experts record
the phase they are in at every step (reach, descend, grasp, lift, ...). This module measures how well the skills
line up with the phases, and what a random segmentation with the same segment lengths would score:

* **Boundaries.** A boundary of a sequence ``s`` is a step ``t >= 1`` with ``s[t] != s[t-1]``
  (:func:`boundaries`). :func:`boundary_f1` matches predicted to true boundaries of the same episode one-to-one
  when ``|t_pred - t_true| <= tolerance``, pooled over episodes:
  ``precision = matched / n_pred``, ``recall = matched / n_true``, ``F1 = 2 P R / (P + R)``.
* **Label agreement.** :func:`normalized_mutual_information` pools every step of every episode into one
  contingency table of (skill, phase) and returns ``I(X; Y) / mean(H(X), H(Y))``; it ignores what the labels are
  called, so a relabelled perfect segmentation scores 1.
* **Chance level.** :func:`random_segmentation` keeps each episode's segment lengths but shuffles their order and
  draws fresh labels; :func:`random_baseline` scores many such draws.
* :func:`score_segmentation` puts it all (plus segment lengths and skills used per task) into one JSON-friendly
  dict.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3 and Figure 2.

Examples:
    >>> pred = [[2, 2, 0, 0, 0, 1], [1, 1, 1, 0]]
    >>> true = [[0, 0, 1, 1, 1, 2], [2, 2, 2, 0]]
    >>> boundaries(pred[0])
    array([2, 5])
    >>> sorted(boundary_f1(pred, true, tolerance=0))
    ['f1', 'matched', 'n_pred', 'n_true', 'precision', 'recall']
    >>> out = score_segmentation(pred, true, num_skills=3, n_random=5)
    >>> type(out["nmi"]), out["f1"], out["n_pred_boundaries"]
    (<class 'float'>, 1.0, 3)
"""
from __future__ import annotations

import math
from collections import Counter
from typing import Hashable, Literal, Sequence

import numpy as np

from torchrl_skills.evaluation.metrics import segment_statistics, skill_segments

__all__ = [
    "boundaries",
    "boundary_f1",
    "normalized_mutual_information",
    "random_segmentation",
    "random_baseline",
    "score_segmentation",
]

Average = Literal["arithmetic", "geometric", "max", "min"]
_AVERAGES = ("arithmetic", "geometric", "max", "min")


# ---------------------------------------------------------------------- input handling
def _as_int_seq(seq, what: str) -> np.ndarray:
    """A 1-D int64 array from a list / numpy array / torch tensor of integers."""
    if hasattr(seq, "detach"):  # torch.Tensor
        seq = seq.detach().cpu().numpy()
    arr = np.asarray(seq)
    if arr.ndim != 1:
        raise ValueError(f"{what}: expected a 1-D sequence of integer labels, got shape {arr.shape}")
    if arr.size == 0:
        return arr.astype(np.int64)
    if arr.dtype.kind in "b":
        return arr.astype(np.int64)
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"{what}: expected integer labels, got dtype {arr.dtype}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise TypeError(f"{what}: expected integer labels, got non-integer floats (dtype {arr.dtype})")
    return arr.astype(np.int64)


def _as_seqs(seqs, what: str) -> list[np.ndarray]:
    if hasattr(seqs, "detach") or (isinstance(seqs, np.ndarray) and seqs.ndim != 2):
        raise TypeError(f"{what}: expected a list of per-episode 1-D sequences, got a single array/tensor")
    return [_as_int_seq(s, f"{what}[{i}]") for i, s in enumerate(seqs)]


def _paired(pred_seqs, true_seqs) -> tuple[list[np.ndarray], list[np.ndarray]]:
    pred = _as_seqs(pred_seqs, "pred_seqs")
    true = _as_seqs(true_seqs, "true_seqs")
    if len(pred) != len(true):
        raise ValueError(
            f"got {len(pred)} predicted episodes but {len(true)} true episodes; pass one of each per episode"
        )
    for i, (p, t) in enumerate(zip(pred, true)):
        if p.shape != t.shape:
            raise ValueError(
                f"episode {i}: {p.size} predicted steps but {t.size} true steps; both must cover the same valid steps"
            )
    return pred, true


def _check_skills(seqs: list[np.ndarray], num_skills: int, what: str = "pred_seqs") -> None:
    if not isinstance(num_skills, (int, np.integer)) or num_skills < 1:
        raise ValueError(f"num_skills must be a positive integer, got {num_skills!r}")
    for i, s in enumerate(seqs):
        if s.size and (s.min() < 0 or s.max() >= num_skills):
            raise ValueError(
                f"{what}[{i}]: skill labels must lie in [0, num_skills={num_skills}), got range [{s.min()}, {s.max()}]"
            )


# ---------------------------------------------------------------------- boundaries
def boundaries(seq) -> np.ndarray:
    """The steps ``t`` (``1 <= t < T``) where ``seq[t] != seq[t-1]``: the first step of every segment but the first.

    Args:
        seq: a 1-D sequence of integer labels (list, numpy array or torch tensor).

    Returns:
        An int64 array of boundary indices, ascending (empty for a constant or empty sequence).

    Examples:
        >>> boundaries([0, 0, 1, 1, 3])
        array([2, 4])
        >>> boundaries([5, 5, 5]).shape
        (0,)
    """
    arr = _as_int_seq(seq, "seq")
    return (np.flatnonzero(arr[1:] != arr[:-1]) + 1).astype(np.int64)


def _match_count(pred: np.ndarray, true: np.ndarray, tolerance: int) -> int:
    """Size of a maximum one-to-one matching of sorted ``pred`` to sorted ``true`` with ``|p - t| <= tolerance``.

    Sweep both sorted lists; match each predicted boundary to the earliest still-unmatched true boundary within its
    window. With equal-width windows on a line this greedy sweep is a maximum matching (an exchange argument: the
    earliest compatible true boundary is never more useful to a later predicted boundary).
    """
    i = j = matched = 0
    while i < len(pred) and j < len(true):
        if true[j] < pred[i] - tolerance:
            j += 1  # true boundary too early for this and every later prediction
        elif true[j] > pred[i] + tolerance:
            i += 1  # prediction has nothing left in its window
        else:
            matched += 1
            i += 1
            j += 1
    return matched


def boundary_f1(pred_seqs, true_seqs, tolerance: int = 2) -> dict:
    """Boundary precision, recall and F1 of a segmentation, pooled over episodes.

    A predicted boundary counts as correct when it is matched to a true boundary of the **same** episode at most
    ``tolerance`` steps away. Matching is one-to-one and of **maximum cardinality** (an optimal matching, not
    greedy-by-distance), computed per episode by a sorted sweep. Counts are summed over episodes before the ratios
    are taken (micro-averaging), so long episodes with many boundaries weigh more.

    Edge cases (0 / 0 is read as "nothing to get wrong"):

    * no predicted boundaries: ``precision = 1``; no true boundaries: ``recall = 1``;
    * ``F1 = 2PR / (P + R)``, and 0 when ``P + R = 0``. Hence no boundaries on either side gives
      ``P = R = F1 = 1``, and none on exactly one side gives ``F1 = 0``.

    Args:
        pred_seqs: per episode, the predicted skill at each valid step.
        true_seqs: per episode, the true phase at each step (same lengths as ``pred_seqs``).
        tolerance: largest ``|t_pred - t_true|`` that still matches (0 = exact step).

    Returns:
        ``{"precision", "recall", "f1"}`` (floats) and ``{"n_pred", "n_true", "matched"}`` (ints).

    Raises:
        ValueError: episode counts or lengths differ, or ``tolerance < 0``.

    Examples:
        >>> r = boundary_f1([[0, 0, 1, 1, 1]], [[0, 0, 0, 1, 1]], tolerance=1)
        >>> r["matched"], r["n_pred"], r["n_true"], r["f1"]
        (1, 1, 1, 1.0)
        >>> boundary_f1([[0, 0, 1, 1, 1]], [[0, 0, 0, 1, 1]], tolerance=0)["f1"]
        0.0
    """
    if not isinstance(tolerance, (int, np.integer)) or tolerance < 0:
        raise ValueError(f"tolerance must be a non-negative integer number of steps, got {tolerance!r}")
    pred, true = _paired(pred_seqs, true_seqs)
    n_pred = n_true = matched = 0
    for p, t in zip(pred, true):
        bp, bt = boundaries(p), boundaries(t)
        n_pred += bp.size
        n_true += bt.size
        matched += _match_count(bp, bt, int(tolerance))
    precision = matched / n_pred if n_pred else 1.0
    recall = matched / n_true if n_true else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "precision": float(precision),
        "recall": float(recall),
        "f1": float(f1),
        "n_pred": int(n_pred),
        "n_true": int(n_true),
        "matched": int(matched),
    }


# ---------------------------------------------------------------------- mutual information
def _entropy(counts: np.ndarray) -> float:
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log(p)).sum())


def normalized_mutual_information(pred_seqs, true_seqs, average: Average = "arithmetic") -> float:
    """NMI between predicted skills and true phases over all steps of all episodes.

    ``NMI = I(X; Y) / A(H(X), H(Y))`` with ``X`` the skill and ``Y`` the phase of a step drawn uniformly from the
    pooled steps, natural logarithms, and ``A`` the ``average``: ``"arithmetic"`` (``(H(X) + H(Y)) / 2``, the
    default, sklearn's default too), ``"geometric"`` (``sqrt(H(X) H(Y))``), ``"max"`` or ``"min"``.

    Edge cases: when **both** labelings are constant (``H(X) = H(Y) = 0``) they agree perfectly and NMI is 1;
    when only one is constant, ``I = 0`` and NMI is 0 (also for ``"geometric"`` / ``"min"`` whose denominator is
    then 0). The result is clipped to ``[0, 1]`` against round-off.

    Args:
        pred_seqs: per episode, the predicted skill at each valid step.
        true_seqs: per episode, the true phase at each step (same lengths).
        average: how the two entropies are combined in the denominator.

    Returns:
        A float in ``[0, 1]``; 1 for a perfect segmentation up to relabelling.

    Raises:
        ValueError: mismatched episodes, no steps at all, or an unknown ``average``.

    Examples:
        >>> normalized_mutual_information([[0, 0, 1, 1]], [[7, 7, 3, 3]])
        1.0
        >>> normalized_mutual_information([[0, 1, 0, 1]], [[0, 0, 1, 1]])
        0.0
    """
    if average not in _AVERAGES:
        raise ValueError(f"average must be one of {_AVERAGES}, got {average!r}")
    pred, true = _paired(pred_seqs, true_seqs)
    x = np.concatenate(pred) if pred else np.zeros(0, np.int64)
    y = np.concatenate(true) if true else np.zeros(0, np.int64)
    if x.size == 0:
        raise ValueError("normalized_mutual_information needs at least one step (all episodes are empty)")
    _, xi = np.unique(x, return_inverse=True)
    _, yi = np.unique(y, return_inverse=True)
    table = np.zeros((xi.max() + 1, yi.max() + 1), dtype=np.float64)
    np.add.at(table, (xi, yi), 1.0)
    hx, hy = _entropy(table.sum(1)), _entropy(table.sum(0))
    if hx == 0.0 and hy == 0.0:
        return 1.0
    n = table.sum()
    pxy = table / n
    outer = np.outer(table.sum(1), table.sum(0)) / n**2
    nz = pxy > 0
    mi = float((pxy[nz] * np.log(pxy[nz] / outer[nz])).sum())
    denom = {
        "arithmetic": (hx + hy) / 2,
        "geometric": math.sqrt(hx * hy),
        "max": max(hx, hy),
        "min": min(hx, hy),
    }[average]
    if denom <= 0.0 or mi <= 0.0:
        return 0.0
    return float(min(max(mi / denom, 0.0), 1.0))


# ---------------------------------------------------------------------- random baseline
def random_segmentation(pred_seqs, num_skills: int, rng: np.random.Generator | int | None = None) -> list[np.ndarray]:
    """A chance-level segmentation with the same segment lengths as ``pred_seqs``.

    Per episode, the run lengths of the predicted sequence are shuffled (a uniform random order) and each segment
    gets a label drawn uniformly from ``range(num_skills)``, excluding the previous segment's label when
    ``num_skills > 1``, so no two neighbouring segments merge and the multiset of segment lengths, hence the number
    of boundaries, is kept exactly. With ``num_skills == 1`` every step gets label 0 (the segments then merge into
    one). Only the run lengths of ``pred_seqs`` are used, so its labels need not lie in ``[0, num_skills)``.

    Args:
        pred_seqs: per episode, the predicted skill at each valid step.
        num_skills: K, the number of skill labels to draw from.
        rng: a ``numpy.random.Generator``, a seed, or None (fresh entropy).

    Returns:
        Per episode, an int64 array of the same length.

    Raises:
        ValueError: ``num_skills < 1``.

    Examples:
        >>> out = random_segmentation([[0, 0, 0, 1, 2, 2]], num_skills=4, rng=0)
        >>> out[0].shape, out[0].dtype, len(boundaries(out[0]))
        ((6,), dtype('int64'), 2)
    """
    seqs = _as_seqs(pred_seqs, "pred_seqs")
    _check_skills([], num_skills)  # only the labels' lengths are used, so any labels are fine
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    out = []
    for seq in seqs:
        lengths = np.array([end - start for _, start, end in skill_segments(seq)], dtype=np.int64)
        lengths = lengths[rng.permutation(lengths.size)] if lengths.size else lengths
        labels = np.empty(lengths.size, dtype=np.int64)
        for j in range(lengths.size):
            if j == 0 or num_skills == 1:
                labels[j] = rng.integers(num_skills)
            else:  # uniform over the K - 1 labels other than the previous one
                draw = rng.integers(num_skills - 1)
                labels[j] = draw + (draw >= labels[j - 1])
        out.append(np.repeat(labels, lengths))
    return out


def random_baseline(
    pred_seqs,
    true_seqs,
    num_skills: int,
    *,
    n: int = 100,
    seed: int = 0,
    tolerance: int = 2,
    average: Average = "arithmetic",
) -> dict:
    """NMI and boundary F1 of :func:`random_segmentation`, mean and std over ``n`` draws.

    Args:
        pred_seqs: per episode, the predicted skills (only their segment lengths are used).
        true_seqs: per episode, the true phases.
        num_skills: K, the labels the random segmentation draws from.

    Keyword Args:
        n: number of random segmentations.
        seed: seed of the ``numpy.random.Generator`` that draws them all.
        tolerance: boundary tolerance of :func:`boundary_f1`.
        average: NMI denominator of :func:`normalized_mutual_information`.

    Returns:
        ``{"nmi_mean", "nmi_std", "f1_mean", "f1_std", "n"}``; the stds are sample stds (``ddof=1``), 0 when
        ``n == 1``.

    Raises:
        ValueError: ``n < 1`` or the errors of the scoring functions.

    Examples:
        >>> r = random_baseline([[0, 0, 1, 1]], [[0, 0, 1, 1]], num_skills=2, n=3)
        >>> sorted(r), r["n"]
        (['f1_mean', 'f1_std', 'n', 'nmi_mean', 'nmi_std'], 3)
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive number of random segmentations, got {n!r}")
    pred, true = _paired(pred_seqs, true_seqs)
    rng = np.random.default_rng(seed)
    nmis, f1s = np.empty(n), np.empty(n)
    for i in range(n):
        rand = random_segmentation(pred, num_skills, rng)
        nmis[i] = normalized_mutual_information(rand, true, average)
        f1s[i] = boundary_f1(rand, true, tolerance)["f1"]
    ddof = 1 if n > 1 else 0
    return {
        "nmi_mean": float(nmis.mean()),
        "nmi_std": float(nmis.std(ddof=ddof)),
        "f1_mean": float(f1s.mean()),
        "f1_std": float(f1s.std(ddof=ddof)),
        "n": int(n),
    }


# ---------------------------------------------------------------------- everything
def score_segmentation(
    pred_seqs,
    true_seqs,
    num_skills: int,
    *,
    tolerance: int = 2,
    task_ids: Sequence[Hashable] | None = None,
    n_random: int = 100,
    seed: int = 0,
    average: Average = "arithmetic",
    usage_threshold: float = 0.01,
) -> dict:
    """Every segmentation score of a set of demos in one JSON-friendly dict (plain floats, ints, str keys).

    Args:
        pred_seqs: per episode, the predicted skill (argmax q(k_t)) at each valid step, labels in ``[0, K)``.
        true_seqs: per episode, the expert's phase at each step (same lengths; any integers).
        num_skills: K.

    Keyword Args:
        tolerance: boundary tolerance in steps (:func:`boundary_f1`).
        task_ids: per episode, its task (any hashable; reported under ``str(task)``). Enables the skills-per-task
            entries.
        n_random: draws of the random baseline (:func:`random_baseline`); 0 skips it (its entries are None).
        seed: seed of the random baseline.
        average: NMI denominator (:func:`normalized_mutual_information`).
        usage_threshold: a skill counts as *used* by a task when it labels more than this fraction of the task's
            steps (default 1 %).

    Returns:
        ``nmi``, ``precision``, ``recall``, ``f1``, ``n_pred_boundaries``, ``n_true_boundaries``,
        ``random_nmi_mean``, ``random_nmi_std``, ``random_f1_mean``, ``random_f1_std``,
        ``mean_segment_length_pred``, ``mean_segment_length_true``, ``segments_per_episode_pred``,
        ``segments_per_episode_true``, ``skills_used`` (distinct skills over all steps),
        ``skills_used_per_task`` (``{task: count}``, None without ``task_ids``), ``mean_skills_used_per_task``
        (None without ``task_ids``), ``num_episodes``, ``num_steps``, ``tolerance``.

    Raises:
        ValueError: mismatched episodes or ``task_ids``, labels outside ``[0, num_skills)``, no steps.

    Examples:
        >>> out = score_segmentation([[0, 0, 1], [1, 1, 1]], [[5, 5, 6], [6, 6, 6]], 2, task_ids=["a", "b"],
        ...                          n_random=2)
        >>> out["nmi"], out["skills_used_per_task"], out["mean_skills_used_per_task"]
        (1.0, {'a': 2, 'b': 1}, 1.5)
    """
    pred, true = _paired(pred_seqs, true_seqs)
    _check_skills(pred, num_skills)
    nonempty = [i for i, p in enumerate(pred) if p.size]
    if not nonempty:
        raise ValueError("score_segmentation needs at least one non-empty episode")
    if not 0.0 <= usage_threshold < 1.0:
        raise ValueError(f"usage_threshold must be a fraction in [0, 1), got {usage_threshold!r}")
    bf = boundary_f1(pred, true, tolerance)
    out: dict = {
        "nmi": normalized_mutual_information(pred, true, average),
        "precision": bf["precision"],
        "recall": bf["recall"],
        "f1": bf["f1"],
        "n_pred_boundaries": bf["n_pred"],
        "n_true_boundaries": bf["n_true"],
    }
    if n_random:
        rb = random_baseline(pred, true, num_skills, n=n_random, seed=seed, tolerance=tolerance, average=average)
        out.update(random_nmi_mean=rb["nmi_mean"], random_nmi_std=rb["nmi_std"],
                   random_f1_mean=rb["f1_mean"], random_f1_std=rb["f1_std"])
    else:
        out.update(random_nmi_mean=None, random_nmi_std=None, random_f1_mean=None, random_f1_std=None)
    # segment_statistics drops empty episodes; so do we, consistently for both sides
    sp = segment_statistics([pred[i] for i in nonempty], num_skills)
    st = segment_statistics([true[i] - true[i].min() for i in nonempty])
    out.update(
        mean_segment_length_pred=float(sp["mean_segment_length"]),
        mean_segment_length_true=float(st["mean_segment_length"]),
        segments_per_episode_pred=float(sp["segments_per_episode"]),
        segments_per_episode_true=float(st["segments_per_episode"]),
        skills_used=int(sp["skills_used"]),
    )
    if task_ids is not None:
        task_ids = list(task_ids)
        if len(task_ids) != len(pred):
            raise ValueError(f"got {len(pred)} episodes but {len(task_ids)} task_ids; pass one task id per episode")
        counts: dict[str, Counter] = {}
        for task, seq in zip(task_ids, pred):
            counts.setdefault(str(task), Counter()).update(seq.tolist())
        per_task = {}
        for task, c in counts.items():
            total = sum(c.values())
            per_task[task] = int(sum(1 for v in c.values() if total and v / total > usage_threshold))
        out["skills_used_per_task"] = per_task
        out["mean_skills_used_per_task"] = float(np.mean(list(per_task.values())))
    else:
        out["skills_used_per_task"] = None
        out["mean_skills_used_per_task"] = None
    out.update(num_episodes=len(pred), num_steps=int(sum(p.size for p in pred)), tolerance=int(tolerance))
    return out
