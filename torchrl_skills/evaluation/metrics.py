"""Success tables and Paper A's consistency metrics: mean success, T-CV and S-CV.

A :class:`ResultsTable` holds one row per (method, task, seed, epoch) evaluation: the success rate over
``num_rollouts`` rollouts. It writes and reads CSV and summarises itself the way Paper A's Table 1 does:

* the per-task success is the mean over seeds **and** finetuning epochs (the caption: "average success rates
  for each algorithm across 3 seeds and 20 epochs of finetuning for each unseen task");
* ``Mean`` is the mean of the per-task success rates;
* ``T-CV`` is the coefficient of variation (std / mean) of the per-task success rates;
* ``S-CV`` is, for each task, the CV across seeds of the per-seed success (mean over epochs), averaged over tasks.

The standard deviation uses ``ddof=1`` (the sample std) by default: recomputed from Table 1's per-task means it
matches the printed T-CVs more closely than the population std (see ``tests/evaluation/test_metrics.py``).

**When the mean is 0.** Success rates are non-negative, so a zero mean means every value is 0 and std / mean is
0 / 0. :func:`coefficient_of_variation` returns ``nan`` then (``zero_mean="nan"``, the default) or 0 when asked
(``zero_mean="zero"``: "consistently failing"). :func:`s_cv` averages only over tasks whose CV is defined
(``nanmean``), which is how Table 1's S-CV of 1.27 for the untrained BC row is reachable at all when most of its
tasks sit at 0.00; it is ``nan`` when no task has a defined CV.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §4.3 and Table 1.

Examples:
    >>> table = ResultsTable()
    >>> for seed, s in [(0, 0.2), (1, 0.4), (2, 0.3)]:
    ...     _ = table.add(method="skills", task="Bread", seed=seed, epoch=1, success=s, num_rollouts=10)
    ...     _ = table.add(method="skills", task="Cereal", seed=seed, epoch=1, success=s / 2, num_rollouts=10)
    >>> summary = table.summary("skills")
    >>> sorted(summary)
    ['mean_success', 'num_seeds', 'num_tasks', 'per_task', 's_cv', 't_cv']
    >>> summary["num_tasks"], summary["num_seeds"]
    (2, 3)
"""
from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Literal, Mapping, Sequence

import numpy as np

__all__ = [
    "SuccessRecord",
    "ResultsTable",
    "coefficient_of_variation",
    "mean_success",
    "t_cv",
    "s_cv",
    "skill_segments",
    "segment_statistics",
]

log = logging.getLogger(__name__)

ZeroMean = Literal["nan", "zero"]


def coefficient_of_variation(values: Sequence[float], *, ddof: int = 1, zero_mean: ZeroMean = "nan") -> float:
    """std(values, ddof) / mean(values).

    Args:
        values: success rates (or any non-negative numbers); at least ``ddof + 1`` of them.

    Keyword Args:
        ddof: delta degrees of freedom of the std; 1 (the sample std, Paper A's Table 1) or 0 (population).
        zero_mean: what a zero mean gives: ``"nan"`` (undefined, the default) or ``"zero"``.

    Raises:
        ValueError: too few values for ``ddof``, a negative ``ddof`` or an unknown ``zero_mean``.

    Examples:
        >>> coefficient_of_variation([1.0, 1.0, 1.0])
        0.0
        >>> coefficient_of_variation([0.0, 0.0])
        nan
        >>> coefficient_of_variation([0.0, 0.0], zero_mean="zero")
        0.0
    """
    arr = np.asarray(list(values), dtype=np.float64)
    if ddof < 0:
        raise ValueError(f"ddof must be >= 0, got {ddof}")
    if zero_mean not in ("nan", "zero"):
        raise ValueError(f"zero_mean must be 'nan' or 'zero', got {zero_mean!r}")
    if arr.ndim != 1 or arr.size <= ddof:
        raise ValueError(
            f"coefficient_of_variation needs a flat sequence of more than ddof={ddof} values, got shape {arr.shape}; "
            "pass more tasks/seeds or ddof=0"
        )
    mean = float(arr.mean())
    std = float(arr.std(ddof=ddof))
    if mean == 0.0:
        return math.nan if zero_mean == "nan" else 0.0
    return std / mean


