"""DemoWriter: layout on disk, metadata, crash safety (incomplete detection, resume), input checks."""
import json
import os
import subprocess
import sys

import pytest
import torch
from tensordict import MemoryMappedTensor

from torchrl_skills import keys
from torchrl_skills.data import DemoDataset, DemoWriter, read_metadata
from torchrl_skills.testing import make_episode


def test_written_layout_and_added_keys(tmp_path):
    root = tmp_path / "ds"
    lengths = [4, 6, 3]
    eps = [make_episode(T, seed=i, image_keys=(keys.IMAGE, keys.WRIST_IMAGE), next_pixels=True) for i, T in enumerate(lengths)]
    with DemoWriter(root, metadata={"env": "Lift", "cameras": ["agentview"]}) as w:
        ids = [w.add_episode(td, task="lift") for td in eps]
    assert ids == [0, 1, 2]
    assert sorted(os.listdir(root)) == ["metadata.json", "storage"]  # chunks removed at close
    ds = DemoDataset.open(root)
    td = ds.td
    assert td.batch_size == (13,)
    assert td[keys.EPISODE].tolist() == [0] * 4 + [1] * 6 + [2] * 3
    assert td[keys.STEP].squeeze(-1).tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 4, 5, 0, 1, 2]
    assert td[keys.IS_INIT].squeeze(-1).nonzero().squeeze(-1).tolist() == [0, 4, 10]
    assert td[keys.TASK_ID].shape == (13, 1) and (td[keys.TASK_ID] == 0).all()
    # pixels stored once: no ("next", pixels), next non-pixel obs kept
    assert (keys.NEXT,) + keys.IMAGE not in td.keys(True)
    assert (keys.NEXT,) + keys.STATE in td.keys(True)
    for i, ep in enumerate(eps):
        got = ds.episode(i)
        torch.testing.assert_close(got[keys.IMAGE], ep[keys.IMAGE])
        torch.testing.assert_close(got[keys.WRIST_IMAGE], ep[keys.WRIST_IMAGE])
        torch.testing.assert_close(got[keys.ACTION], ep[keys.ACTION])
        torch.testing.assert_close(got["next", "reward"], ep["next", "reward"])
        torch.testing.assert_close(got[(keys.NEXT,) + keys.STATE], ep[(keys.NEXT,) + keys.STATE])
    assert isinstance(td[keys.IMAGE], MemoryMappedTensor)
    meta = ds.metadata
    assert meta["complete"] and meta["env"] == "Lift" and meta["num_steps"] == 13
    assert {"torch", "torchrl", "tensordict"} <= set(meta["versions"])
    assert [e["length"] for e in meta["episodes"]] == lengths
    assert [e["success"] for e in meta["episodes"]] == [True, True, True]


def test_task_table_and_language(tmp_path):
    root = tmp_path / "ds"
    with DemoWriter(root) as w:
        w.add_episode(make_episode(3, seed=0, language="open the drawer"))  # task defaults to the language
        w.add_episode(make_episode(3, seed=1), task="close", language="close the drawer")
        w.add_episode(make_episode(3, seed=2), task="close")
        with pytest.raises(ValueError, match="already has language 'close the drawer'"):
            w.add_episode(make_episode(3, seed=3), task="close", language="something else")
    ds = DemoDataset.open(root)
    assert ds.tasks == {0: {"name": "open the drawer", "language": "open the drawer"},
                        1: {"name": "close", "language": "close the drawer"}}
    assert ds.episode_task_ids == [0, 1, 1]
    assert keys.LANGUAGE not in ds.td.keys()


def test_collector_style_episode_language_nested(tmp_path):
    """Non-tensor language at the root and under "next" (as env rollouts carry it) goes to the task table."""
    td = make_episode(4, seed=0, language="pick up the can", next_pixels=True)
    td.set_non_tensor(("next", keys.LANGUAGE), "pick up the can")
    with DemoWriter(tmp_path / "ds") as w:
        w.add_episode(td)
        w.add_episode(make_episode(2, seed=1))
    ds = DemoDataset.open(tmp_path / "ds")
    assert ds.tasks[0] == {"name": "pick up the can", "language": "pick up the can"}
    assert ds.tasks[1]["name"] == "default" and ds.episode_task_ids == [0, 1]
    assert ("next", keys.LANGUAGE) not in ds.td.keys(True) and keys.LANGUAGE not in ds.td.keys()


def test_close_extra_metadata_and_failure_success(tmp_path):
    root = tmp_path / "ds"
    w = DemoWriter(root, metadata={"noise": 0.2})
    w.add_episode(make_episode(3, success=False))
    w.close(extra_metadata={"expert_success": 0.0})
    meta = read_metadata(root)
    assert meta["expert_success"] == 0.0 and meta["noise"] == 0.2
    assert meta["episodes"][0]["success"] is False
    with pytest.raises(ValueError, match="reserved"):
        DemoWriter(tmp_path / "other", metadata={"tasks": []})


def test_incomplete_dataset_is_detected_and_resumable(tmp_path):
    root = tmp_path / "ds"
    w = DemoWriter(root)
    w.add_episode(make_episode(4, seed=0), task="a")
    w.add_episode(make_episode(5, seed=1), task="a")
    # simulate a kill mid-episode: a partially written chunk that metadata does not list
    (root / "chunks" / ".tmp-00000002").mkdir()
    del w  # never closed
    with pytest.raises(ValueError, match=r"incomplete.*2 complete episodes.*resume=True.*allow_incomplete=True"):
        DemoDataset.open(root)
    partial = DemoDataset.open(root, allow_incomplete=True)
    assert partial.num_episodes == 2 and partial.td.batch_size == (9,)
    with pytest.raises(ValueError, match="already exists.*resume=True"):
        DemoWriter(root)
    with DemoWriter(root, resume=True) as w:
        assert w.num_episodes == 2
        assert w.add_episode(make_episode(3, seed=2), task="a") == 2
    ds = DemoDataset.open(root)
    assert ds.episode_ids == [0, 1, 2] and ds.num_steps == 12
    torch.testing.assert_close(ds.episode(2)[keys.ACTION], make_episode(3, seed=2)[keys.ACTION])
    assert not (root / "chunks").exists()


