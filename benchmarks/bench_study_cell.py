"""Wall time per cell of ``torchrl-skills study-shift`` with the cpu preset (prints figures; not a test).

A cell is one training setting: ``num_seeds`` BC policies trained, the ``keep_seeds`` best by held-out MSE
evaluated for ``eval.episodes`` rollouts each. By default this runs the cpu preset on one magnitude (in-dist)
with the frozen and LP-FT modes and the state reference (3 cells; datasets are cached under the cpu preset's
data root, so a second run only times pretraining and cells), then prints the time of each phase and cell and
projects the whole study of the shift. ``--results DIR`` reads a finished study's ``results.csv`` instead.

Usage:
    python benchmarks/bench_study_cell.py [--shift camera] [--run-dir runs/bench-study-cell] [key=value ...]
    python benchmarks/bench_study_cell.py --results runs/study-shift-cpu/camera
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import sys
from pathlib import Path


def _print_cells(rows: list[dict]) -> None:
    print(f"{'cell':44s} {'wall s':>8s} {'train s':>8s} {'eval s':>8s} {'success':>8s}")
    for r in rows:
        cid = f"{r['magnitude']}/{r['objective']}/{r['mode']}/n{r['num_demos']}"
        print(f"{cid:44s} {float(r['wall_s']):8.1f} {float(r['train_s']):8.1f} {float(r['eval_s']):8.1f} "
              f"{float(r['success_mean']):8.2f}")
    by_mode: dict = {}
    for r in rows:
        by_mode.setdefault(r["mode"], []).append(float(r["wall_s"]))
    for mode, walls in sorted(by_mode.items()):
        print(f"mean wall per {mode:9s} cell: {statistics.mean(walls):7.1f} s over {len(walls)} cells")
    walls = [float(r["wall_s"]) for r in rows]
    print(f"mean wall per cell: {statistics.mean(walls):.1f} s; all cells: {sum(walls):.1f} s ({len(walls)} cells)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shift", default="camera")
    parser.add_argument("--run-dir", default="runs/bench-study-cell")
    parser.add_argument("--results", default=None, help="a finished study directory (holding results.csv) to summarise")
    parser.add_argument("overrides", nargs="*", help="extra key=value overrides of the cpu preset")
    args = parser.parse_args(argv)

    if args.results:
        path = Path(args.results) / "results.csv"
        with open(path) as f:
            rows = list(csv.DictReader(f))
        print(f"study {path.parent} ({len(rows)} cells)")
        _print_cells(rows)
        return 0

    os.environ.setdefault("MUJOCO_GL", "egl")
    from torchrl_skills.recipes.cli import make_config
    from torchrl_skills.recipes.study_shift import main as study_main

    cfg = make_config("study-shift", "cpu", [f"shift={args.shift}", *args.overrides])
    full_cells = len(cfg.bc.references) * len(cfg.bc.demo_counts)
    from torchrl_skills.envs.shift_datasets import make_shift_spec

    n_mags = len(cfg.magnitudes or make_shift_spec(args.shift, suite=cfg.data.suite).magnitudes)
    full_cells += n_mags * len(cfg.pretrain.objectives) * len(cfg.bc.modes) * len(cfg.bc.demo_counts)
    spec_mag = make_shift_spec(args.shift, suite=cfg.data.suite).magnitudes[0]
    cfg.magnitudes = [spec_mag]
    cfg.bc.references = ["state"]
    cfg.run_dir = args.run_dir
    cfg.logger = "none"
    shutil.rmtree(Path(args.run_dir) / args.shift, ignore_errors=True)
    out = study_main(cfg)
    t = out["timings"]
    print(f"shift {args.shift}, cpu preset, magnitude {spec_mag!r}: torch threads {cfg.threads}")
    print(f"data (collect or load cached): {t['data_s']:.1f} s; pretraining 1 encoder: {t['pretrain_s']:.1f} s; "
          f"cells: {t['cells_s']:.1f} s; total: {t['total_s']:.1f} s")
    with open(out["results_csv"]) as f:
        rows = list(csv.DictReader(f))
    _print_cells(rows)
    mean_cell = statistics.mean(float(r["wall_s"]) for r in rows)
    projected = t["pretrain_s"] * n_mags * len(cfg.pretrain.objectives) + mean_cell * full_cells
    print(f"projected full {args.shift} study without data collection: {projected / 60:.1f} min "
          f"({full_cells} cells, {n_mags} magnitudes)")
    print(json.dumps({"timings": t, "mean_cell_wall_s": mean_cell, "projected_s": projected}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
