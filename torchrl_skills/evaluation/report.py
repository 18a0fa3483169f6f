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

import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["compare_to_reference", "format_comparison", "format_acting", "table_summaries", "paired_tests", "format_table1",
           "format_demo_curve", "results_markdown", "acting_study_summary", "format_acting_study", "plot_acting_study"]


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


def format_acting(report: dict) -> str:
    """The acting diagnostics as plain-text lines (closed loop per task with Wilson intervals, then the
    teacher-forced scores and π^A's use of the state)."""
    lines = []
    cl = report.get("closed_loop") or {}
    if cl:
        names = list(cl)
        tasks = list(next(iter(cl.values()))["tasks"])
        lines.append("closed loop on pretraining tasks (in distribution; successes/rollouts [Wilson 95%]):")
        for name in names:
            cells = [f"{t.rsplit('/', 1)[-1]} {r['successes']}/{r['rollouts']} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}]"
                     for t, r in ((t, cl[name]["tasks"][t]) for t in tasks)]
            p = cl[name]["pooled"]
            lines.append(f"  {name:<8} " + "  ".join(cells) + f"  pooled {p['successes']}/{p['rollouts']} "
                         f"{p['success']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}]")
        if "ratio" in report:
            lines.append(f"  skills / BC pooled success: {report['ratio']:.2f} (issue 24 asks >= 0.9)")
    tf = report.get("teacher_forced") or {}
    if tf:
        lines.append(f"teacher-forced on the {report.get('teacher_forced_on', 'demos')}:")
        for name, d in tf.items():
            if "q_arm_mse" in d:
                lines.append(
                    f"  {name:<8} q path: arm MSE {d['q_arm_mse']:.4f}, gripper agreement {d['q_gripper_agreement']:.3f}; "
                    f"prior path: arm MSE {d['prior_arm_mse']:.4f}, gripper {d['prior_gripper_agreement']:.3f} "
                    f"(always-open {d['gripper_open_fraction']:.3f})")
                c = d.get("c_saturated")
                if c is None or (isinstance(c, float) and math.isnan(c)):  # the LSTM π^A has no compressed state c
                    use = "(LSTM pi^A: no compressed c)"
                else:
                    use = (f"|c| > 0.99 on {100 * d['c_saturated']:.1f} % of entries, c std within q segments "
                           f"{d['c_segment_std']:.3f}")
                lines.append(
                    f"  {'':<8} pi^A's use of the state: {use}, action std within segments "
                    f"{d['action_segment_std']:.3f} (demos {d['demo_action_segment_std']:.3f})")
            else:
                lines.append(f"  {name:<8} arm MSE {d['arm_mse']:.4f}, gripper agreement {d.get('gripper_agreement', math.nan):.3f}")
    if "state_use" in report:
        lines.append("  state-use checks: " + ", ".join(f"{k}: {'pass' if v else 'FAIL'}" for k, v in report["state_use"].items()))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- Table 1
def table_summaries(table, n_boot: int = 2000, *, seed: int = 0) -> dict:
    """Per method: Table 1's mean success / T-CV / S-CV / per-task means plus their bootstrap 95 % intervals, and
    the Wilson 95 % interval of all the method's rollouts pooled (``ci_pooled_wilson``, with ``successes``).

    The pooled interval is what the table shows for the mean when the bootstrap one is a point: when every rollout
    of the row failed (or every one succeeded), every replicate is 0 (or 1), which says nothing about how low the
    rate may be; ``wilson_interval(0, n)`` gives ``[0, z^2 / (n + z^2)]``. Pooling ignores the seed clustering, which
    only matters when seeds differ, and here they do not.

    Args:
        table (ResultsTable): the evaluations (:class:`~torchrl_skills.evaluation.metrics.ResultsTable`).
        n_boot (int): bootstrap replicates (:func:`~torchrl_skills.evaluation.stats.table1_bootstrap`).
    """
    from torchrl_skills.evaluation.stats import table1_bootstrap, wilson_interval

    out = {}
    for m in table.methods():
        s = table.summary(m)
        boot = table1_bootstrap(table, m, n_boot=n_boot, seed=seed)
        rows = table.filter(method=m).records
        rollouts = int(sum(r.num_rollouts for r in rows))
        successes = int(round(sum(r.success * r.num_rollouts for r in rows)))
        out[m] = {
            "mean_success": s["mean_success"], "t_cv": s["t_cv"], "s_cv": s["s_cv"], "per_task": s["per_task"],
            "num_tasks": s["num_tasks"], "num_seeds": s["num_seeds"],
            "rollouts": rollouts, "successes": successes, "evaluations": len(rows),
            "ci": {k: [boot[k]["low"], boot[k]["high"]] for k in ("mean_success", "t_cv", "s_cv")},
            "ci_pooled_wilson": list(wilson_interval(successes, rollouts)) if rollouts else [math.nan, math.nan],
        }
    return out


