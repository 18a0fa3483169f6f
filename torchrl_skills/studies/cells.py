"""The sweep machinery of Paper B's distribution-shift study: cells, resumable sweeps, tables and plots.

The study (``torchrl-skills study-shift``) sweeps one shift over its magnitudes. For every
(magnitude, objective) it pretrains an encoder; for every (mode, number of demos) it trains ``num_seeds``
BC policies, keeps the ``keep_seeds`` with the lowest held-out action MSE (offline selection) and evaluates
them in the target env. One such training setting is a :class:`Cell`; its result is written atomically to
``<run_dir>/cells/<cell_id>.json``, so a killed sweep resumes where it stopped (:class:`CellStore`,
:func:`run_cells`).

This module never imports a simulator: envs come in as factories (callables returning a TorchRL env).

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning from Videos Hard for
    Control?", §3-§4 and Appendix A.

Examples:
    >>> import tempfile
    >>> store = CellStore(tempfile.mkdtemp())
    >>> cells = [Cell("shift-1", "vae", "frozen", 5), Cell("shift-1", "vae", "lpft", 5)]
    >>> cells[0].cell_id
    'shift-1__vae__frozen__n5'
    >>> records, stats = run_cells(cells, lambda c: {"success_mean": 0.5}, store)
    >>> stats
    {'run': 2, 'skipped': 0}
    >>> records, stats = run_cells(cells, lambda c: {"success_mean": 0.5}, store)
    >>> stats
    {'run': 0, 'skipped': 2}
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from torchrl_skills.utils.run import progress

__all__ = ["Cell", "CellStore", "run_cells", "mean_se", "aggregate_results", "aggregate_by_encoder", "write_csv",
           "plot_shift_results", "REFERENCE_MAGNITUDE"]

log = logging.getLogger(__name__)

#: The magnitude label of reference cells (oracle state, random CNN), which do not depend on the shift.
REFERENCE_MAGNITUDE = "reference"

_SAFE = re.compile(r"[^A-Za-z0-9_.+-]+")


@dataclass(frozen=True)
class Cell:
    """One training setting of the study: its seeds are trained, selected and evaluated together.

    Args:
        magnitude: the shift magnitude's label (e.g. ``"in-dist"``, ``"shift-2"``), or
            :data:`REFERENCE_MAGNITUDE` for the reference policies.
        objective: the pretraining objective (``"vae"``, ``"fp"``, ``"fp_action"``, ``"tcn"``), or a reference
            (``"state"``: BC on the ground-truth state; ``"random_cnn"``: BC through a randomly initialised CNN).
        mode: the adaptation mode (``"frozen"``, ``"lpft"``, ``"finetune"``; references use ``"scratch"``).
        num_demos: the number of downstream demonstrations.
        encoder_seed: the pretraining seed of the cell's encoder (of the random init, for the random-CNN and
            scratch references); None for the oracle-state reference. The encoder is the study's statistical unit.
    """

    magnitude: str
    objective: str
    mode: str
    num_demos: int
    encoder_seed: int | None = None

    @property
    def cell_id(self) -> str:
        """A file-name-safe id, unique per cell."""
        parts = [self.magnitude, self.objective, self.mode, f"n{self.num_demos}"]
        if self.encoder_seed is not None:
            parts.append(f"e{self.encoder_seed}")
        return "__".join(_SAFE.sub("_", p) for p in parts)

    @property
    def is_reference(self) -> bool:
        """Whether this cell is a reference (oracle state / random CNN) rather than a pretrained encoder."""
        return self.magnitude == REFERENCE_MAGNITUDE


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class CellStore:
    """Finished cells on disk, one JSON file each, written atomically (temporary file, then rename).

    Args:
        run_dir: the study's run directory; cells go to ``<run_dir>/cells``.
    """

    def __init__(self, run_dir: str | os.PathLike):
        self.root = Path(run_dir) / "cells"

    def path(self, cell: Cell) -> Path:
        """Where ``cell``'s result lives."""
        return self.root / f"{cell.cell_id}.json"

    def done(self, cell: Cell) -> bool:
        """Whether ``cell`` has a finished result."""
        return self.path(cell).is_file()

    def load(self, cell: Cell) -> dict:
        """The stored result of ``cell``.

        Raises:
            FileNotFoundError: the cell has not finished.
            ValueError: the file is not valid JSON (it was not written by :meth:`save`); delete it to rerun.
        """
        path = self.path(cell)
        if not path.is_file():
            raise FileNotFoundError(f"cell {cell.cell_id!r} has no result at {path}")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a valid cell result ({err}); delete the file to rerun the cell") from None

    def save(self, cell: Cell, record: Mapping[str, Any]) -> Path:
        """Write ``record`` (plus the cell's fields) as ``cell``'s result, atomically."""
        payload = {**asdict(cell), "cell_id": cell.cell_id, **dict(record)}
        path = self.path(cell)
        _atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True, default=float))
        return path

    def records(self) -> list[dict]:
        """All finished results, sorted by cell id."""
        if not self.root.is_dir():
            return []
        return [json.loads(p.read_text()) for p in sorted(self.root.glob("*.json"))]


