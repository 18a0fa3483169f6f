"""Offline checkpoint and seed selection (Paper B, Appendix A.2).

Paper B selects policies without online evaluation: for each training setting it trains 5 seeds,
keeps the 3 whose checkpoints have the lowest mean squared action error on held-out validation
demonstrations, and reports the mean and standard error of those 3.

* :func:`select_checkpoint`: the index of the lowest held-out MSE among one seed's checkpoints.
* :func:`select_seeds`: the ``k`` (3) of ``n`` (5) seeds with the lowest MSE, and the mean +-
  standard error (``std(ddof=1) / sqrt(k)``) of their success rates.

Reference:
    Paper B, Appendix A.2 ("choose the 3 seeds with lowest mean squared error on a held-out set of
    validation demonstrations ... report the mean and standard error").
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Hashable, Mapping, Sequence

__all__ = ["SeedSelection", "mean_stderr", "select_checkpoint", "select_seeds"]


def _finite(values: Sequence[float], name: str) -> list[float]:
    out = [float(v) for v in values]
    bad = [v for v in out if not math.isfinite(v)]
    if bad:
        raise ValueError(f"{name} contains non-finite values {bad}")
    return out


def mean_stderr(values: Sequence[float], *, ddof: int = 1) -> tuple[float, float]:
    """Mean and standard error ``std(ddof) / sqrt(n)``; the error is NaN when ``n <= ddof``.

    Examples:
        >>> m, se = mean_stderr([0.5, 0.7, 0.9])
        >>> round(m, 3), round(se, 4)
        (0.7, 0.1155)
    """
    v = _finite(values, "values")
    if not v:
        raise ValueError("mean_stderr needs at least one value")
    n = len(v)
    mean = sum(v) / n
    if n <= ddof:
        return mean, float("nan")
    var = sum((x - mean) ** 2 for x in v) / (n - ddof)
    return mean, math.sqrt(var) / math.sqrt(n)


def select_checkpoint(val_mse: Sequence[float]) -> int:
    """Index of the checkpoint with the lowest held-out action MSE (first one on ties).

    Examples:
        >>> select_checkpoint([0.30, 0.12, 0.12, 0.20])
        1
    """
    v = _finite(val_mse, "val_mse")
    if not v:
        raise ValueError("select_checkpoint needs at least one checkpoint MSE")
    return min(range(len(v)), key=lambda i: v[i])


@dataclass
class SeedSelection:
    """Result of :func:`select_seeds`.

    Attributes:
        selected: ids of the kept seeds, lowest MSE first.
        mean: mean success of the kept seeds.
        stderr: standard error (``std(ddof) / sqrt(k)``) of their success.
        success: success of each kept seed, in ``selected`` order.
        mse: held-out MSE of each kept seed, in ``selected`` order.
        rejected: ids of the dropped seeds.
    """

    selected: list
    mean: float
    stderr: float
    success: list[float] = field(default_factory=list)
    mse: list[float] = field(default_factory=list)
    rejected: list = field(default_factory=list)


def select_seeds(
    val_mse: Mapping[Hashable, float] | Sequence[float],
    success: Mapping[Hashable, float] | Sequence[float],
    *,
    k: int = 3,
    ddof: int = 1,
) -> SeedSelection:
    """Keeps the ``k`` seeds with the lowest held-out MSE; mean +- standard error of their success.

    Args:
        val_mse: held-out action MSE per seed (the selected checkpoint's), as ``{seed: mse}`` or a
            list indexed by seed position.
        success: success rate per seed, same keys / length as ``val_mse``.

    Keyword Args:
        k (int): seeds kept. Defaults to 3 (of Paper B's 5).
        ddof (int): degrees of freedom of the std. Defaults to 1 (sample std).

    Ties in MSE keep the seed listed first.

    Examples:
        >>> r = select_seeds({0: 0.10, 1: 0.40, 2: 0.05, 3: 0.30, 4: 0.20},
        ...                  {0: 0.6, 1: 1.0, 2: 0.8, 3: 0.0, 4: 0.4})
        >>> r.selected, round(r.mean, 3), round(r.stderr, 3)
        ([2, 0, 4], 0.6, 0.115)
    """
    if isinstance(val_mse, Mapping) != isinstance(success, Mapping):
        raise TypeError("val_mse and success must both be mappings {seed: value} or both sequences")
    if isinstance(val_mse, Mapping):
        ids = list(val_mse.keys())
        missing = [s for s in ids if s not in success]
        extra = [s for s in success if s not in val_mse]
        if missing or extra:
            raise ValueError(f"val_mse and success must have the same seeds; only in val_mse: {missing}, only in success: {extra}")
        mse = _finite([val_mse[s] for s in ids], "val_mse")
        suc = _finite([success[s] for s in ids], "success")
    else:
        if len(val_mse) != len(success):
            raise ValueError(f"val_mse has {len(val_mse)} seeds but success has {len(success)}")
        ids = list(range(len(val_mse)))
        mse = _finite(val_mse, "val_mse")
        suc = _finite(success, "success")
    if not 1 <= k <= len(ids):
        raise ValueError(f"k={k} must be between 1 and the number of seeds ({len(ids)})")
    order = sorted(range(len(ids)), key=lambda i: mse[i])
    keep, drop = order[:k], order[k:]
    mean, se = mean_stderr([suc[i] for i in keep], ddof=ddof)
    return SeedSelection(
        selected=[ids[i] for i in keep],
        mean=mean,
        stderr=se,
        success=[suc[i] for i in keep],
        mse=[mse[i] for i in keep],
        rejected=[ids[i] for i in drop],
    )