def paired_tests(table, pairs) -> dict:
    """Paired tests of method a against method b over their shared (task, seed) cells (success averaged over the
    evaluated epochs, as Table 1's mean): exact sign-flip permutation test and Wilcoxon signed-rank.

    Args:
        table (ResultsTable): the evaluations.
        pairs: ``(a, b)`` method labels; a pair with a method missing, or no shared cell, is left out.

    Returns:
        ``{"a vs b": {"a", "b", "n_pairs", "mean_diff" (a - b), "p_permutation", "p_wilcoxon"}}``.
    """
    from torchrl_skills.evaluation.stats import paired_test

    out = {}
    for la, lb in pairs:
        if la not in table.methods() or lb not in table.methods():
            continue
        xa = {(t, s): v for t, seeds in table.per_task_seed(la).items() for s, v in seeds.items()}
        xb = {(t, s): v for t, seeds in table.per_task_seed(lb).items() for s, v in seeds.items()}
        cells = sorted(set(xa) & set(xb))
        if not cells:
            continue
        va, vb = [xa[k] for k in cells], [xb[k] for k in cells]
        perm = paired_test(va, vb, method="permutation")
        entry = {"a": la, "b": lb, "n_pairs": perm["n_pairs"], "mean_diff": perm["mean_diff"],
                 "p_permutation": perm["p_value"]}
        try:
            entry["p_wilcoxon"] = paired_test(va, vb, method="wilcoxon")["p_value"]
        except (ImportError, ValueError):
            entry["p_wilcoxon"] = float("nan")
        out[f"{la} vs {lb}"] = entry
    return out


def _short(task: str) -> str:
    return task.rsplit("/", 1)[-1]


def _fmt(x, digits: int = 2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _ci(pair) -> str:
    lo, hi = pair
    return "n/a" if lo is None or hi is None or math.isnan(lo) or math.isnan(hi) else f"[{lo:.2f}, {hi:.2f}]"


def _degenerate(pair) -> bool:
    """A bootstrap interval that is a single point (every replicate equal)."""
    lo, hi = pair
    return lo is not None and hi is not None and not math.isnan(lo) and lo == hi


def format_demo_curve(curve: dict) -> str:
    """The demo-count curve as text: one row per method, one column per N (``mean [low, high]``).

    Examples:
        >>> print(format_demo_curve({"bc": {1: (0.1, 0.0, 0.2), 10: (0.5, 0.4, 0.6)}}))
        method  N=1                N=10
        bc      0.10 [0.00, 0.20]  0.50 [0.40, 0.60]
    """
    ns = sorted({n for c in curve.values() for n in c})
    rows = [["method"] + [f"N={n}" for n in ns]]
    for m, c in curve.items():
        rows.append([m] + [f"{c[n][0]:.2f} {_ci(c[n][1:])}" if n in c else "-" for n in ns])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip() for r in rows)


