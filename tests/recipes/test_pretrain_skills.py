import json

import torch
import pytest

from torchrl_skills.testing import write_multitask_demos as write_demos
from torchrl_skills.recipes import pretrain_skills as P
from torchrl_skills.recipes.cli import make_config
from torchrl_skills.utils.training import checkpoint_path


def _cfg(tmp_path, run="run", epochs=2):
    cfg = P.smoke()
    cfg.data.root = str(tmp_path / "demos")
    cfg.data.tasks = ["Stack", "PickPlaceCan", "PickPlaceMilk"]
    cfg.log.run_dir = str(tmp_path / run)
    cfg.optim.epochs = epochs
    cfg.acting.tasks = ["robosuite/Stack"]
    return cfg


def test_smoke_trains_checkpoints_and_segments(tmp_path):
    write_demos(tmp_path / "demos")
    out = P.main(_cfg(tmp_path))
    run = tmp_path / "run"
    assert out["epochs"] == 2 and out["resumed_from"] == 0
    assert checkpoint_path(run / "checkpoints", 1).is_file() and checkpoint_path(run / "checkpoints", 2).is_file()
    assert json.loads((run / "config.json").read_text())["model"]["num_skills"] == 3
    payload = torch.load(out["checkpoint"], weights_only=False)
    assert payload["kind"] == "skills" and payload["model_config"]["num_tasks"] == 4
    assert len(payload["history"]) == 2 and "loss_nll" in payload["history"][0]
    assert (run / "segmentation.png").stat().st_size > 0
    seg = out["segments"]
    assert sum(seg["usage"]) == pytest.approx(1.0) and seg["mean_episode_length"] == pytest.approx((9 + 13 + 11 + 7 + 9 + 13) / 6)


def test_resume_after_kill_matches_uninterrupted(tmp_path):
    write_demos(tmp_path / "demos")
    P.main(_cfg(tmp_path, "full", epochs=2))
    # a run killed during epoch 2: only checkpoint 1 exists
    P.main(_cfg(tmp_path, "killed", epochs=1))
    out = P.main(_cfg(tmp_path, "killed", epochs=2))
    assert out["resumed_from"] == 1
    a = torch.load(checkpoint_path(tmp_path / "full" / "checkpoints", 2), weights_only=False)["modules"]["model"]
    b = torch.load(checkpoint_path(tmp_path / "killed" / "checkpoints", 2), weights_only=False)["modules"]["model"]
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_config_errors(tmp_path):
    cfg = _cfg(tmp_path)
    with pytest.raises(FileNotFoundError, match="collect-demos"):
        P.main(cfg)
    write_demos(tmp_path / "demos")
    cfg.model.num_tasks = 2
    with pytest.raises(ValueError, match="num_tasks=4"):
        P.main(cfg)
    with pytest.raises(ValueError, match="z_term"):
        make_config("pretrain-skills", "smoke", ["loss.z_term=l2"])
    assert make_config("pretrain-skills", "cpu", ["model.num_skills=5"]).model.num_skills == 5