def test_resume_after_kill_during_consolidation(tmp_path):
    root = tmp_path / "ds"
    w = DemoWriter(root)
    for i in range(3):
        w.add_episode(make_episode(3 + i, seed=i))
    (root / ".storage.tmp-999").mkdir()  # a consolidation that was killed half-way
    (root / ".storage.tmp-999" / "junk.memmap").write_bytes(b"x" * 10)
    del w
    with pytest.raises(ValueError, match="incomplete"):
        DemoDataset.open(root)
    with DemoWriter(root, resume=True) as w:
        pass
    ds = DemoDataset.open(root)
    assert ds.episode_lengths == [3, 4, 5] and sorted(os.listdir(root)) == ["metadata.json", "storage"]


def test_resume_complete_dataset_appends(tmp_path):
    root = tmp_path / "ds"
    with DemoWriter(root) as w:
        w.add_episode(make_episode(4, seed=0), task="a")
    with DemoWriter(root, resume=True) as w:
        w.add_episode(make_episode(2, seed=1), task="b")
    ds = DemoDataset.open(root)
    assert ds.episode_ids == [0, 1] and ds.episode_task_ids == [0, 1]
    torch.testing.assert_close(ds.episode(0)[keys.IMAGE], make_episode(4, seed=0)[keys.IMAGE])
    torch.testing.assert_close(ds.episode(1)[keys.IMAGE], make_episode(2, seed=1)[keys.IMAGE])


@pytest.mark.slow
def test_killed_process_leaves_resumable_dataset(tmp_path):
    """A real SIGKILL after two episodes: the dataset is marked incomplete, never silently truncated.

    Slow because a fresh interpreter imports torchrl; the in-process variant above runs by default.
    """
    root = tmp_path / "ds"
    code = (
        "import os, signal\n"
        "from torchrl_skills.data import DemoWriter\n"
        "from torchrl_skills.testing import make_episode\n"
        f"w = DemoWriter({str(root)!r})\n"
        "w.add_episode(make_episode(4, seed=0)); w.add_episode(make_episode(4, seed=1))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert proc.returncode != 0
    meta = json.loads((root / "metadata.json").read_text())
    assert meta["complete"] is False and meta["num_episodes"] == 2
    with pytest.raises(ValueError, match="incomplete"):
        DemoDataset.open(root)
    with DemoWriter(root, resume=True) as w:
        w.add_episode(make_episode(4, seed=2))
    assert DemoDataset.open(root).num_episodes == 3


def test_exception_in_context_leaves_incomplete(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        with DemoWriter(root) as w:
            w.add_episode(make_episode(3))
            raise RuntimeError("collector crashed")
    assert read_metadata(root)["complete"] is False


def test_bad_episodes_are_rejected(tmp_path):
    w = DemoWriter(tmp_path / "ds", max_steps=10)
    w.add_episode(make_episode(4, seed=0))
    bad = make_episode(3, seed=1)
    bad[keys.ACTION][1, 2] = float("nan")
    with pytest.raises(ValueError, match="'action' has NaN or inf values at steps \\[1\\]"):
        w.add_episode(bad)
    with pytest.raises(KeyError, match="no 'action' entry"):
        w.add_episode(make_episode(3).exclude(keys.ACTION))
    with pytest.raises(ValueError, match="empty"):
        w.add_episode(make_episode(3)[:0])
    with pytest.raises(TypeError, match="TensorDict"):
        w.add_episode({"action": torch.zeros(3, 7)})
    with pytest.raises(ValueError, match=r"observation.state' has shape \[4\].*stores shape \[9\]"):
        w.add_episode(make_episode(3, state_dim=4))
    with pytest.raises(ValueError, match="missing \\['observation.image'\\]"):
        w.add_episode(make_episode(3, image_keys=()))
    with pytest.raises(ValueError, match="exceed max_steps=10"):
        w.add_episode(make_episode(7))
    assert w.add_episode(make_episode(6, seed=5), task="new") == 1  # rejected episodes consumed no id
    w.close()
    ds = DemoDataset.open(tmp_path / "ds")
    assert ds.num_episodes == 2 and [t["name"] for t in ds.tasks.values()] == ["default", "new"]
    with pytest.raises(FileNotFoundError, match="no demo dataset"):
        DemoDataset.open(tmp_path / "nothing")


def test_an_episode_of_one_dataset_can_be_written_to_another(tmp_path):
    """issue 15: ``DemoWriter.add_episode(ds.episode(0))`` failed with "tensor already has a file associated"."""
    from torchrl_skills.data import DemoDataset, DemoWriter
    from torchrl_skills.testing import make_dataset

    src = make_dataset(tmp_path / "a", 2, lengths=[5, 6], image_size=8, state_dim=3, object_dim=2, action_dim=2)
    w = DemoWriter(tmp_path / "b")
    w.add_episode(src.episode(src.episode_ids[1]), task="copied")
    w.close()
    out = DemoDataset.open(tmp_path / "b")
    assert out.episode_lengths == [6]
    copied, orig = out.episode(out.episode_ids[0]), src.episode(src.episode_ids[1])
    assert torch.equal(copied["action"], orig["action"])
    assert src.episode_lengths == [5, 6], "the source dataset is left as it was"