def format_table1(table, summary: dict, paired: dict | None = None) -> str:
    """Plain-text Table 1: per-task success, mean with its 95 % interval, T-CV, S-CV; then the paired tests.

    Args:
        table (ResultsTable): the evaluations (for the task order).
        summary (dict): :func:`table_summaries` of it.
        paired (dict, optional): :func:`paired_tests` of it.
    """
    tasks = list(dict.fromkeys(r.task for r in table.records))
    head = ["method"] + [_short(t) for t in tasks] + ["Mean [95% CI]", "T-CV [95% CI]", "S-CV [95% CI]", "rollouts"]
    lines = [head]
    pooled = []
    for m, s in summary.items():
        mean_ci = _ci(s["ci"]["mean_success"])
        if _degenerate(s["ci"]["mean_success"]):
            mean_ci = _ci(s["ci_pooled_wilson"]) + "W"
            pooled.append(f"{m} ({s['successes']}/{s['rollouts']})")
        lines.append([m] + [_fmt(s["per_task"].get(t)) for t in tasks] + [
            f"{_fmt(s['mean_success'])} {mean_ci}", f"{_fmt(s['t_cv'])} {_ci(s['ci']['t_cv'])}",
            f"{_fmt(s['s_cv'])} {_ci(s['ci']['s_cv'])}", str(s["rollouts"])])
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    text = "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines)
    if pooled:
        text += ("\nW: the bootstrap interval of the mean is a single point (every rollout has the same outcome); shown "
                 "instead is the Wilson 95% interval of all rollouts pooled: " + ", ".join(pooled))
    for name, p in (paired or {}).items():
        text += (f"\npaired test {name}: mean difference {p['mean_diff']:+.3f} over {p['n_pairs']} (task, seed) pairs, "
                 f"p = {_fmt(p['p_permutation'], 3)} (exact permutation), {_fmt(p['p_wilcoxon'], 3)} (Wilcoxon)")
    return text


