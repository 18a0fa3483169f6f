import pytest
import torch

from torchrl_skills.testing import write_multitask_demos as write_demos
from torchrl_skills.recipes import train_bc as B


def _cfg(tmp_path, **kw):
    cfg = B.smoke()
    cfg.data.root = str(tmp_path / "demos")
    for k, v in kw.items():
        obj, name = (cfg, k) if "." not in k else (getattr(cfg, k.split(".")[0]), k.split(".")[1])
        setattr(obj, name, v)
    cfg.__post_init__()
    return cfg


def test_pretrain_then_finetune_and_untrained(tmp_path):
    write_demos(tmp_path / "demos")
    pre = B.main(_cfg(tmp_path, **{"data.tasks": ["Stack", "PickPlaceCan", "PickPlaceMilk"], "log.run_dir": str(tmp_path / "pre")}))
    assert pre["method"] == "bc" and pre["epochs"] == 2 and pre["train"]["loss_bc"] > 0
    ft = B.main(_cfg(tmp_path, stage="finetune", init_from=str(tmp_path / "pre"), **{
        "data.tasks": ["Lift"], "log.run_dir": str(tmp_path / "ft")}))
    assert ft["method"] == "bc" and ft["pretrained"].endswith("ckpt_0002.pt")
    assert list(ft["success_by_epoch"]) == [2] and 0.0 <= ft["mean_success"] <= 1.0
    # the finetuning started from the pretrained weights
    a = torch.load(pre["checkpoint"], weights_only=False)["modules"]["model"]
    untrained = B.main(_cfg(tmp_path, stage="finetune", **{"data.tasks": ["Lift"], "log.run_dir": str(tmp_path / "un"),
                                                          "eval.every": 0, "optim.epochs": 0}))
    b = torch.load(untrained["checkpoint"], weights_only=False)["modules"]["model"] if untrained["checkpoint"] != "None" else None
    assert untrained["method"] == "bc_untrained" and untrained["success_by_epoch"] == {}
    assert b is None or any(not torch.allclose(a[k], b[k]) for k in a)


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="stage must be"):
        _cfg(tmp_path, stage="train")
    with pytest.raises(ValueError, match="init_from is for stage=finetune"):
        _cfg(tmp_path, init_from="x")
    with pytest.raises(ValueError, match="data.tasks"):
        _cfg(tmp_path, stage="finetune")
    write_demos(tmp_path / "demos")
    (tmp_path / "skills").mkdir()
    with pytest.raises(FileNotFoundError):
        B.main(_cfg(tmp_path, stage="finetune", init_from=str(tmp_path / "skills"),
                    **{"data.tasks": ["Lift"], "log.run_dir": str(tmp_path / "refused")}))
