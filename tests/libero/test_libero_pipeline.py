"""`skills-pipeline --preset libero-smoke` in the LIBERO profile: LIBERO-layout HDF5 files → import → pretraining
(demos 0-1, validation on demo 2) → finetuning on the held-out task → rollouts in the real LIBERO env with the
protocol (rollout i from init state i mod 50) → Table 1. The skill model and PRISE run (PRISE's token policy acts
in LIBERO here). Skipped where LIBERO is not importable. About 2 minutes on a 2-core CPU (env builds and resets)."""
import json
import math

import pytest
import torch

from torchrl_skills.envs.libero import libero_available

if not libero_available():
    pytest.skip("LIBERO is not importable: install the LIBERO profile (scripts/install_libero.sh) and run "
                "`scripts/with_libero.sh .venv/bin/python -m pytest tests/libero`", allow_module_level=True)

from torchrl_skills.evaluation.metrics import ResultsTable  # noqa: E402
from torchrl_skills.recipes.cli import main as cli_main  # noqa: E402
from torchrl_skills.recipes.cli import make_config  # noqa: E402
from torchrl_skills.testing import write_libero_hdf5  # noqa: E402


def test_libero_smoke_pipeline_runs_the_table1_protocol_in_the_real_env(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    cfg = make_config("skills-pipeline", "libero-smoke")
    (tmp_path / cfg.libero_dir).mkdir()
    for i, task in enumerate(cfg.collect.train_tasks + cfg.collect.heldout_tasks):
        name = task.rsplit("/", 1)[-1]
        write_libero_hdf5(tmp_path / cfg.libero_dir / f"{name}_demo.hdf5", 3, lengths=[7, 6, 5], seed=i,
                          language=name.split("_", 2)[2].replace("_", " "))
    rc = cli_main(["skills-pipeline", "--preset", "libero-smoke", "methods=[skills,prise]", "eval.num_rollouts=2",
                   "eval.max_steps=3"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    run = tmp_path / cfg.run_dir
    # the pipeline's summary is long: the terminal gets the table, summary.json the whole summary
    assert "Mean [95% CI]" in captured.out
    out = json.loads((run / "summary.json").read_text())
    table = ResultsTable.from_csv(run / "results.csv")
    held = cfg.collect.heldout_tasks[0].rsplit("/", 1)[-1]  # the task's name in the imported dataset
    assert table.methods() == ["skills", "prise"]
    for r in table.records:
        assert r.task == held and r.num_rollouts == 2 and r.epoch == 1 and r.seed == 95
    for m in ("skills", "prise"):
        s = out["summary"][m]
        assert s["rollouts"] == 2 and s["ci"]["mean_success"][0] <= s["mean_success"] <= s["ci"]["mean_success"][1]
        ckpt = sorted((run / "finetune" / m / held / "pt2" / "seed95" / "checkpoints").glob("ckpt_*.pt"))[-1]
        last = torch.load(ckpt, weights_only=False)["history"][-1]
        # the epoch's validation loss (demo 2) and the protocol's rollouts: 3 steps each, none ended early
        assert math.isfinite(last["val_loss"]) and last["num_rollouts"] == 2 and last["mean_length"] == 3.0, m
    assert "Mean [95% CI]" in (run / "results.md").read_text()
