"""Collected demos carry the expert's phase per step and record the object-state layout."""
from __future__ import annotations

import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.data import DemoDataset
from torchrl_skills.envs.collect import EXPERT_PHASE, collect_dataset
from torchrl_skills.envs.experts import PHASE_NAMES
from torchrl_skills.envs.robosuite import OBJECT_STATE_SLOTS


@pytest.fixture(scope="module")
def lift_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("lift_phase") / "ds"
    metrics = collect_dataset(root, ["robosuite/Lift"], 1, cameras=(), seed=0, progress=False)
    assert metrics["episodes"] == 1
    return root


def test_phase_per_step_in_dataset(lift_dataset):
    ds = DemoDataset.open(lift_dataset)
    assert ds.metadata["expert_phases"] == list(PHASE_NAMES)
    assert ds.metadata["object_state_layout"] == "slots"
    assert ds.metadata["object_state_slots"]["target_pos"] == [10, 13]
    ep = ds.episode(ds.episode_ids[0])
    phase = ep.get(EXPERT_PHASE)
    T = ep.batch_size[0]
    assert phase.dtype == torch.int64 and phase.shape == (T,)
    assert int(phase.min()) >= 0 and int(phase.max()) < len(ds.metadata["expert_phases"])
    names = [ds.metadata["expert_phases"][i] for i in phase.unique_consecutive().tolist()]
    assert names[0] == "reach"
    assert len(names) - 1 >= 3, names  # reach -> descend -> grasp -> lift
    assert names[:4] == ["reach", "descend", "grasp", "lift"]
    assert ep[keys.OBJECT_STATE].shape == (T, 23)


def test_phase_in_episode_loader_batches(lift_dataset):
    ds = DemoDataset.open(lift_dataset)
    batch = next(iter(ds.episode_loader(1, shuffle=False)))
    phase = batch.get(EXPERT_PHASE)
    mask = batch.get(keys.MASK)
    assert phase.dtype == torch.int64 and phase.shape == mask.shape
    torch.testing.assert_close(phase[0][mask[0]], ds.episode(ds.episode_ids[0]).get(EXPERT_PHASE))


def test_layout_errors(tmp_path):
    with pytest.raises(ValueError, match=r"object_state_layout must be one of \['slots', 'raw'\]"):
        collect_dataset(tmp_path / "a", ["robosuite/Lift"], 1, cameras=(), object_state_layout="flat")
    with pytest.raises(ValueError, match="'slots' layout has 23 dims"):
        collect_dataset(tmp_path / "b", ["robosuite/Lift"], 1, cameras=(), object_state_dim=30)
    assert set(OBJECT_STATE_SLOTS) >= {"object_pos", "target_pos", "second_pos"}


def test_raw_layout_is_padded(tmp_path):
    root = tmp_path / "raw"
    collect_dataset(root, ["robosuite/Lift", "robosuite/Stack"], 1, cameras=(), seed=0, progress=False,
                    object_state_layout="raw")
    ds = DemoDataset.open(root)
    assert ds.metadata["object_state_layout"] == "raw" and "object_state_slots" not in ds.metadata
    dim = ds.metadata["object_state_dim"]
    assert dim > 10  # Stack's raw vector is longer than Lift's: Lift's is zero-padded to it
    lift = ds.episode(ds.episode_ids[0])
    assert lift[keys.OBJECT_STATE].shape[-1] == dim
    assert bool((lift[keys.OBJECT_STATE][:, 10:] == 0).all())
    assert lift.get(EXPERT_PHASE).shape == lift.batch_size