def mean_success(per_task: Mapping[str, float] | Sequence[float]) -> float:
    """Mean of the per-task success rates (Table 1's "Mean").

    Examples:
        >>> mean_success({"a": 0.5, "b": 0.25})
        0.375
    """
    values = list(per_task.values()) if isinstance(per_task, Mapping) else list(per_task)
    if not values:
        raise ValueError("mean_success needs at least one task")
    return float(np.mean(values))


def t_cv(per_task: Mapping[str, float] | Sequence[float], *, ddof: int = 1, zero_mean: ZeroMean = "nan") -> float:
    """T-CV: the coefficient of variation across the per-task success rates.

    Args:
        per_task: each task's success, already averaged over seeds and epochs.

    Examples:
        >>> round(t_cv([0.2, 0.4]), 4)
        0.4714
    """
    values = list(per_task.values()) if isinstance(per_task, Mapping) else list(per_task)
    return coefficient_of_variation(values, ddof=ddof, zero_mean=zero_mean)


def s_cv(
    per_task_seed: Mapping[str, Mapping[int, float] | Sequence[float]],
    *,
    ddof: int = 1,
    zero_mean: ZeroMean = "nan",
) -> float:
    """S-CV: for each task the CV of its per-seed success rates, averaged over tasks.

    Tasks whose CV is undefined (zero mean with ``zero_mean="nan"``) are left out of the average; the result is
    ``nan`` when that leaves none.

    Args:
        per_task_seed: ``{task: {seed: success}}`` (or ``{task: [success per seed]}``), each success already
            averaged over epochs.

    Examples:
        >>> s_cv({"a": [0.2, 0.4], "b": [0.1, 0.1]}) == t_cv([0.2, 0.4]) / 2
        True
        >>> s_cv({"a": [0.2, 0.4], "b": [0.0, 0.0]}) == t_cv([0.2, 0.4])
        True
    """
    if not per_task_seed:
        raise ValueError("s_cv needs at least one task")
    cvs = []
    for task, seeds in per_task_seed.items():
        values = list(seeds.values()) if isinstance(seeds, Mapping) else list(seeds)
        try:
            cvs.append(coefficient_of_variation(values, ddof=ddof, zero_mean=zero_mean))
        except ValueError as err:
            raise ValueError(f"s_cv: task {task!r}: {err}") from None
    defined = [c for c in cvs if not math.isnan(c)]
    if len(defined) < len(cvs):
        log.debug("s_cv: %d of %d tasks have zero mean success and are left out", len(cvs) - len(defined), len(cvs))
    return float(np.mean(defined)) if defined else math.nan


@dataclass(frozen=True)
class SuccessRecord:
    """One evaluation: the success rate of ``method`` on ``task`` for ``seed`` after finetuning epoch ``epoch``."""

    #: Algorithm name, e.g. ``"skills"``, ``"bc"``, ``"bc_untrained"``.
    method: str
    #: Task name.
    task: str
    #: Training seed.
    seed: int
    #: Finetuning epoch after which the policy was evaluated (0 = before finetuning).
    epoch: int
    #: Fraction of successful rollouts, in [0, 1].
    success: float
    #: How many rollouts the rate is over.
    num_rollouts: int = 0
    #: Pretraining epochs of the checkpoint that was finetuned (-1 = not applicable).
    pretrain_epochs: int = -1

    def __post_init__(self):
        if not 0.0 <= float(self.success) <= 1.0:
            raise ValueError(f"success must be a rate in [0, 1], got {self.success} for {self.method}/{self.task}")


_FIELDS = [f.name for f in dataclasses.fields(SuccessRecord)]
_TYPES = {"seed": int, "epoch": int, "success": float, "num_rollouts": int, "pretrain_epochs": int}