def run_cells(
    cells: Sequence[Cell],
    fn: Callable[[Cell], Mapping[str, Any]],
    store: CellStore,
    *,
    desc: str = "cells",
    on_done: Callable[[Cell, dict], None] | None = None,
) -> tuple[list[dict], dict]:
    """Run ``fn`` on every cell that has no stored result; load the others. A progress bar counts cells.

    Each result is stored the moment its cell finishes, with its wall time (``wall_s``), so killing the
    sweep loses at most the cell in flight.

    Args:
        cells: the cells, in the order to run them.
        fn: ``cell -> record`` (a JSON-serialisable mapping).
        store: where results are read and written.

    Keyword Args:
        desc: the progress bar's label.
        on_done: called with ``(cell, record)`` after each cell, run or loaded.

    Returns:
        ``(records, {"run": n_run, "skipped": n_skipped})``, records in the order of ``cells``.
    """
    records, n_run, n_skipped = [], 0, 0
    bar = progress(total=len(cells), desc=desc)
    todo = sum(not store.done(c) for c in cells)
    spent = 0.0
    try:
        for i, cell in enumerate(cells):
            if store.done(cell):
                record = store.load(cell)
                n_skipped += 1
            else:
                bar.set_postfix_str(cell.cell_id)
                t0 = time.perf_counter()
                record = dict(fn(cell))
                record["wall_s"] = time.perf_counter() - t0
                store.save(cell, record)
                record = store.load(cell)
                n_run += 1
                spent += record["wall_s"]
                left = todo - n_run
                eta = spent / n_run * left
                log.info("%s: cell %d/%d %s done in %.0f s; %d to run, ETA %.0f min", desc, i + 1, len(cells),
                         cell.cell_id, record["wall_s"], left, eta / 60)
            records.append(record)
            if on_done is not None:
                on_done(cell, record)
            bar.update(1)
    finally:
        bar.close()
    return records, {"run": n_run, "skipped": n_skipped}


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    """Mean and standard error (sample std with ddof = 1, over sqrt(n)); the SE of one value is 0.

    Examples:
        >>> [round(x, 2) for x in mean_se([0.2, 0.4])]
        [0.3, 0.1]
        >>> mean_se([1.0])
        (1.0, 0.0)
    """
    values = [float(v) for v in values]
    if not values:
        raise ValueError("mean_se needs at least one value, got none")
    n = len(values)
    mean = sum(values) / n
    if n == 1:
        return mean, 0.0
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var) / math.sqrt(n)


def aggregate_results(records: Sequence[Mapping[str, Any]], *, demo_counts: Sequence[int] | None = None) -> list[dict]:
    """Pool cells over demo counts, as Figure 4 aggregates "across environments, number of demos, and seeds".

    Every kept seed's success (``record["kept_successes"]``) of every demo count is one sample; the row holds
    their mean ± SE. Rows are keyed by (magnitude, objective, mode).

    Args:
        records: cell results with ``magnitude``, ``objective``, ``mode``, ``num_demos``, ``kept_successes``.

    Keyword Args:
        demo_counts: only pool these demo counts (default: all).
    """
    groups: dict[tuple, list] = defaultdict(list)
    demos: dict[tuple, set] = defaultdict(set)
    phases: dict[tuple, list] = defaultdict(list)
    episodes: dict[tuple, int] = defaultdict(int)
    for rec in records:
        if demo_counts is not None and int(rec["num_demos"]) not in demo_counts:
            continue
        key = (rec["magnitude"], rec["objective"], rec["mode"])
        groups[key].extend(float(s) for s in rec["kept_successes"])
        demos[key].add(int(rec["num_demos"]))
        phases[key].extend(rec.get("kept_best_phases") or [])
        episodes[key] += int(rec.get("num_episodes") or 0)
    rows = []
    for (mag, obj, mode), vals in groups.items():
        mean, se = mean_se(vals)
        ph = phases[(mag, obj, mode)]
        rows.append({
            "magnitude": mag, "objective": obj, "mode": mode, "success_mean": mean, "success_se": se,
            "num_samples": len(vals), "demo_counts": "+".join(str(d) for d in sorted(demos[(mag, obj, mode)])),
            "num_episodes": episodes[(mag, obj, mode)],
            # share of kept seeds whose selected checkpoint trained the encoder (LP-FT: the finetuning phase won)
            "finetune_selected": (sum(p == "finetune" for p in ph) / len(ph)) if ph else None,
        })
    return rows


