"""Reporting of results tables: comparing a rerun with a reference run.

:func:`compare_to_reference` tells which rows of a rerun (a method overall, or a method on one task) fall outside
the 95 % intervals of a reference run of the same protocol — the check that a result reproduces on another machine
within its uncertainty, not bit for bit.

Examples:
    >>> from torchrl_skills.evaluation.metrics import ResultsTable
    >>> ref, new = ResultsTable(), ResultsTable()
    >>> for s in (95, 96, 97):
    ...     _ = ref.add(method="bc", task="Lift", seed=s, epoch=50, success=0.5, num_rollouts=20)
    ...     _ = new.add(method="bc", task="Lift", seed=s, epoch=50, success=0.0, num_rollouts=20)
    >>> out = compare_to_reference(new, ref, n_boot=200)
    >>> [(r["method"], r["task"], r["inside"]) for r in out["rows"]]
    [('bc', 'Lift', False), ('bc', '(mean)', False)]
"""
from __future__ import annotations

import math
from typing import Any

__all__ = ["compare_to_reference", "format_comparison"]


def _task_table(table, method: str, task: str):
    from torchrl_skills.evaluation.metrics import ResultsTable

    return ResultsTable([r for r in table.records if r.method == method and r.task == task])


def compare_to_reference(table, reference, *, n_boot: int = 2000, seed: int = 0) -> dict:
    """Each (method, task) mean success of ``table`` and each method's mean over tasks, against the hierarchical
    bootstrap 95 % interval of the same row in ``reference``
    (:func:`~torchrl_skills.evaluation.stats.table1_bootstrap`: seeds within task, rollouts within cell).

    A row whose reference interval is a single point (every reference rollout failed, or every one succeeded) is
    judged on the pooled Wilson interval of the reference's rollouts instead (marked ``"wilson"``), since a point
    says nothing about how far a rate may be from it.

    Returns:
        ``{"rows": [{"method", "task" ("(mean)" for the method's mean), "value", "reference", "low", "high",
        "interval" ("bootstrap" or "wilson"), "inside"}], "outside": [the rows with inside False],
        "only_here": [...], "only_in_reference": [...]}`` (methods present in one run only).
    """
    from torchrl_skills.evaluation.stats import table1_bootstrap, wilson_interval

    def wilson(t, method):
        rows = [r for r in t.records if r.method == method]
        n = sum(r.num_rollouts for r in rows)
        k = round(sum(r.success * r.num_rollouts for r in rows))
        return wilson_interval(int(k), int(n)) if n else (math.nan, math.nan)

    def interval(t, method):
        boot = table1_bootstrap(t, method, n_boot=n_boot, seed=seed)["mean_success"]
        lo, hi = boot["low"], boot["high"]
        if lo == hi:
            lo, hi = wilson(t, method)
            return lo, hi, "wilson"
        return lo, hi, "bootstrap"

    mine, theirs = set(table.methods()), set(reference.methods())
    rows: list[dict[str, Any]] = []
    for method in sorted(mine & theirs):
        tasks = sorted({r.task for r in table.records if r.method == method}
                       & {r.task for r in reference.records if r.method == method})
        for task in tasks + ["(mean)"]:
            if task == "(mean)":
                a, b = table.filter(method=method), reference.filter(method=method)
                value = a.summary(method)["mean_success"]
                ref_value = b.summary(method)["mean_success"]
            else:
                a, b = _task_table(table, method, task), _task_table(reference, method, task)
                value, ref_value = a.summary(method)["mean_success"], b.summary(method)["mean_success"]
            lo, hi, kind = interval(b, method)
            inside = bool(lo - 1e-12 <= value <= hi + 1e-12)
            rows.append({"method": method, "task": task, "value": value, "reference": ref_value, "low": lo, "high": hi,
                         "interval": kind, "inside": inside})
    return {"rows": rows, "outside": [r for r in rows if not r["inside"]], "only_here": sorted(mine - theirs),
            "only_in_reference": sorted(theirs - mine)}


def format_comparison(result: dict) -> str:
    """The comparison as plain text: one line per row outside its reference interval, then a count."""
    lines = []
    for r in result["outside"]:
        lines.append(f"  OUTSIDE {r['method']} {r['task'].rsplit('/', 1)[-1]}: {r['value']:.2f}, reference "
                     f"{r['reference']:.2f} [{r['low']:.2f}, {r['high']:.2f}] ({r['interval']})")
    n = len(result["rows"])
    head = (f"compared with the reference: {n - len(result['outside'])} of {n} rows inside the reference's 95% "
            "intervals")
    if result["only_here"] or result["only_in_reference"]:
        head += (f"; methods only here: {result['only_here'] or 'none'}, only in the reference: "
                 f"{result['only_in_reference'] or 'none'}")
    return "\n".join([head] + lines)