class ResultsTable:
    """Success rates per method × task × seed × epoch, with CSV I/O and Table-1 summaries.

    Args:
        records: initial :class:`SuccessRecord` rows.
    """

    def __init__(self, records: Iterable[SuccessRecord] = ()):
        self.records: list[SuccessRecord] = list(records)

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return f"ResultsTable(records={len(self.records)}, methods={self.methods()})"

    def add(self, **fields) -> SuccessRecord:
        """Append one row (keyword arguments of :class:`SuccessRecord`) and return it."""
        record = SuccessRecord(**fields)
        self.records.append(record)
        return record

    def extend(self, other: "ResultsTable | Iterable[SuccessRecord]") -> "ResultsTable":
        """Append the rows of another table; returns self."""
        self.records.extend(other.records if isinstance(other, ResultsTable) else other)
        return self

    def methods(self) -> list[str]:
        """Method names in first-seen order."""
        return list(dict.fromkeys(r.method for r in self.records))

    def filter(self, **conditions) -> "ResultsTable":
        """The rows whose fields equal ``conditions`` (a value may also be a list/tuple/set of allowed values)."""
        for name in conditions:
            if name not in _FIELDS:
                raise KeyError(f"ResultsTable.filter: unknown field {name!r} (valid: {_FIELDS})")

        def keep(r):
            for name, want in conditions.items():
                have = getattr(r, name)
                if isinstance(want, (list, tuple, set, frozenset)):
                    if have not in want:
                        return False
                elif have != want:
                    return False
            return True

        return ResultsTable(r for r in self.records if keep(r))

    # ------------------------------------------------------------------ aggregation
    def per_task_seed(self, method: str | None = None, *, epochs: Sequence[int] | None = None) -> dict[str, dict[int, float]]:
        """``{task: {seed: success averaged over epochs}}`` (for one method, optionally some epochs only)."""
        rows = self._select(method, epochs)
        acc: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r in rows:
            acc[r.task][r.seed].append(float(r.success))
        return {task: {seed: float(np.mean(v)) for seed, v in sorted(seeds.items())} for task, seeds in acc.items()}

    def per_task(self, method: str | None = None, *, epochs: Sequence[int] | None = None) -> dict[str, float]:
        """``{task: success averaged over seeds and epochs}``, Table 1's per-task columns."""
        return {task: float(np.mean(list(seeds.values()))) for task, seeds in self.per_task_seed(method, epochs=epochs).items()}

    def curve(self, method: str | None = None) -> dict[int, dict[int, float]]:
        """``{epoch: {seed: success averaged over tasks}}``, the data of a Figure-1 curve."""
        rows = self._select(method, None)
        acc: dict[int, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r in rows:
            acc[r.epoch][r.seed].append(float(r.success))
        return {e: {s: float(np.mean(v)) for s, v in sorted(seeds.items())} for e, seeds in sorted(acc.items())}

    def summary(
        self, method: str | None = None, *, epochs: Sequence[int] | None = None, ddof: int = 1, zero_mean: ZeroMean = "nan"
    ) -> dict:
        """Table-1 row of ``method``: ``mean_success``, ``t_cv``, ``s_cv``, ``per_task``, ``num_tasks``, ``num_seeds``.

        ``t_cv`` is ``nan`` with a single task and ``s_cv`` is ``nan`` with a single seed (with ``ddof=1`` a CV
        needs at least two values): they are reported only "where meaningful".
        """
        pts = self.per_task_seed(method, epochs=epochs)
        if not pts:
            raise ValueError(f"ResultsTable.summary: no rows for method={method!r} epochs={epochs} (methods: {self.methods()})")
        per_task = {task: float(np.mean(list(seeds.values()))) for task, seeds in pts.items()}
        num_seeds = max(len(s) for s in pts.values())
        tcv = t_cv(per_task, ddof=ddof, zero_mean=zero_mean) if len(per_task) > ddof else math.nan
        scv = s_cv(pts, ddof=ddof, zero_mean=zero_mean) if min(len(s) for s in pts.values()) > ddof else math.nan
        return {
            "mean_success": mean_success(per_task),
            "t_cv": tcv,
            "s_cv": scv,
            "per_task": per_task,
            "num_tasks": len(per_task),
            "num_seeds": num_seeds,
        }

    def _select(self, method, epochs):
        rows = self.records
        if method is not None:
            rows = [r for r in rows if r.method == method]
        if epochs is not None:
            allowed = set(epochs)
            rows = [r for r in rows if r.epoch in allowed]
        return rows

    # ------------------------------------------------------------------ I/O
    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write all rows to ``path`` (atomically: a temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=_FIELDS)
            writer.writeheader()
            for r in self.records:
                writer.writerow(dataclasses.asdict(r))
        os.replace(tmp, path)
        return path

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> "ResultsTable":
        """Read a table written by :meth:`to_csv`.

        Raises:
            FileNotFoundError: no file at ``path``.
            KeyError: a required column is missing.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no results CSV at {path}")
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            required = {"method", "task", "seed", "epoch", "success"}
            missing = required - set(reader.fieldnames or [])
            if missing:
                raise KeyError(f"{path}: missing columns {sorted(missing)} (found: {reader.fieldnames})")
            rows = []
            for row in reader:
                fields = {k: _TYPES.get(k, str)(v) for k, v in row.items() if k in _FIELDS and v != ""}
                rows.append(SuccessRecord(**fields))
        return cls(rows)

    def format_summary(self, methods: Sequence[str] | None = None, *, ddof: int = 1) -> str:
        """A plain-text Table-1-style table: one row per method, per-task success, Mean, T-CV, S-CV."""
        methods = list(methods) if methods is not None else self.methods()
        tasks = list(dict.fromkeys(r.task for r in self.records))
        head = ["method"] + tasks + ["Mean", "T-CV", "S-CV"]
        lines = [head]
        for m in methods:
            s = self.summary(m, ddof=ddof)
            cells = [m] + [f"{s['per_task'][t]:.2f}" if t in s["per_task"] else "-" for t in tasks]
            cells += [f"{s['mean_success']:.2f}", _fmt(s["t_cv"]), _fmt(s["s_cv"])]
            lines.append(cells)
        widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
        return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in lines)


def _fmt(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.2f}"


# ---------------------------------------------------------------------- skill segmentation statistics
def skill_segments(indices: Sequence[int]) -> list[tuple[int, int, int]]:
    """Runs of constant skill index: ``[(skill, start, end_exclusive), ...]``.

    Examples:
        >>> skill_segments([3, 3, 1, 1, 1, 3])
        [(3, 0, 2), (1, 2, 5), (3, 5, 6)]
    """
    seq = [int(i) for i in (indices.tolist() if hasattr(indices, "tolist") else indices)]
    out = []
    start = 0
    for t in range(1, len(seq) + 1):
        if t == len(seq) or seq[t] != seq[start]:
            out.append((seq[start], start, t))
            start = t
    return out


def segment_statistics(sequences: Iterable[Sequence[int]], num_skills: int | None = None) -> dict:
    """How the (argmax) skills segment a set of demos: does it switch every step, or never?

    Args:
        sequences: per demo, the skill index at every valid step (padding already removed).
        num_skills: K, to size ``usage``; defaults to the largest index + 1.

    Returns:
        ``mean_segment_length`` (steps per run of one skill), ``segments_per_episode``, ``switch_rate`` (fraction of
        steps where the skill changes), ``skills_used`` (distinct skills seen), ``usage`` (fraction of steps per
        skill), ``mean_episode_length``.

    Examples:
        >>> stats = segment_statistics([[0, 0, 1, 1], [1, 1, 1, 1]])
        >>> stats["mean_segment_length"], stats["segments_per_episode"], stats["skills_used"], stats["usage"]
        (2.6666666666666665, 1.5, 2, [0.25, 0.75])
    """
    seqs = [[int(i) for i in (s.tolist() if hasattr(s, "tolist") else s)] for s in sequences]
    seqs = [s for s in seqs if s]
    if not seqs:
        raise ValueError("segment_statistics needs at least one non-empty sequence")
    k = num_skills if num_skills is not None else max(max(s) for s in seqs) + 1
    counts = np.zeros(k, dtype=np.float64)
    segs, switches, steps = 0, 0, 0
    for s in seqs:
        runs = skill_segments(s)
        segs += len(runs)
        switches += len(runs) - 1
        steps += len(s)
        for i in s:
            if i >= k:
                raise ValueError(f"skill index {i} >= num_skills={k}")
            counts[i] += 1
    return {
        "mean_segment_length": steps / segs,
        "segments_per_episode": segs / len(seqs),
        "switch_rate": switches / max(steps - len(seqs), 1),
        "skills_used": int((counts > 0).sum()),
        "usage": (counts / counts.sum()).tolist(),
        "mean_episode_length": steps / len(seqs),
    }