def results_markdown(table, summary: dict, paired: dict, *, train_tasks, heldout_tasks, seeds, num_rollouts: int,
                     seg: dict | None = None, acting: dict | None = None, collected: dict | None = None,
                     timings: dict | None = None, spent: dict | None = None, comparison: dict | None = None,
                     missing=(), num_cells: int = 0, demo_curve: dict | None = None) -> str:
    """The results markdown of a Table-1 run: the table with its tests, acting in distribution, the segmentation of
    the demos, the demos' provenance, timings, the comparison with a reference run and the cells not finished.

    Args:
        table (ResultsTable), summary (dict), paired (dict): the evaluations, :func:`table_summaries` and
            :func:`paired_tests` of them.

    Keyword Args:
        train_tasks, heldout_tasks: the pretraining and the held-out tasks; seeds: the run's seeds; num_rollouts:
            rollouts per evaluation.
        seg (dict): the segmentation report; acting (dict): :func:`format_acting`'s input; collected (dict): the demos'
            root, content hash and package versions; timings / spent (dict): seconds per stage of this invocation /
            over all of them; comparison (dict): :func:`compare_to_reference` with ``"text"`` and ``"reference"``;
            missing: the cells not finished, of ``num_cells``; demo_curve (dict): ``{method: {N: (mean, low,
            high)}}``, the demo-count curve (:func:`format_demo_curve`).
    """
    collected = collected or {}
    held = ", ".join(_short(t) for t in heldout_tasks)
    train = list(train_tasks)
    train_text = (", ".join(_short(t) for t in train) if len(train) <= 12
                  else f"{len(train)} tasks ({', '.join(_short(t) for t in train[:2])}, ...)")
    lines = [
        "# skills-pipeline results", "",
        f"Pretraining tasks: {train_text}; held out: {held}; seeds: "
        f"{list(seeds)}; {num_rollouts} rollouts per evaluation.", "",
        "```", format_table1(table, summary, paired) if len(table) else "(no evaluations)", "```", "",
        "Mean success averages tasks, seeds and evaluated finetuning epochs (Table 1's convention); T-CV is the "
        "coefficient of variation of the per-task means, S-CV the per-task CV across seeds averaged over tasks "
        "(ddof 1). Intervals: percentile bootstrap (seeds within task, rollouts within cell); W: the pooled Wilson "
        "interval, for a row whose rollouts all have the same outcome.", "",
    ]
    if demo_curve:
        lines += ["## Demo-count curve (held-out tasks)", "",
                  "Mean success over tasks, seeds and evaluated epochs, finetuned on the first N demos of each held-out "
                  "task (95 % interval as in the table; paired tests at each N above):", "",
                  "```", format_demo_curve(demo_curve), "```", "", "![demo-count curve](demo_curve.png)", ""]
    if acting:
        lines += ["## Acting in distribution (pretrained, no finetuning)", "",
                  "Closed loop on pretraining tasks (the same initial states for both methods; pooled over the "
                  "pretraining seeds), then the teacher-forced scores of the acting path:", "",
                  "```", format_acting(acting), "```", ""]
    if seg:
        lines += ["## Skill segmentation of the demos (pretrained q, argmax k)", "",
                  f"mean segment length {seg['mean_segment_length']:.1f} steps, {seg['segments_per_episode']:.1f} "
                  f"segments per demo, {seg['skills_used']} skills used, usage {[round(u, 2) for u in seg['usage']]}", ""]
        vp = seg.get("vs_phases")
        if vp:
            lines += [f"Against the expert phases: NMI {vp['nmi']:.3f} (random segmentation with the same segment "
                      f"lengths {vp['random_nmi_mean']:.3f} ± {vp['random_nmi_std']:.3f}), boundary F1 (±{vp['tolerance']} "
                      f"steps) {vp['f1']:.3f} (random {vp['random_f1_mean']:.3f} ± {vp['random_f1_std']:.3f}), "
                      f"skills per task {vp['mean_skills_used_per_task']:.1f}.", ""]
        mech = seg.get("mechanism")
        if mech:
            lines += [f"Mechanism: posterior entropy {mech['posterior_entropy']:.3f} nats (log K = {mech['log_k']:.3f}); "
                      f"π^A NLL {mech['nll']:.3f}, +{mech['delta_zero_z']:.3f} with z = 0, +{mech['delta_swap_skill']:.3f} "
                      f"with the next skill's z, +{mech['delta_swap_episode']:.3f} with another episode's z; π^K agrees "
                      f"with q on {100 * mech['prior_agreement']:.1f} % of steps.", ""]
    versions = collected.get("package_versions") or {}
    lines += [f"Demos: `{collected.get('root')}`, content hash `{collected.get('content_hash')}` (BLAKE2b of every "
              f"stored leaf; equal hashes = bit-identical demos); "
              + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())), "",
              f"Timings of this invocation (s): {json.dumps(timings or {})}", ""]
    if spent:
        lines += [f"Compute spent on this run directory, summed over {spent.get('invocations', 1)} invocation(s), "
                  f"parallel ones included (s): " + json.dumps({k: v for k, v in spent.items() if k != "invocations"}),
                  ""]
    text = "\n".join(lines)
    if comparison:
        text += f"\n## Against the reference run `{comparison.get('reference')}`\n\n```\n{comparison['text']}\n```\n"
    if missing:
        of = f" of {num_cells}" if num_cells else ""
        text += f"\n**Partial**: {len(missing)}{of} cells have not finished: {', '.join(missing)}.\n"
    return text


