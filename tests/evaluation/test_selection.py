import math

import pytest

from torchrl_skills.evaluation import mean_stderr, select_checkpoint, select_seeds


def test_select_seeds_hand_example():
    mse = {10: 0.30, 11: 0.05, 12: 0.20, 13: 0.50, 14: 0.10}
    success = {10: 0.2, 11: 0.9, 12: 0.5, 13: 1.0, 14: 0.7}
    r = select_seeds(mse, success)
    assert r.selected == [11, 14, 12]
    assert sorted(r.rejected) == [10, 13]
    assert r.success == [0.9, 0.7, 0.5]
    # mean 0.7; sample std = sqrt(((0.2)^2 + 0 + (0.2)^2) / 2) = 0.2; stderr = 0.2 / sqrt(3)
    assert r.mean == pytest.approx(0.7)
    assert r.stderr == pytest.approx(0.2 / math.sqrt(3))


def test_select_seeds_sequence_ties_and_ddof():
    r = select_seeds([0.1, 0.1, 0.3, 0.2, 0.1], [1.0, 0.0, 0.5, 0.5, 0.5], k=3)
    assert r.selected == [0, 1, 4]  # ties keep the first listed
    r0 = select_seeds([0.1, 0.1, 0.3, 0.2, 0.1], [1.0, 0.0, 0.5, 0.5, 0.5], k=3, ddof=0)
    assert r0.stderr == pytest.approx(math.sqrt(((0.5) ** 2 * 2) / 3) / math.sqrt(3))


def test_mean_stderr_and_checkpoint():
    m, se = mean_stderr([1.0])
    assert m == 1.0 and math.isnan(se)
    assert select_checkpoint([0.5, 0.2, 0.3]) == 1


def test_errors():
    with pytest.raises(ValueError, match="same seeds"):
        select_seeds({0: 0.1, 1: 0.2, 2: 0.3}, {0: 1.0, 1: 1.0, 5: 1.0})
    with pytest.raises(ValueError, match="k=4"):
        select_seeds([0.1, 0.2, 0.3], [1, 1, 1], k=4)
    with pytest.raises(ValueError, match="non-finite"):
        select_seeds([0.1, float("nan"), 0.3], [1, 1, 1], k=2)
    with pytest.raises(TypeError, match="both"):
        select_seeds({0: 0.1}, [1.0], k=1)
    with pytest.raises(ValueError, match="at least one"):
        select_checkpoint([])
