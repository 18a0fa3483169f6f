"""recipes._jobs.run_jobs: jobs side by side in spawned worker processes (the pipeline's pretraining runs and cells)."""
import pytest
import torch

from torchrl_skills.recipes import train_bc as B
from torchrl_skills.recipes._jobs import run_jobs
from torchrl_skills.testing import write_multitask_demos as write_demos


def _cfg(tmp_path, name, root="demos"):
    cfg = B.smoke()
    cfg.data.root = str(tmp_path / root)
    cfg.data.tasks = ["Stack", "PickPlaceCan"]
    cfg.log.run_dir = str(tmp_path / name)
    cfg.log.backend = "none"
    cfg.optim.epochs, cfg.optim.checkpoint_every = 1, 1
    cfg.__post_init__()
    return cfg


def test_two_workers_give_what_one_gives_and_a_failure_names_its_job(tmp_path):
    write_demos(tmp_path / "demos", per_task=2)
    jobs = [("train-bc", _cfg(tmp_path, "a")), ("train-bc", _cfg(tmp_path, "b"))]
    out = {i: res for i, res, seconds in run_jobs(jobs, workers=2)}
    assert sorted(out) == [0, 1]
    # each job wrote only its own run directory, its log included, and the same config gives the same weights
    ckpts = [torch.load(out[i]["checkpoint"], weights_only=False)["modules"]["model"] for i in (0, 1)]
    assert str(tmp_path / "a") in out[0]["checkpoint"] and str(tmp_path / "b") in out[1]["checkpoint"]
    assert (tmp_path / "a" / "torchrl-skills.log").is_file()
    assert all(torch.equal(ckpts[0][k], ckpts[1][k]) for k in ckpts[0])
    serial = next(iter(run_jobs([("train-bc", _cfg(tmp_path, "c"))], workers=1)))[1]
    c = torch.load(serial["checkpoint"], weights_only=False)["modules"]["model"]
    assert all(torch.equal(ckpts[0][k], c[k]) for k in c)
    bad = [("train-bc", _cfg(tmp_path, "d", root="no-such-demos")), ("train-bc", _cfg(tmp_path, "e"))]
    with pytest.raises(RuntimeError, match=r"cell d failed in its worker process: .*no-such-demos"):
        list(run_jobs(bad, workers=2, names=["cell d", "cell e"]))