# ----------------------------------------------------------------------------- the acting ablation (skills-acting)
def acting_study_summary(rows: list[dict], *, reference: str = "bc", n_boot: int = 2000, seed: int = 0) -> dict:
    """Per method: successes pooled over seeds per task and over tasks (Wilson 95 %), the mean of the per-seed
    success over tasks with a bootstrap interval over seeds (rollouts resampled within each seed and task), the
    ratio of its pooled success to the reference's (bootstrap interval over seeds, paired by seed), and the
    exact sign-flip test of (method − reference) over the (seed, task) cells.

    Examples:
        >>> rows = [dict(method=m, seed=s, task="t", successes=k, rollouts=10) for m, s, k in
        ...         [("bc", 1, 8), ("bc", 2, 6), ("a", 1, 4), ("a", 2, 5)]]
        >>> out = acting_study_summary(rows, n_boot=200)
        >>> out["a"]["pooled"]["successes"], round(out["a"]["ratio"], 3)
        (9, 0.643)
    """
    import numpy as np

    from torchrl_skills.evaluation.stats import paired_test, wilson_interval

    by: dict = {}
    for r in rows:
        by.setdefault(r["method"], {}).setdefault(int(r["seed"]), {})[r["task"]] = (int(r["successes"]), int(r["rollouts"]))
    rng = np.random.default_rng(seed)

    def replicates(method):
        """Bootstrap replicates of the pooled success: seeds with replacement, rollouts within each cell."""
        seeds = sorted(by[method])
        cells = [[by[method][s][t] for t in sorted(by[method][s])] for s in seeds]
        out = np.empty(n_boot)
        pick = rng.integers(0, len(seeds), size=(n_boot, len(seeds)))
        for b in range(n_boot):
            k = n = 0
            for i in pick[b]:
                for succ, roll in cells[i]:
                    k += rng.binomial(roll, succ / roll)
                    n += roll
            out[b] = k / n
        return out, pick

    summary = {}
    ref_reps = None
    for method in [reference] + [m for m in by if m != reference]:
        if method not in by:
            continue
        cells = by[method]
        tasks = sorted({t for s in cells.values() for t in s})
        per_task = {}
        for t in tasks:
            k = sum(cells[s][t][0] for s in cells if t in cells[s])
            n = sum(cells[s][t][1] for s in cells if t in cells[s])
            per_task[t] = {"successes": k, "rollouts": n, "success": k / n, "ci": list(wilson_interval(k, n))}
        k = sum(v["successes"] for v in per_task.values())
        n = sum(v["rollouts"] for v in per_task.values())
        per_seed = {s: sum(c[0] for c in cells[s].values()) / sum(c[1] for c in cells[s].values()) for s in cells}
        reps, _ = replicates(method)
        entry = {"per_task": per_task, "pooled": {"successes": k, "rollouts": n, "success": k / n,
                                                  "ci": list(wilson_interval(k, n))},
                 "per_seed": per_seed, "seed_bootstrap_ci": [float(np.quantile(reps, 0.025)), float(np.quantile(reps, 0.975))],
                 "seeds": len(cells)}
        if method == reference:
            ref_reps = reps
        elif reference in by:
            ref = summary[reference]["pooled"]["success"]
            entry["ratio"] = (k / n) / ref if ref else math.nan
            ratio_reps = reps / np.where(ref_reps > 0, ref_reps, np.nan)
            finite = ratio_reps[np.isfinite(ratio_reps)]
            entry["ratio_ci"] = ([float(np.quantile(finite, 0.025)), float(np.quantile(finite, 0.975))]
                                 if finite.size else [math.nan, math.nan])
            shared = sorted((s, t) for s in cells for t in cells[s] if s in by[reference] and t in by[reference][s])
            if shared:
                a = [cells[s][t][0] / cells[s][t][1] for s, t in shared]
                b = [by[reference][s][t][0] / by[reference][s][t][1] for s, t in shared]
                pt = paired_test(a, b, method="permutation")
                entry["paired"] = {"n_pairs": pt["n_pairs"], "mean_diff": pt["mean_diff"], "p": pt["p_value"]}
        summary[method] = entry
    return summary


def _nanmean(values):
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(vals) / len(vals) if vals else math.nan


