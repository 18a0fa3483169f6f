"""Paper B's three takeaways as pre-registered one-sided contrasts, tested with the encoder as the unit.

For a shift with an in-distribution magnitude ``in``, its largest magnitude ``far`` and its most diverse one
``wide`` (:data:`LARGEST`, :data:`DIVERSE`), and success rates averaged over the encoders (pretraining seeds) of a
magnitude:

* **T1** = frozen(in) − frozen(far) > 0: frozen representations do worse as the shift grows (Takeaway 1);
* **T2** = [LP-FT(far) − frozen(far)] − [LP-FT(in) − frozen(in)] > 0: finetuning *recovers* what the shift took,
  i.e. the interaction, not LP-FT − frozen alone (which also holds in distribution) (Takeaway 2);
* **T3** = LP-FT(wide) − LP-FT(in) > 0: the most diverse pretraining data adapts best (Takeaway 3).

**Uncertainty.** Each encoder contributes its rollouts pooled over its kept BC seeds. A cluster bootstrap resamples
the encoders of every magnitude (the unit where the shift is applied) and, within each drawn encoder, its rollouts
(a binomial draw); the terms of one magnitude (frozen and LP-FT of the same encoders) are resampled together. The
standard error is the bootstrap's, floored at the binomial SE of the pooled rollouts (with one encoder per
magnitude the bootstrap sees no between-encoder spread at all). ``p_support`` is the one-sided normal p-value of
the paper's direction, ``p_contradict`` of the opposite one; Holm's step-down correction runs over each family of
tests (:func:`holm`, across shifts with :func:`final_verdicts`). The minimum detectable difference is
``(z_0.95 + z_0.80) · SE`` (one-sided α = 0.05, power 0.8).

**Verdicts.** ``supported`` (Holm-adjusted p_support < α), ``contradicted`` (Holm-adjusted p_contradict < α),
``within noise``, or ``not testable``: a term has no cells, or an encoder the contrast reads is not informative (its
frozen probe does not beat the mean of the random-CNN inits).

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning from Videos Hard for Control?",
    Takeaways 1-3 (§4).

Examples:
    >>> rows = []
    >>> for mag, fr, lp in (("in-dist", 0.8, 0.9), ("shift-3", 0.2, 0.7)):
    ...     for s in range(3):
    ...         rows += [dict(magnitude=mag, objective="vae", mode="frozen", num_demos=10, encoder_seed=s,
    ...                       successes=int(fr * 60), episodes=60),
    ...                  dict(magnitude=mag, objective="vae", mode="lpft", num_demos=10, encoder_seed=s,
    ...                       successes=int(lp * 60), episodes=60)]
    >>> v = shift_contrasts(rows, "camera", n_boot=500)
    >>> [(r["test"], r["estimate"] if r["estimate"] == "n/a" else round(r["estimate"], 2)) for r in v]
    [('T1', 0.6), ('T2', 0.4), ('T3', 'n/a')]
    >>> [r["verdict"] for r in final_verdicts(v)]
    ['supported', 'supported', 'not testable']
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

__all__ = ["LARGEST", "DIVERSE", "IN_DIST", "encoder_units", "contrast", "shift_contrasts", "holm", "final_verdicts"]

#: the in-distribution magnitude of each shift (the target's own data)
IN_DIST = {"task": "in-dist", "camera": "in-dist", "color": "in-dist", "noise": "0.05", "morphology": "in-dist"}
#: the largest magnitude of each shift (T1, T2)
LARGEST = {"task": "ML10-train", "camera": "shift-3", "color": "scene", "noise": "3.2", "morphology": "held-out-1"}
#: the most diverse pretraining data that still holds the target's own (T3)
DIVERSE = {"task": "target+train", "camera": "shift-1", "color": "scene", "noise": "multi-op", "morphology": "+others"}

_Z95, _Z80 = 1.6448536269514722, 0.8416212335729143


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def encoder_units(records: Sequence[Mapping]) -> list[dict]:
    """One row per (magnitude, objective, mode, num_demos, encoder_seed) from cell records: the encoder's
    successes and episodes pooled over its kept BC seeds (``kept_successes`` rates x ``num_episodes``)."""
    out = []
    for r in records:
        n = int(r.get("num_episodes") or 0)
        kept = [float(s) for s in r.get("kept_successes") or []]
        if not n or not kept:
            continue
        per = n // len(kept)
        k = int(round(sum(s * per for s in kept)))
        out.append({"magnitude": r["magnitude"], "objective": r["objective"], "mode": r["mode"],
                    "num_demos": int(r["num_demos"]), "encoder_seed": r.get("encoder_seed"),
                    "successes": k, "episodes": per * len(kept), "informative": r.get("informative")})
    return out


def contrast(units: Sequence[Mapping], terms: Sequence[tuple[str, str, float]], *, n_boot: int = 2000,
             seed: int = 0) -> dict:
    """A weighted sum ``Σ w · mean_e rate(magnitude, mode, e)`` over ``terms`` = ``[(magnitude, mode, w), ...]`` of
    one (objective, num_demos) slice of :func:`encoder_units`, with its cluster-bootstrap uncertainty (module doc).

    Returns:
        ``{"estimate", "se", "se_bootstrap", "se_binomial", "ci": [2.5 %, 97.5 %], "p_support", "p_contradict",
        "mdd", "encoders": {magnitude: n}}``; ``estimate`` is None when a term has no unit.
    """
    import numpy as np

    by: dict = {}
    for u in units:
        by.setdefault(u["magnitude"], {}).setdefault(u["encoder_seed"], {})[u["mode"]] = (u["successes"], u["episodes"])
    for mag, mode, _ in terms:
        if mag not in by or not any(mode in e for e in by[mag].values()):
            return {"estimate": None, "missing": f"{mag}/{mode}"}
    # encoders that have every mode this contrast reads at their magnitude
    modes_of = {}
    for mag, mode, _ in terms:
        modes_of.setdefault(mag, set()).add(mode)
    enc = {mag: [e for e, cells in by[mag].items() if modes_of[mag] <= set(cells)] for mag in modes_of}
    if any(not v for v in enc.values()):
        return {"estimate": None, "missing": "no encoder with every mode at " + ", ".join(m for m, v in enc.items() if not v)}

    def value(pick, rates):
        total = 0.0
        for mag, mode, w in terms:
            total += w * float(np.mean([rates[(mag, mode, e)] for e in pick[mag]]))
        return total

    point = {(mag, mode, e): by[mag][e][mode][0] / by[mag][e][mode][1] for mag, mode, _ in terms for e in enc[mag]}
    estimate = value(enc, point)
    rng = np.random.default_rng(seed)
    reps = np.empty(n_boot)
    for b in range(n_boot):
        pick = {mag: [enc[mag][i] for i in rng.integers(0, len(enc[mag]), len(enc[mag]))] for mag in enc}
        rates = {}
        for mag, mode, _ in terms:
            for e in set(pick[mag]):
                k, n = by[mag][e][mode]
                rates[(mag, mode, e)] = rng.binomial(n, k / n) / n
        reps[b] = value(pick, rates)
    se_boot = float(reps.std(ddof=1)) if n_boot > 1 else 0.0
    var_bin = 0.0
    for mag, mode, w in terms:
        k = sum(by[mag][e][mode][0] for e in enc[mag])
        n = sum(by[mag][e][mode][1] for e in enc[mag])
        p = k / n
        var_bin += w * w * max(p * (1 - p), 0.25 / n) / n  # at p = 0 or 1 the binomial SE is no floor at all
    se_bin = math.sqrt(var_bin)
    se = max(se_boot, se_bin)
    z = estimate / se if se > 0 else (math.inf if estimate > 0 else -math.inf if estimate < 0 else 0.0)
    return {"estimate": estimate, "se": se, "se_bootstrap": se_boot, "se_binomial": se_bin,
            "ci": [float(np.quantile(reps, 0.025)), float(np.quantile(reps, 0.975))],
            "p_support": 1.0 - _phi(z), "p_contradict": _phi(z), "mdd": (_Z95 + _Z80) * se,
            "encoders": {mag: len(v) for mag, v in enc.items()}}


def _terms(shift: str) -> dict:
    i, far, wide = IN_DIST[shift], LARGEST[shift], DIVERSE[shift]
    return {
        "T1": [(i, "frozen", 1.0), (far, "frozen", -1.0)],
        "T2": [(far, "lpft", 1.0), (far, "frozen", -1.0), (i, "lpft", -1.0), (i, "frozen", 1.0)],
        "T3": [(wide, "lpft", 1.0), (i, "lpft", -1.0)] if wide != i else [],
    }


def shift_contrasts(units: Sequence[Mapping], shift: str, *, n_boot: int = 2000, seed: int = 0,
                    informative: Mapping | None = None) -> list[dict]:
    """T1, T2 and T3 of one shift for every (objective, num_demos) present in ``units`` (rows of
    :func:`encoder_units`), before any multiple-test correction.

    ``informative`` maps ``(magnitude, objective, encoder_seed)`` to whether the encoder beats the random-CNN probe;
    a contrast reading a non-informative encoder is ``not testable``. Each row: ``shift``, ``test``, ``objective``,
    ``num_demos``, ``terms`` (text), ``estimate`` (``"n/a"`` when not computable), the fields of :func:`contrast`
    and ``testable`` / ``why``.
    """
    if shift not in IN_DIST:
        raise ValueError(f"unknown shift {shift!r}; valid: {sorted(IN_DIST)}")
    slices = sorted({(u["objective"], u["num_demos"]) for u in units})
    rows = []
    for obj, n in slices:
        sub = [u for u in units if u["objective"] == obj and u["num_demos"] == n]
        for test, terms in _terms(shift).items():
            text = " ".join(f"{'+' if w > 0 else '−'} {mode}({mag})" for mag, mode, w in terms).lstrip("+ ")
            row = {"shift": shift, "test": test, "objective": obj, "num_demos": n, "terms": text}
            if not terms:
                rows.append(row | {"estimate": "n/a", "testable": False, "why": "the most diverse data is the target's"})
                continue
            res = contrast(sub, terms, n_boot=n_boot, seed=seed)
            if res["estimate"] is None:
                rows.append(row | {"estimate": "n/a", "testable": False, "why": f"no cells for {res['missing']}"})
                continue
            bad = []
            if informative is not None:
                for mag in {m for m, _, _ in terms}:
                    for e in {u["encoder_seed"] for u in sub if u["magnitude"] == mag}:
                        if informative.get((mag, obj, e)) is False:
                            bad.append(f"{mag}/seed {e}")
            rows.append(row | res | {"testable": not bad,
                                     "why": ("encoders not informative (probe no better than random): " + ", ".join(sorted(bad)))
                                     if bad else ""})
    return rows


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (monotone, capped at 1), in the input order.

    Examples:
        >>> [round(p, 3) for p in holm([0.01, 0.04, 0.03])]
        [0.03, 0.06, 0.06]
    """
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def final_verdicts(rows: Sequence[Mapping], *, alpha: float = 0.05) -> list[dict]:
    """Holm-adjust the testable rows of :func:`shift_contrasts` (from one shift or several: the family is what is
    passed) in both directions and label each row ``supported`` / ``contradicted`` / ``within noise`` /
    ``not testable``; adds ``p_support_holm`` and ``p_contradict_holm``."""
    rows = [dict(r) for r in rows]
    idx = [i for i, r in enumerate(rows) if r.get("testable")]
    sup = holm([rows[i]["p_support"] for i in idx])
    con = holm([rows[i]["p_contradict"] for i in idx])
    for j, i in enumerate(idx):
        rows[i]["p_support_holm"], rows[i]["p_contradict_holm"] = sup[j], con[j]
        rows[i]["verdict"] = ("supported" if sup[j] < alpha else "contradicted" if con[j] < alpha else "within noise")
    for r in rows:
        r.setdefault("verdict", "not testable")
    return rows
