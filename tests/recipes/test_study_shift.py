"""study-shift: the smoke preset runs in-process, writes its tables and figure, and a killed sweep resumes."""
from __future__ import annotations

import dataclasses

import csv
import json

import pytest

from torchrl_skills.recipes import study_shift
from torchrl_skills.recipes.cli import main as cli_main
from torchrl_skills import studies as study


def _smoke(tmp_path):
    cfg = study_shift.smoke()
    cfg.run_dir = str(tmp_path / "runs")
    cfg.data.root = str(tmp_path / "data")
    return cfg


def test_smoke_runs_and_resumes_after_a_kill(tmp_path, monkeypatch):
    cfg = _smoke(tmp_path)
    expected = 3 + 2 * 2  # (state, random_cnn, scratch_cnn) + 2 magnitudes x (frozen, lpft), one demo count, one seed
    real = study.run_study_cell
    calls = []

    def killed_at_third(cell, ctx):
        calls.append(cell.cell_id)
        if len(calls) == 3:
            raise RuntimeError("killed")
        return real(cell, ctx)

    monkeypatch.setattr(study, "run_study_cell", killed_at_third)
    with pytest.raises(RuntimeError, match="killed"):
        study_shift.main(cfg)
    cells_dir = tmp_path / "runs" / "camera" / "cells"
    assert len(list(cells_dir.glob("*.json"))) == 2
    assert not list(cells_dir.glob(".*tmp"))  # nothing half-written

    monkeypatch.setattr(study, "run_study_cell", real)
    out = study_shift.main(cfg)
    assert out["cells_skipped"] == 2 and out["cells_run"] == expected - 2

    with open(out["results_csv"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == expected
    assert {r["objective"] for r in rows} == {"state", "random_cnn", "scratch_cnn", "vae"}
    assert {r["encoder_seed"] for r in rows if r["objective"] != "state"} == {"0"}
    assert {(r["magnitude"], r["mode"]) for r in rows if r["objective"] == "vae"} == {
        ("in-dist", "frozen"), ("in-dist", "lpft"), ("shift-1", "frozen"), ("shift-1", "lpft")}
    for r in rows:
        assert 0.0 <= float(r["success_mean"]) <= 1.0
        assert len(r["kept_seeds"].split(";")) == cfg.bc.keep_seeds
        assert len(r["val_mse"].split(";")) == cfg.bc.num_seeds
    assert (tmp_path / "runs" / "camera" / "figure.png").stat().st_size > 1000
    assert {r["mode"] for r in out["summary"]} == {"scratch", "frozen", "lpft", "finetune"}
    assert {r["num_encoders"] for r in out["summary"]} == {1}
    # T1-T3 of the camera shift, each with its verdict (one encoder: every SE is the binomial one)
    assert [v["test"] for v in out["verdicts"]] == ["T1", "T2", "T3"]
    assert all(v["verdict"] in ("supported", "contradicted", "within noise", "not testable") for v in out["verdicts"])
    assert (tmp_path / "runs" / "camera" / "verdicts.csv").is_file()
    # the kept seeds are the lowest held-out MSEs
    rec = json.loads(next(cells_dir.glob("in-dist__vae__lpft__n2__e0.json")).read_text())
    assert rec["kept_val_mse"] == sorted(rec["val_mse"])[: cfg.bc.keep_seeds]
    assert set(rec["best_phases"]) <= {"head", "finetune"} and len(rec["val_curves"]) == cfg.bc.num_seeds
    # the encoders' table: probe-selected snapshot and the random CNN's probe beside it
    with open(out["encoders_csv"]) as f:
        enc_rows = list(csv.DictReader(f))
    assert {r["magnitude"] for r in enc_rows} == {"reference", "in-dist", "shift-1"}
    for r in enc_rows:
        assert float(r["probe_mse"]) > 0 and int(r["active_dims"]) >= 0 and float(r["kl_nats_per_frame"]) >= 0
        if r["magnitude"] != "reference":
            assert int(r["selected_step"]) in (1, 2) and float(r["random_cnn_probe_mean"]) > 0
            assert r["informative"] == str(float(r["probe_mse"]) < float(r["random_cnn_probe_mean"]))
    assert (tmp_path / "runs" / "camera" / "encoders" / "in-dist__vae__s0_curve.png").is_file()

    # a finished sweep does nothing again; encoders and datasets are reused
    out = study_shift.main(cfg)
    assert out["cells_run"] == 0 and out["cells_skipped"] == expected
    assert all(info["loaded"] for info in out["pretrain"].values())


def test_changed_config_refuses_the_old_run_dir(tmp_path):
    cfg = _smoke(tmp_path)
    run = tmp_path / "runs" / "camera"
    run.mkdir(parents=True)
    (run / "fingerprint.txt").write_text("0123456789ab")
    with pytest.raises(ValueError, match="different configuration"):
        study_shift.main(cfg)


def test_config_validation():
    with pytest.raises(ValueError, match="shift must be one of"):
        study_shift.StudyShiftConfig(shift="lighting")
    with pytest.raises(ValueError, match="keep_seeds"):
        study_shift.BCConfig(num_seeds=2, keep_seeds=3)
    with pytest.raises(ValueError, match="objectives"):
        study_shift.PretrainConfig(objectives=["simclr"])
    with pytest.raises(ValueError, match="modes"):
        study_shift.BCConfig(modes=["adapter"])
    with pytest.raises(ValueError, match="at least the probe's step budget"):
        study_shift.BCConfig(steps=1500, finetune_steps=150)
    assert study_shift.BCConfig(modes=["frozen"], steps=1500, finetune_steps=150).finetune_steps == 150
    with pytest.raises(ValueError, match="probe_demos"):
        study_shift.PretrainConfig(probe_demos=0)


FINGERPRINT = "0fb0e34ad331"


def test_probe_demos_none_keeps_the_fingerprint_of_earlier_runs():
    """probe_demos=None is what every run made before the option did: their run directories must still resume."""
    # eval.seeding=chained is how those runs seeded their rollouts (before the sharded evaluation)
    cfg = study_shift.cpu()
    cfg.eval.seeding = "chained"
    cfg.pretrain.probe_demos = None
    # the fingerprint of this configuration (the cpu preset of issue 25 with the older seeding and probe); a
    # deliberate change of the cpu preset changes it too: then update this value
    assert study_shift._fingerprint(cfg) == FINGERPRINT
    fixed = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, probe_demos=10))
    assert study_shift._fingerprint(fixed) != study_shift._fingerprint(cfg)
    more_seeds = dataclasses.replace(cfg, pretrain=dataclasses.replace(cfg.pretrain, seeds=[0, 1, 2, 3]))
    assert study_shift._fingerprint(more_seeds) == study_shift._fingerprint(cfg)  # more encoders extend the study
    # the new default seeding is another configuration; where the rollouts run is not
    assert study_shift._fingerprint(study_shift.cpu()) != study_shift._fingerprint(cfg)
    base = study_shift.cpu()
    spread = dataclasses.replace(base, eval=dataclasses.replace(base.eval, workers=2, backend="ray"))
    assert study_shift._fingerprint(spread) == study_shift._fingerprint(base)
    with pytest.raises(ValueError, match="seeding=chained runs in one process"):
        dataclasses.replace(cfg.eval, workers=2)
    for name, preset in study_shift.PRESETS.items():
        assert isinstance(preset(), study_shift.StudyShiftConfig), name


