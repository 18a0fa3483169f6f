"""collect-demos: the smoke preset in-process, the dataset it writes, interrupt + resume, config validation."""
from __future__ import annotations

import json

import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.data import DemoDataset
from torchrl_skills.envs import collect
from torchrl_skills.recipes import collect_demos
from torchrl_skills.utils import apply_overrides


def _smoke(out_dir, **kw):
    cfg = collect_demos.smoke()
    cfg.out_dir = str(out_dir)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect") / "demos"
    metrics = collect_demos.main(_smoke(root))
    return root, metrics


def test_smoke_dataset(smoke_run):
    root, metrics = smoke_run
    assert metrics["episodes"] == 2 and metrics["dataset_bytes"] > 0
    assert metrics["expert_success"]["robosuite/Lift"]["successes"] == 2
    ds = DemoDataset.open(root)
    assert ds.num_episodes == 2
    td = ds.td
    assert td[keys.IMAGE].dtype == torch.uint8 and td[keys.IMAGE].shape[1:] == (3, 32, 32)
    assert td[keys.STATE].shape[-1] == 9 and td[keys.ACTION].shape[-1] == 7
    assert keys.OBJECT_STATE in td.keys(True)
    assert (keys.NEXT, keys.SUCCESS) in td.keys(True)
    # each episode ends at its success, marked done
    assert int(td[keys.NEXT, keys.DONE].sum()) == 2 and bool(td[keys.IS_INIT][0])
    meta = ds.metadata
    assert meta["env"]["cameras"] == ["agentview"] and meta["collection"]["noise"] == 0.0
    assert meta["expert_success"]["robosuite/Lift"]["success_rate"] == 1.0
    assert meta["package_versions"]["robosuite"] and meta["config"]["episodes_per_task"] == 2
    assert [e["style"] for e in meta["episode_info"]] == ["default", "default"]
    # rerunning a finished collection is a no-op
    again = collect_demos.main(_smoke(root))
    assert again["resumed"] and DemoDataset.open(root).num_episodes == 2


def test_interrupted_collection_resumes(smoke_run, tmp_path, monkeypatch):
    ref_root, _ = smoke_run
    root = tmp_path / "demos"
    calls = {"n": 0}
    real = collect.rollout_episode

    def dies_on_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(collect, "rollout_episode", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        collect_demos.main(_smoke(root))
    monkeypatch.setattr(collect, "rollout_episode", real)
    # the dataset is clearly marked incomplete, with the one finished episode readable
    with pytest.raises(ValueError, match="incomplete"):
        DemoDataset.open(root)
    assert DemoDataset.open(root, allow_incomplete=True).num_episodes == 1
    assert json.loads((root / collect.STATE_FILE).read_text())["tasks"]["robosuite/Lift"]["attempts"] == 1
    # other settings refuse to resume
    with pytest.raises(ValueError, match="other settings"):
        collect_demos.main(_smoke(root, noise=0.1))
    metrics = collect_demos.main(_smoke(root))
    assert metrics["resumed"] and metrics["episodes"] == 2
    # the resumed dataset holds exactly the episodes of an uninterrupted run (seeded per episode)
    torch.testing.assert_close(DemoDataset.open(root).td[keys.ACTION], DemoDataset.open(ref_root).td[keys.ACTION])


def test_config_validation(tmp_path):
    cfg = collect_demos.smoke()
    with pytest.raises(ValueError, match="variation must be one of"):
        apply_overrides(cfg, ["variation=wild"])
    with pytest.raises(ValueError, match="noise must be a finite std >= 0"):
        apply_overrides(collect_demos.smoke(), ["noise=-1"])
    cfg = apply_overrides(collect_demos.smoke(), ["tasks=[robosuite/Lift,robosuite/Stack]", "variation=diverse"])
    assert cfg.tasks == ["robosuite/Lift", "robosuite/Stack"]
    assert set(collect_demos.PRESETS) == {"smoke", "cpu", "paper"}
    with pytest.raises(ValueError, match="mix suites"):
        collect.collect_dataset(tmp_path / "x", ["robosuite/Lift", "metaworld/reach-v3"], 1)
