import math

import numpy as np
import pytest

from torchrl_skills.evaluation.metrics import (
    ResultsTable,
    SuccessRecord,
    coefficient_of_variation,
    mean_success,
    s_cv,
    segment_statistics,
    skill_segments,
    t_cv,
)

# Paper A, Table 1: per-task means (unseen tasks 1-10) and the printed T-CV.
TABLE1 = {
    "PS PT=5": ([0.17, 0.08, 0.25, 0.13, 0.16, 0.23, 0.27, 0.33, 0.39, 0.24], 0.42),
    "PRISE PT=5": ([0.02, 0.02, 0.02, 0.01, 0.02, 0.08, 0.00, 0.00, 0.01, 0.05], 1.06),
    "BC PT=5": ([0.02, 0.01, 0.06, 0.03, 0.24, 0.13, 0.02, 0.10, 0.05, 0.07], 0.94),
    "BC PT=20": ([0.00, 0.04, 0.02, 0.01, 0.18, 0.12, 0.12, 0.24, 0.45, 0.31], 1.00),
}


def _slow_cv(values, ddof):
    n = len(values)
    m = sum(values) / n
    var = sum((v - m) ** 2 for v in values) / (n - ddof)
    return math.sqrt(var) / m


@pytest.mark.parametrize("row", sorted(TABLE1))
def test_t_cv_reproduces_table1(row):
    per_task, printed = TABLE1[row]
    sample = t_cv(per_task)  # ddof=1 default
    population = t_cv(per_task, ddof=0)
    assert sample == pytest.approx(_slow_cv(per_task, 1))
    assert population == pytest.approx(_slow_cv(per_task, 0))
    # NOTES.md: the sample std is closer to the printed value (rounded per-task means explain the rest)
    assert abs(sample - printed) <= abs(population - printed)
    assert abs(sample - printed) < 0.035


def test_table1_values_from_notes():
    assert round(t_cv(TABLE1["PS PT=5"][0]), 2) == 0.41
    assert round(t_cv(TABLE1["PRISE PT=5"][0]), 2) == 1.07
    assert round(t_cv(TABLE1["BC PT=5"][0], ddof=0), 2) == 0.91


def test_s_cv_hand_computed():
    data = {"a": {95: 0.1, 96: 0.3, 97: 0.2}, "b": {95: 0.5, 96: 0.5, 97: 0.2}}
    cv_a = np.std([0.1, 0.3, 0.2], ddof=1) / 0.2
    cv_b = np.std([0.5, 0.5, 0.2], ddof=1) / 0.4
    assert s_cv(data) == pytest.approx((cv_a + cv_b) / 2)
    assert s_cv(data, ddof=0) == pytest.approx(
        (np.std([0.1, 0.3, 0.2]) / 0.2 + np.std([0.5, 0.5, 0.2]) / 0.4) / 2
    )


def test_zero_mean_behaviour():
    assert math.isnan(coefficient_of_variation([0.0, 0.0, 0.0]))
    assert coefficient_of_variation([0.0, 0.0, 0.0], zero_mean="zero") == 0.0
    # tasks at zero are left out of S-CV ...
    assert s_cv({"a": [0.0, 0.0], "b": [0.0, 0.2]}) == pytest.approx(math.sqrt(2))
    # ... or count as 0 when asked
    assert s_cv({"a": [0.0, 0.0], "b": [0.0, 0.2]}, zero_mean="zero") == pytest.approx(math.sqrt(2) / 2)
    assert math.isnan(s_cv({"a": [0.0, 0.0]}))
    assert math.isnan(t_cv([0.0, 0.0]))


def test_errors():
    with pytest.raises(ValueError, match="more than ddof=1"):
        coefficient_of_variation([0.3])
    with pytest.raises(ValueError, match="ddof must be"):
        coefficient_of_variation([0.3, 0.2], ddof=-1)
    with pytest.raises(ValueError, match="zero_mean"):
        coefficient_of_variation([0.3, 0.2], zero_mean="skip")
    with pytest.raises(ValueError, match="at least one task"):
        mean_success([])
    with pytest.raises(ValueError, match=r"success must be a rate in \[0, 1\]"):
        SuccessRecord(method="m", task="t", seed=0, epoch=0, success=1.5)
    with pytest.raises(ValueError, match="task 'a'"):
        s_cv({"a": [0.2]})


