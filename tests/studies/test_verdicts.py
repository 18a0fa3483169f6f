"""Paper B's takeaways as contrasts with the encoder as the unit (issue 25): estimates, SEs, Holm, verdicts."""
import math

import pytest

from torchrl_skills.studies.verdicts import contrast, encoder_units, final_verdicts, holm, shift_contrasts


def _units(rates, episodes=60, objective="vae", n=10):
    """rates: {(magnitude, mode): [rate per encoder seed]}"""
    rows = []
    for (mag, mode), per in rates.items():
        for s, r in enumerate(per):
            rows.append(dict(magnitude=mag, objective=objective, mode=mode, num_demos=n, encoder_seed=s,
                             successes=round(r * episodes), episodes=episodes))
    return rows


def test_estimate_and_binomial_floor_by_hand():
    units = _units({("in-dist", "frozen"): [0.5, 0.5, 0.5], ("shift-3", "frozen"): [0.2, 0.2, 0.2]})
    out = contrast(units, [("in-dist", "frozen", 1.0), ("shift-3", "frozen", -1.0)], n_boot=2000)
    assert out["estimate"] == pytest.approx(0.3)
    # every encoder of a magnitude scores the same: the SE is the binomial one of 180 rollouts per term
    binomial = math.sqrt(0.5 * 0.5 / 180 + 0.2 * 0.8 / 180)
    assert out["se_binomial"] == pytest.approx(binomial) and out["se"] >= binomial
    z = out["estimate"] / out["se"]
    assert out["p_support"] == pytest.approx(1 - 0.5 * (1 + math.erf(z / math.sqrt(2))))
    assert out["mdd"] == pytest.approx((1.6448536 + 0.8416212) * out["se"], rel=1e-6)


def test_spread_between_encoders_widens_the_se_beyond_the_binomial():
    same = _units({("in-dist", "frozen"): [0.5, 0.5, 0.5], ("shift-3", "frozen"): [0.3, 0.3, 0.3]})
    spread = _units({("in-dist", "frozen"): [0.1, 0.5, 0.9], ("shift-3", "frozen"): [0.3, 0.3, 0.3]})
    terms = [("in-dist", "frozen", 1.0), ("shift-3", "frozen", -1.0)]
    a, b = contrast(same, terms, n_boot=3000), contrast(spread, terms, n_boot=3000)
    assert a["estimate"] == pytest.approx(b["estimate"])
    assert b["se"] > 2 * a["se"] and b["p_support"] > a["p_support"]


def test_holm_matches_its_definition():
    p = [0.001, 0.02, 0.04, 0.5]
    assert holm(p) == pytest.approx([0.004, 0.06, 0.08, 0.5])
    assert holm([0.03, 0.01]) == pytest.approx([0.03, 0.02])


def test_interaction_not_lpft_minus_frozen():
    """LP-FT beating frozen by the same amount in and out of distribution is no recovery: T2 = 0."""
    units = _units({("in-dist", "frozen"): [0.4] * 3, ("in-dist", "lpft"): [0.7] * 3,
                    ("shift-3", "frozen"): [0.1] * 3, ("shift-3", "lpft"): [0.4] * 3})
    rows = {r["test"]: r for r in shift_contrasts(units, "camera", n_boot=1000)}
    assert rows["T2"]["estimate"] == pytest.approx(0.0, abs=1e-9)
    assert rows["T1"]["estimate"] == pytest.approx(0.3)
    verdicts = {r["test"]: r["verdict"] for r in final_verdicts(rows.values())}
    assert verdicts["T2"] == "within noise" and verdicts["T1"] == "supported"


def test_contradicted_and_not_testable():
    units = _units({("in-dist", "frozen"): [0.1] * 3, ("shift-3", "frozen"): [0.8] * 3,
                    ("in-dist", "lpft"): [0.5] * 3})
    rows = shift_contrasts(units, "camera", n_boot=1000, informative={("shift-3", "vae", 0): False})
    by = {r["test"]: r for r in final_verdicts(rows)}
    assert by["T1"]["verdict"] == "not testable" and "shift-3/seed 0" in by["T1"]["why"]
    assert by["T2"]["verdict"] == "not testable" and "no cells for shift-3/lpft" in by["T2"]["why"]
    rows = shift_contrasts(units, "camera", n_boot=1000)
    by = {r["test"]: r for r in final_verdicts(rows)}
    assert by["T1"]["verdict"] == "contradicted" and by["T1"]["estimate"] == pytest.approx(-0.7)


def test_encoder_units_pool_the_kept_seeds():
    rec = {"magnitude": "in-dist", "objective": "vae", "mode": "frozen", "num_demos": 10, "encoder_seed": 2,
           "kept_successes": [0.5, 0.25, 1.0], "num_episodes": 60}
    (u,) = encoder_units([rec])
    assert (u["successes"], u["episodes"], u["encoder_seed"]) == (35, 60, 2)
