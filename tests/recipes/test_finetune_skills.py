import pytest

from torchrl_skills.testing import write_multitask_demos as write_demos
from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.recipes import finetune_skills as F
from torchrl_skills.recipes import pretrain_skills as P


def test_finetune_evaluates_in_robosuite(tmp_path):
    write_demos(tmp_path / "demos")
    pc = P.smoke()
    pc.data.root, pc.data.tasks, pc.log.run_dir = str(tmp_path / "demos"), ["Stack", "PickPlaceCan"], str(tmp_path / "pre")
    pc.optim.epochs, pc.segmentation_demos = 1, 0
    P.main(pc)
    fc = F.smoke()
    fc.pretrained, fc.log.run_dir = str(tmp_path / "pre"), str(tmp_path / "ft")
    fc.data.root, fc.data.tasks, fc.eval.dataset_task = str(tmp_path / "demos"), ["Lift"], "Lift"
    out = F.main(fc)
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
    fc.pretrained = str(tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        F.main(fc)