def aggregate_by_encoder(records: Sequence[Mapping[str, Any]], *, pool_demo_counts: bool = False) -> list[dict]:
    """Success per (magnitude, objective, mode[, num_demos]) with the **encoder** as the unit: each encoder's rate
    is its rollouts pooled over its kept BC seeds; the row holds the mean over encoders ± its SE, the SE floored at
    the binomial SE of all the row's rollouts (with one encoder, or encoders that agree, the between-encoder
    spread says nothing). ``pool_demo_counts`` pools the demo counts (Figure 4's aggregation; an encoder then
    counts once per demo count).

    Examples:
        >>> recs = [dict(magnitude="in-dist", objective="vae", mode="frozen", num_demos=10, encoder_seed=s,
        ...              kept_successes=[r], num_episodes=20) for s, r in enumerate([0.5, 0.7, 0.6])]
        >>> row, = aggregate_by_encoder(recs)
        >>> round(row["success_mean"], 2), row["num_encoders"], row["rollouts"]
        (0.6, 3, 60)
    """
    groups: dict[tuple, list] = defaultdict(list)
    phases: dict[tuple, list] = defaultdict(list)
    for rec in records:
        n = int(rec.get("num_episodes") or 0)
        kept = [float(x) for x in rec.get("kept_successes") or []]
        if not n or not kept:
            continue
        key = (rec["magnitude"], rec["objective"], rec["mode"]) + (() if pool_demo_counts else (int(rec["num_demos"]),))
        groups[key].append((sum(kept) / len(kept), n))
        phases[key].extend(rec.get("kept_best_phases") or [])
    rows = []
    for key, units in groups.items():
        rates = [r for r, _ in units]
        mean, se = mean_se(rates)
        total = sum(n for _, n in units)
        p = sum(r * n for r, n in units) / total
        binomial = math.sqrt(max(p * (1 - p), 0.25 / total) / total)
        ph = phases[key]
        row = {"magnitude": key[0], "objective": key[1], "mode": key[2],
               "num_demos": "all" if pool_demo_counts else key[3], "success_mean": mean, "success_se": max(se, binomial),
               "se_encoders": se, "se_binomial": binomial, "num_encoders": len(units), "rollouts": total,
               "finetune_selected": (sum(x == "finetune" for x in ph) / len(ph)) if ph else None}
        rows.append(row)
    return rows


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike, columns: Sequence[str] | None = None) -> Path:
    """Write ``rows`` as CSV, atomically. Columns default to the union of the rows' keys, in first-seen order.

    Lists are written as ``;``-joined strings.
    """
    path = Path(path)
    if columns is None:
        columns = []
        for row in rows:
            columns.extend(k for k in row if k not in columns)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (";".join(str(x) for x in v) if isinstance(v, (list, tuple)) else v) for k, v in row.items()})
    _atomic_write_text(path, buf.getvalue())
    return path


_MODE_STYLE = {"frozen": ("tab:blue", "o"), "lpft": ("tab:orange", "s"), "finetune": ("tab:green", "^")}
_MODE_LABEL = {"frozen": "frozen", "lpft": "LP-FT", "finetune": "full finetune"}
_REF_STYLE = {"state": ("black", "--", "oracle state"), "random_cnn": ("gray", ":", "random CNN, frozen"),
              "scratch_cnn": ("tab:brown", "-.", "CNN from scratch (BC end to end)")}


def plot_shift_results(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    *,
    magnitudes: Sequence[str],
    title: str = "",
    xlabel: str = "shift magnitude",
) -> Path:
    """A Figure-4-style plot: success vs shift magnitude, one line per adaptation mode, one panel per objective.

    References (oracle state, random CNN) are horizontal lines with a shaded ± SE band.

    Args:
        rows: the output of :func:`aggregate_results`.
        path: the PNG to write (atomically).

    Keyword Args:
        magnitudes: the x axis, in order.
        title: the figure title.
        xlabel: the x axis label.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objectives = sorted({r["objective"] for r in rows if r["magnitude"] != REFERENCE_MAGNITUDE})
    refs = {r["objective"]: r for r in rows if r["magnitude"] == REFERENCE_MAGNITUDE}
    n = max(len(objectives), 1)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False, sharey=True)
    xs = list(range(len(magnitudes)))
    for ax, obj in zip(axes[0], objectives or [""]):
        for mode in ("frozen", "lpft", "finetune"):
            pts = {r["magnitude"]: r for r in rows if r["objective"] == obj and r["mode"] == mode}
            if not pts:
                continue
            px = [i for i, m in enumerate(magnitudes) if m in pts]
            py = [pts[magnitudes[i]]["success_mean"] for i in px]
            pe = [pts[magnitudes[i]]["success_se"] for i in px]
            color, marker = _MODE_STYLE[mode]
            ax.errorbar(px, py, yerr=pe, color=color, marker=marker, capsize=3, label=_MODE_LABEL[mode])
        for ref, (color, style, label) in _REF_STYLE.items():
            if ref in refs:
                m, s = refs[ref]["success_mean"], refs[ref]["success_se"]
                ax.axhline(m, color=color, linestyle=style, label=label)
                ax.axhspan(m - s, m + s, color=color, alpha=0.1)
        ax.set_xticks(xs)
        ax.set_xticklabels(magnitudes, rotation=20)
        ax.set_xlabel(xlabel)
        ax.set_title(obj)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
    return path


