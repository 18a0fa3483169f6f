import math

import pytest

from torchrl_skills.testing import write_multitask_demos as write_demos
from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.recipes import skills_pipeline as S
from torchrl_skills.recipes.cli import make_config


def _check_outputs(out, run, methods, seeds):
    table = ResultsTable.from_csv(run / "results.csv")
    assert table.methods() == methods
    assert sorted({r.seed for r in table.records}) == seeds
    for m in methods:
        s = out["summary"][m]
        assert 0.0 <= s["mean_success"] <= 1.0 and s["num_tasks"] == 1
        assert math.isnan(s["t_cv"])  # a single held-out task: no T-CV
    for name in ("results.csv", "results.md", "success_curve.png", "segmentation.png"):
        assert (run / name).stat().st_size > 0
    assert "| skills |" in (run / "results.md").read_text()


def test_pipeline_on_existing_demos(tmp_path):
    """An existing dataset (demos=...) replaces the collection; everything else runs for real."""
    cfg = S.smoke()
    cfg.run_dir = str(tmp_path / "pipe")
    cfg.demos = str(tmp_path / "demos")
    cfg.seeds = [95, 96]
    cfg.methods = ["skills"]
    write_demos(tmp_path / "demos", per_task=1, tasks=("robosuite/Stack", "robosuite/Lift"))
    out = S.main(cfg)
    assert out["demos"]["collected"] is False
    _check_outputs(out, tmp_path / "pipe", ["skills"], [95, 96])
    assert not math.isnan(out["summary"]["skills"]["s_cv"]) or out["summary"]["skills"]["mean_success"] == 0.0
    assert sum(out["pretrain_segments"]["usage"]) == pytest.approx(1.0)
    # only one pretraining run per method (pretrain_per_seed=False)
    assert [p.name for p in (tmp_path / "pipe" / "pretrain-skills").iterdir()] == ["seed95"]


def test_config_validation():
    with pytest.raises(ValueError, match="also a pretraining task"):
        S.CollectConfig(train_tasks=["Lift"], heldout_task="Lift")
    with pytest.raises(ValueError, match="unknown methods"):
        S.SkillsPipelineConfig(methods=["prise"])
    cfg = make_config("skills-pipeline", "cpu", ["seeds=[1,2]", "collect.demos_per_task=3"])
    assert cfg.seeds == [1, 2] and cfg.collect.demos_per_task == 3
    assert cfg.skill_model.object_state_dim == cfg.collect.object_state_dim == cfg.eval.object_state_dim


@pytest.mark.slow
def test_pipeline_smoke_collects_real_demos(tmp_path):
    cfg = S.smoke()
    cfg.run_dir = str(tmp_path / "pipe")
    out = S.main(cfg)
    assert out["demos"]["collected"] is True
    from torchrl_skills.data import DemoDataset

    ds = DemoDataset.open(tmp_path / "pipe" / "demos")
    assert sorted(t["name"] for t in ds.metadata["tasks"]) == ["robosuite/Lift", "robosuite/Stack"]
    assert ds.num_episodes == 2
    _check_outputs(out, tmp_path / "pipe", ["skills", "bc", "bc_untrained"], [95])