def _table():
    table = ResultsTable()
    rng = np.random.default_rng(0)
    truth = {}
    for method in ("skills", "bc"):
        for task in ("t1", "t2", "t3"):
            for seed in (95, 96, 97):
                for epoch in (1, 2, 3, 4):
                    s = float(rng.integers(0, 11)) / 10
                    truth[method, task, seed, epoch] = s
                    table.add(method=method, task=task, seed=seed, epoch=epoch, success=s, num_rollouts=10)
    return table, truth


def test_table_summary_matches_direct_computation():
    table, truth = _table()
    s = table.summary("skills")
    per_task = {t: np.mean([truth["skills", t, sd, e] for sd in (95, 96, 97) for e in (1, 2, 3, 4)]) for t in ("t1", "t2", "t3")}
    per_seed = {t: [np.mean([truth["skills", t, sd, e] for e in (1, 2, 3, 4)]) for sd in (95, 96, 97)] for t in ("t1", "t2", "t3")}
    assert s["per_task"] == pytest.approx(per_task)
    assert s["mean_success"] == pytest.approx(np.mean(list(per_task.values())))
    assert s["t_cv"] == pytest.approx(_slow_cv(list(per_task.values()), 1))
    assert s["s_cv"] == pytest.approx(np.mean([_slow_cv(v, 1) for v in per_seed.values()]))
    assert (s["num_tasks"], s["num_seeds"]) == (3, 3)
    # an epoch subset is honoured
    s2 = table.summary("skills", epochs=[4])
    assert s2["per_task"]["t1"] == pytest.approx(np.mean([truth["skills", "t1", sd, 4] for sd in (95, 96, 97)]))
    curve = table.curve("bc")
    assert curve[2][96] == pytest.approx(np.mean([truth["bc", t, 96, 2] for t in ("t1", "t2", "t3")]))


def test_single_task_or_seed_gives_nan_cv():
    table = ResultsTable()
    for seed in (0, 1):
        table.add(method="m", task="only", seed=seed, epoch=1, success=0.5)
    s = table.summary("m")
    assert math.isnan(s["t_cv"]) and s["s_cv"] == 0.0
    with pytest.raises(ValueError, match="no rows for method='x'"):
        table.summary("x")


def test_csv_roundtrip(tmp_path):
    table, _ = _table()
    path = table.to_csv(tmp_path / "r.csv")
    back = ResultsTable.from_csv(path)
    assert back.records == table.records
    assert back.methods() == ["skills", "bc"]
    assert len(back.filter(method="bc", epoch=[1, 2])) == 3 * 3 * 2
    text = back.format_summary()
    assert "T-CV" in text and "skills" in text
    with pytest.raises(KeyError, match="unknown field"):
        back.filter(algo="bc")
    (tmp_path / "bad.csv").write_text("method,task\nm,t\n")
    with pytest.raises(KeyError, match="missing columns"):
        ResultsTable.from_csv(tmp_path / "bad.csv")
    with pytest.raises(FileNotFoundError):
        ResultsTable.from_csv(tmp_path / "none.csv")


def test_segments_and_statistics():
    assert skill_segments([]) == []
    assert skill_segments([2]) == [(2, 0, 1)]
    per_step = segment_statistics([[0, 1, 0, 1]])
    assert per_step["switch_rate"] == 1.0 and per_step["mean_segment_length"] == 1.0
    constant = segment_statistics([[4, 4, 4], [4, 4]], num_skills=5)
    assert constant["switch_rate"] == 0.0 and constant["skills_used"] == 1
    assert constant["usage"] == [0, 0, 0, 0, 1.0]
    with pytest.raises(ValueError, match="num_skills"):
        segment_statistics([[3]], num_skills=2)