def test_cli_show(capsys):
    assert cli_main(["study-shift", "shift=noise", "--preset", "smoke", "--show"]) == 0
    out = capsys.readouterr()
    shown = json.loads(out.out)
    assert shown["shift"] == "noise" and shown["bc"]["keep_seeds"] == 1
    # the values the run fills in for the None fields: noise runs on robosuite Lift, 80 steps
    resolved = json.loads(out.err.split("resolved at run time: ", 1)[1])
    assert resolved["target"]["suite"] == "robosuite" and resolved["target"]["tasks"] == ["Lift"]
    assert resolved["target"]["horizon"] == 12 and resolved["magnitudes"] == ["0.05", "0.8"]


@pytest.mark.parametrize("shift", ["task", "color", "noise", "morphology"])
def test_smoke_preset_runs_for_every_shift(shift, tmp_path):
    """The smoke preset's magnitudes were camera's ('in-dist', 'shift-1'): the other shifts failed with "no magnitude
    'in-dist'". num_magnitudes=2 takes each shift's own first two (morphology's second mixes robots)."""
    cfg = _smoke(tmp_path)
    cfg.shift = shift
    from torchrl_skills.envs.shift_datasets import make_shift_spec

    out = study_shift.main(cfg)
    assert out["magnitudes"] == list(make_shift_spec(shift).magnitudes[:2])
    assert out["cells_run"] == 3 + 2 * 2 and all(r["rollouts"] >= 1 for r in out["summary"])
