import pytest

from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.recipes import finetune_skills as F


def test_finetune_evaluates_in_robosuite(tmp_path):
    from torchrl_skills.testing import smoke_skill_runs

    out = smoke_skill_runs(tmp_path)["finetune"]
    assert out["pretrain_epochs"] == 1 and out["pretrained"].endswith("ckpt_0001.pt")
    assert list(out["success_by_epoch"]) == [2] and 0.0 <= out["final_success"] <= 1.0
    table = ResultsTable.from_csv(out["results_csv"])
    assert [(r.method, r.task, r.seed, r.epoch, r.num_rollouts) for r in table.records] == [("skills", "Lift", 95, 2, 2)]
    # the actor's skills were recorded in the rollouts (robosuite Lift, 10 steps each)
    seg = out["rollout_segments"]
    assert seg["mean_episode_length"] == 10 and sum(seg["usage"]) == pytest.approx(1.0)
    assert (tmp_path / "ft" / "success_curve.png").is_file()


def test_finetune_errors(tmp_path):
    with pytest.raises(ValueError, match="data.tasks"):
        F.FinetuneSkillsConfig(data=F.DataConfig(tasks=[]))
    fc = F.smoke()
    fc.pretrained, fc.log.run_dir = str(tmp_path / "nothing"), str(tmp_path / "ft")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        F.main(fc)
