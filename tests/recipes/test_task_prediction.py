import json

import pytest

from torchrl_skills.recipes import task_prediction as TP
from torchrl_skills.recipes.cli import make_config
from torchrl_skills.testing import write_multitask_demos
from torchrl_skills.testing.data import write_task_demos


def _demos(root, num_tasks=3, per_task=6, *, separable=True, T=20):
    write_task_demos(root, num_tasks, per_task, separable=separable, T=T, task_prefix="suite/")
    return root


def _cfg(tmp_path, **kw):
    cfg = TP.smoke()
    cfg.data.root = str(tmp_path / "demos")
    cfg.log.run_dir = str(tmp_path / "run")
    cfg.train.epochs = 10
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def test_separable_tasks_reach_full_accuracy_and_write_results(tmp_path):
    _demos(tmp_path / "demos", separable=True)
    cfg = _cfg(tmp_path)
    cfg.split.num_folds, cfg.split.run_folds = 3, 3
    out = TP.main(cfg)
    assert set(out["accuracy"]) == {"full", "proprio", "proprio_history"}
    assert all(a > 0.95 for a in out["accuracy"].values()), out["accuracy"]
    assert out["tasks"] == ["task_0", "task_1", "task_2"] and out["uniform_chance"] == pytest.approx(1 / 3)
    assert out["num_test_episodes"] == 18 and out["num_test_steps"] == 18 * 20  # every demo tested once
    run = tmp_path / "run"
    saved = json.loads((run / "results.json").read_text())
    assert len(saved["inputs"]["proprio"]["confusion"]) == 3 and len(saved["inputs"]["proprio"]["fold_accuracy"]) == 3
    assert saved["inputs"]["full"]["input_dim"] == 9 + 23 and saved["inputs"]["proprio_history"]["input_dim"] == 27
    assert (run / "confusion.png").stat().st_size > 0
    assert json.loads((run / "config.json").read_text())["inputs"] == ["full", "proprio", "proprio_history"]


def test_identical_tasks_stay_near_chance(tmp_path):
    _demos(tmp_path / "demos", separable=False)
    cfg = _cfg(tmp_path, inputs=["full", "proprio"])
    cfg.split.num_folds, cfg.split.run_folds = 3, 3
    out = TP.main(cfg)
    assert out["chance"] == pytest.approx(1 / 3)
    for name, m in out["inputs"].items():
        assert abs(m["balanced_accuracy"] - 1 / 3) < 0.12, (name, m["balanced_accuracy"])
        assert m["train_accuracy"] > m["accuracy"]  # it fits its training demos, and that does not transfer


def test_compressed_input_from_a_pretrained_skill_model(tmp_path):
    from torchrl_skills.recipes import pretrain_skills as P

    write_multitask_demos(tmp_path / "demos", per_task=2)
    pre = P.smoke()
    pre.data.root = str(tmp_path / "demos")
    pre.log.run_dir = str(tmp_path / "skills")
    pre.optim.epochs, pre.segmentation_demos = 1, 0
    pre.model.subpolicy, pre.model.param_dim = "markov", 2  # 'compressed' is the Markov subpolicy's c
    pre.model.__post_init__()
    P.main(pre)
    cfg = _cfg(tmp_path, inputs=["compressed", "compressed_z"], skill_model=str(tmp_path / "skills"))
    out = TP.main(cfg)
    assert out["inputs"]["compressed"]["input_dim"] == 1 and out["inputs"]["compressed_z"]["input_dim"] == 1 + 2
    assert out["num_test_episodes"] == 4 and len(out["tasks"]) == 4  # one of the 2 demos of each task held out


def test_bad_configs_raise(tmp_path):
    with pytest.raises(ValueError, match=r"unknown inputs \['pixels'\]; valid inputs"):
        make_config("task-prediction", "smoke", ["inputs=[proprio,pixels]"])
    with pytest.raises(ValueError, match="need a pretrained skill model.*skill_model="):
        make_config("task-prediction", "smoke", ["inputs=[compressed]"])
    with pytest.raises(ValueError, match="run_folds"):
        make_config("task-prediction", "smoke", ["split.run_folds=3"])
    assert make_config("task-prediction", "cpu", ["history=4"]).history == 4
    # a skill model path with no checkpoint
    _demos(tmp_path / "demos")
    cfg = _cfg(tmp_path, inputs=["compressed"], skill_model=str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        TP.main(cfg)
    # a dataset with a single task
    _demos(tmp_path / "one", num_tasks=1, per_task=4)
    cfg = _cfg(tmp_path)
    cfg.data.root = str(tmp_path / "one")
    with pytest.raises(ValueError, match="at least two tasks"):
        TP.main(cfg)
