"""Comparing a rerun with a reference run (issue 29): rows outside the reference's 95 % intervals."""
import math

from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.evaluation.report import compare_to_reference, format_comparison
from torchrl_skills.evaluation.stats import wilson_interval


def _table(rates):
    t = ResultsTable()
    for (method, task), per_seed in rates.items():
        for seed, rate in zip((95, 96, 97), per_seed):
            t.add(method=method, task=task, seed=seed, epoch=50, success=rate, num_rollouts=20)
    return t


REF = {("bc", "LiftHigh"): [0.5, 0.8, 0.25], ("bc", "Can"): [0.2, 0.0, 0.0], ("skills", "LiftHigh"): [0.0, 0.0, 0.0],
       ("skills", "Can"): [0.0, 0.0, 0.0]}


def test_a_rerun_of_the_same_numbers_is_inside_everywhere():
    out = compare_to_reference(_table(REF), _table(REF), n_boot=500)
    assert len(out["rows"]) == 6 and out["outside"] == []
    assert "6 of 6 rows inside" in format_comparison(out)


def test_rows_that_moved_are_listed_and_all_failure_rows_use_wilson():
    moved = dict(REF)
    moved[("bc", "LiftHigh")] = [0.0, 0.05, 0.0]  # far below the reference's interval
    moved[("skills", "Can")] = [0.2, 0.25, 0.3]  # the reference failed every rollout: Wilson of 0/60
    moved[("prise", "Can")] = [0.3, 0.3, 0.3]
    out = compare_to_reference(_table(moved), _table(REF), n_boot=500)
    outside = {(r["method"], r["task"]) for r in out["outside"]}
    assert ("bc", "LiftHigh") in outside and ("skills", "Can") in outside and ("bc", "Can") not in outside
    can = next(r for r in out["rows"] if (r["method"], r["task"]) == ("skills", "Can"))
    assert can["interval"] == "wilson" and math.isclose(can["high"], wilson_interval(0, 60)[1])
    assert out["only_here"] == ["prise"] and out["only_in_reference"] == []
    assert "OUTSIDE bc LiftHigh" in format_comparison(out)