def format_acting_study(summary: dict, rows: list[dict], *, reference: str = "bc", target: float = 0.9,
                 markdown: bool = False) -> str:
    """The ablation table: per task and pooled success (Wilson 95 %), the seeds' bootstrap interval, the ratio to
    the reference, the paired test and the teacher-forced scores of the acting path (means over seeds)."""
    tasks = sorted({r["task"] for r in rows})
    head = (["method"] + [t.rsplit("/", 1)[-1] for t in tasks]
            + ["pooled [Wilson 95%]", "seeds' 95% CI", f"/ {reference} [95% CI]", "paired p", "arm MSE", "gripper",
               "|c|>0.99", "action spread"])
    lines = [head]
    for m, s in summary.items():
        mr = [r for r in rows if r["method"] == m]
        p = s["pooled"]
        ratio = (f"{s['ratio']:.2f} [{s['ratio_ci'][0]:.2f}, {s['ratio_ci'][1]:.2f}]"
                 if "ratio" in s and not math.isnan(s["ratio"]) else ("1" if m == reference else "n/a"))
        spread = _nanmean(r["action_segment_std"] for r in mr)
        demo = _nanmean(r["demo_action_segment_std"] for r in mr)
        lines.append(
            [m] + [f"{s['per_task'][t]['successes']}/{s['per_task'][t]['rollouts']} [{s['per_task'][t]['ci'][0]:.2f}, "
                   f"{s['per_task'][t]['ci'][1]:.2f}]" if t in s["per_task"] else "-" for t in tasks]
            + [f"{p['success']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}]",
               f"[{s['seed_bootstrap_ci'][0]:.2f}, {s['seed_bootstrap_ci'][1]:.2f}]", ratio,
               f"{s['paired']['p']:.3f}" if "paired" in s else "-",
               f"{_nanmean(r['arm_mse'] for r in mr):.4f}", f"{_nanmean(r['gripper_agreement'] for r in mr):.3f}",
               "-" if math.isnan(_nanmean(r["c_saturated"] for r in mr)) else f"{_nanmean(r['c_saturated'] for r in mr):.2f}",
               "-" if math.isnan(spread) else f"{spread:.3f} / {demo:.3f}"])
    if markdown:
        out = ["| " + " | ".join(lines[0]) + " |", "|" + "---|" * len(lines[0])]
        out += ["| " + " | ".join(r) + " |" for r in lines[1:]]
        text = "\n".join(out)
    else:
        widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
        text = "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines)
    reached = [m for m, s in summary.items() if m != reference and s.get("ratio", 0) >= target]
    text += (f"\n\nReaching >= {target:g} x {reference}'s pooled success: {', '.join(reached) if reached else 'none'}. "
             "arm MSE and gripper agreement: teacher-forced on the validation demos along the acting path (π^K's "
             "skill and π^Z's mean z for skills); action spread: π^A's arm action std within q's segments / the "
             "demos' own.")
    return text


def plot_acting_study(summary: dict, path: Path, *, reference: str = "bc") -> Path:
    """Bars of the success per task and pooled, with Wilson 95 % intervals, one group per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(summary)
    tasks = sorted({t for s in summary.values() for t in s["per_task"]}) + ["pooled"]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(methods) * len(tasks) / 2 + 2), 3.6))
    width = 0.8 / len(tasks)
    for j, t in enumerate(tasks):
        xs, ys, lo, hi = [], [], [], []
        for i, m in enumerate(methods):
            e = summary[m]["pooled"] if t == "pooled" else summary[m]["per_task"].get(t)
            if e is None:
                continue
            xs.append(i + (j - (len(tasks) - 1) / 2) * width)
            ys.append(e["success"])
            lo.append(e["success"] - e["ci"][0])
            hi.append(e["ci"][1] - e["success"])
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=t.rsplit("/", 1)[-1])
    if reference in summary:
        ax.axhline(0.9 * summary[reference]["pooled"]["success"], color="k", ls="--", lw=0.8,
                   label=f"0.9 x {reference} pooled")
    ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right")
    ax.set_ylabel("success (Wilson 95%)")
    ax.set_ylim(0, 1.05)
    ax.set_title("Closed loop on pretraining tasks (in distribution)")
    ax.legend(fontsize=7, ncol=len(tasks) + 1, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
    return path
