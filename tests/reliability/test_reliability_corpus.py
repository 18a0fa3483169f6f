"""The reliability corpus (issue 11): bad inputs and faults, each with the exact outcome it must get.

Every case builds its own bad input or fault in ``tmp_path`` and asserts one of:

* an error of a given type whose message names what is wrong (the file, key or value) and matches a pattern;
* a result that stays right despite the fault (episodes kept, a fallback taken, nothing left behind).

``CASES`` maps a case name to its function; ``test_corpus_size`` holds the corpus at >= 50 cases.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.data import DemoDataset, DemoWriter, import_robomimic
from torchrl_skills.data import integrity
from torchrl_skills.data.integrity import leaf_path, verify
from torchrl_skills.evaluation.rollout import EvaluationAborted, rollout_episodes
from torchrl_skills.testing import make_dataset, make_episode, write_robomimic_hdf5
from torchrl_skills.utils.checkpoint import (CorruptCheckpointError, check_device, load_checkpoint,
                                             resume_checkpoint, save_checkpoint)

CASES: dict = {}


def case(fn):
    CASES[fn.__name__] = fn
    return fn


def _ds(tmp_path, n=3, **kw):
    return make_dataset(tmp_path / "demos", n, **kw)


def _leaf(ds, key="action"):
    return leaf_path(ds.root / "storage", key)


def _edit_meta(root, fn):
    p = Path(root) / "metadata.json"
    meta = json.loads(p.read_text())
    fn(meta)
    p.write_text(json.dumps(meta))


def _killed_writer(tmp_path, n=2):
    """A writer with ``n`` episodes in chunks, never closed (as if killed)."""
    w = DemoWriter(tmp_path / "killed")
    for i in range(n):
        w.add_episode(make_episode(4, seed=i), task="t")
    return w


# ------------------------------------------------------------------------------------------------ data integrity
@case
def storage_leaf_deleted(tmp_path):
    ds = _ds(tmp_path)
    _leaf(ds).unlink()
    with pytest.raises(ValueError, match=r"leaf 'action' is missing .*action\.memmap not found"):
        DemoDataset.open(ds.root)


@case
def storage_leaf_truncated_is_not_zero_filled(tmp_path):
    ds = _ds(tmp_path)
    f = _leaf(ds)
    with open(f, "r+b") as fh:
        fh.truncate(40)
    with pytest.raises(ValueError, match=r"leaf 'action' is truncated: .* holds 40 bytes, expected"):
        DemoDataset.open(ds.root)
    assert f.stat().st_size == 40  # checked before load_memmap, which would have re-extended it with zeros


@case
def storage_leaf_longer_than_schema(tmp_path):
    ds = _ds(tmp_path)
    with open(_leaf(ds), "ab") as fh:
        fh.write(b"\0" * 28)
    with pytest.raises(ValueError, match="leaf 'action' is longer than the schema says"):
        DemoDataset.open(ds.root)


@case
def nested_leaf_deleted(tmp_path):
    ds = _ds(tmp_path)
    leaf_path(ds.root / "storage", "next.observation.state").unlink()
    with pytest.raises(ValueError, match=r"leaf 'next.observation.state' is missing"):
        DemoDataset.open(ds.root)


@case
def episode_lengths_swapped_in_metadata(tmp_path):
    ds = _ds(tmp_path)
    assert ds.episode_lengths[0] != ds.episode_lengths[1]

    def swap(meta):
        e = meta["episodes"]
        e[0]["length"], e[1]["length"] = e[1]["length"], e[0]["length"]

    _edit_meta(ds.root, swap)
    with pytest.raises(ValueError, match="episode lengths in metadata.json do not match the data"):
        DemoDataset.open(ds.root)


@case
def episode_length_sum_edited(tmp_path):
    ds = _ds(tmp_path)

    def grow(meta):
        meta["episodes"][0]["length"] += 1

    _edit_meta(ds.root, grow)
    with pytest.raises(ValueError, match=r"lengths sum to \d+ steps, the storage holds \d+"):
        DemoDataset.open(ds.root)


@case
def schema_dtype_edited(tmp_path):
    ds = _ds(tmp_path)

    def retype(meta):
        meta["schema"]["action"]["dtype"] = "int32"  # same size: passes the size check, not the dtype check

    _edit_meta(ds.root, retype)
    with pytest.raises(ValueError, match=r"leaf 'action' is \[7\] torch.float32; the schema says \[7\] int32"):
        DemoDataset.open(ds.root)


@case
def storage_directory_deleted(tmp_path):
    ds = _ds(tmp_path)
    shutil.rmtree(ds.root / "storage")
    with pytest.raises(ValueError, match=r"metadata says complete but .*storage is missing"):
        DemoDataset.open(ds.root)


@case
def metadata_not_json(tmp_path):
    ds = _ds(tmp_path)
    (ds.root / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"metadata.json: not valid JSON"):
        DemoDataset.open(ds.root)


@case
def metadata_of_another_format(tmp_path):
    ds = _ds(tmp_path)
    _edit_meta(ds.root, lambda m: m.update(format="lerobot"))
    with pytest.raises(ValueError, match="format is 'lerobot', expected 'torchrl_skills.demos'"):
        DemoDataset.open(ds.root)


@case
def metadata_from_a_newer_library(tmp_path):
    ds = _ds(tmp_path)
    _edit_meta(ds.root, lambda m: m.update(format_version=99))
    with pytest.raises(ValueError, match="format_version 99 is newer .* upgrade torchrl_skills"):
        DemoDataset.open(ds.root)


@case
def no_dataset_at_root(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no demo dataset here \(metadata.json not found\)"):
        DemoDataset.open(tmp_path / "nothing")


@case
def chunk_leaf_deleted_before_close(tmp_path):
    w = _killed_writer(tmp_path)
    (tmp_path / "killed" / "chunks" / "00000001" / "action.memmap").unlink()
    with pytest.raises(ValueError, match=r"episode 1 of .*leaf 'action' is missing"):
        w.close()
    meta = json.loads((tmp_path / "killed" / "metadata.json").read_text())
    assert meta["complete"] is False  # never marked complete with zeros for the missing data
    assert not list((tmp_path / "killed").glob(".storage.tmp*"))


@case
def stored_leaf_truncated_before_a_resumed_close(tmp_path):
    ds = _ds(tmp_path)
    w = DemoWriter(ds.root, resume=True)
    w.add_episode(make_episode(4, seed=9), task="task_0", language="do task 0")
    f = _leaf(ds)
    with open(f, "r+b") as fh:
        fh.truncate(40)
    with pytest.raises(ValueError, match=r"leaf 'action' is truncated: .* holds 40 bytes"):
        w.close()
    assert f.stat().st_size == 40  # checked before loading, so not zero-filled and copied into the new storage


@case
def chunk_leaf_truncated_before_close(tmp_path):
    w = _killed_writer(tmp_path)
    f = tmp_path / "killed" / "chunks" / "00000000" / "observation" / "image.memmap"
    with open(f, "r+b") as fh:
        fh.truncate(10)
    with pytest.raises(ValueError, match=r"episode 0 of .*leaf 'observation.image' is truncated"):
        w.close()


@case
def incomplete_dataset_with_a_truncated_chunk(tmp_path):
    _killed_writer(tmp_path)
    with open(tmp_path / "killed" / "chunks" / "00000001" / "action.memmap", "r+b") as fh:
        fh.truncate(8)
    with pytest.raises(ValueError, match=r"episode 1 of .*leaf 'action' is truncated"):
        DemoDataset.open(tmp_path / "killed", allow_incomplete=True)


@case
def verify_finds_a_flipped_byte(tmp_path):
    ds = _ds(tmp_path)
    f = _leaf(ds, "observation.state")
    raw = bytearray(f.read_bytes())
    raw[3] ^= 0x01
    f.write_bytes(bytes(raw))
    DemoDataset.open(ds.root)  # same size, dtype and shape: only the checksum can tell
    with pytest.raises(ValueError, match=r"leaf 'observation.state' .* has checksum [0-9a-f]+, the metadata records"):
        verify(ds.root)


@case
def verify_accepts_an_intact_dataset(tmp_path):
    ds = _ds(tmp_path)
    rep = verify(ds.root)
    assert rep["ok"] and rep["checksums"] == "checked" and rep["leaves"] == len(ds.metadata["schema"])


@case
def verify_of_a_dataset_without_checksums(tmp_path):
    """issue 26: a dataset without stored checksums is refused (a flipped byte would pass), with how to add them;
    add_checksums records them, after which a flipped byte is caught."""
    ds = _ds(tmp_path)
    _edit_meta(ds.root, lambda m: m.pop("checksums"))
    with pytest.raises(ValueError, match=r"stores no checksums.*verify --add-checksums"):
        verify(ds.root)
    assert verify(ds.root, allow_missing_checksums=True)["checksums"] == "absent"
    assert integrity.add_checksums(ds.root)["added"] is True
    assert verify(ds.root)["checksums"] == "checked"
    leaf = _leaf(ds)
    raw = bytearray(leaf.read_bytes())
    raw[-1] ^= 0xFF
    leaf.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="has checksum .* the metadata records"):
        verify(ds.root)


@case
def verify_of_an_incomplete_dataset(tmp_path):
    _killed_writer(tmp_path)
    with pytest.raises(ValueError, match="dataset is incomplete"):
        verify(tmp_path / "killed")


# ------------------------------------------------------------------------------------------------ writer input
@case
def nan_action(tmp_path):
    ep = make_episode(5)
    ep[keys.ACTION][2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'action' has NaN or inf values at steps \[2\]"):
        DemoWriter(tmp_path / "w").add_episode(ep)


@case
def inf_action(tmp_path):
    ep = make_episode(5)
    ep[keys.ACTION][4, 1] = float("inf")
    with pytest.raises(ValueError, match=r"NaN or inf values at steps \[4\]"):
        DemoWriter(tmp_path / "w").add_episode(ep)


@case
def episode_not_a_tensordict(tmp_path):
    with pytest.raises(TypeError, match="expects a TensorDict with batch_size \\[T\\], got dict"):
        DemoWriter(tmp_path / "w").add_episode({"action": torch.zeros(3, 2)})


@case
def batched_episode(tmp_path):
    ep = torch.stack([make_episode(4), make_episode(4)])
    with pytest.raises(ValueError, match=r"must have batch_size \[T\], got \[2, 4\]"):
        DemoWriter(tmp_path / "w").add_episode(ep)


@case
def empty_episode(tmp_path):
    with pytest.raises(ValueError, match="episode is empty"):
        DemoWriter(tmp_path / "w").add_episode(make_episode(3)[:0])


@case
def episode_without_action(tmp_path):
    with pytest.raises(KeyError, match="episode has no 'action' entry"):
        DemoWriter(tmp_path / "w").add_episode(make_episode(3).exclude(keys.ACTION))


@case
def integer_actions(tmp_path):
    ep = make_episode(3)
    ep[keys.ACTION] = torch.zeros(3, 7, dtype=torch.int64)
    with pytest.raises(TypeError, match="has dtype torch.int64; expected a floating dtype"):
        DemoWriter(tmp_path / "w").add_episode(ep)


@case
def second_episode_of_another_shape(tmp_path):
    w = DemoWriter(tmp_path / "w")
    w.add_episode(make_episode(3, state_dim=9))
    with pytest.raises(ValueError, match=r"entry 'next.observation.state' has shape \[13\] .* stores shape \[9\]"):
        w.add_episode(make_episode(3, state_dim=13))


@case
def second_episode_missing_a_key(tmp_path):
    w = DemoWriter(tmp_path / "w")
    w.add_episode(make_episode(3))
    with pytest.raises(ValueError, match=r"keys differ from the dataset's: missing \['next.observation.object_state', "
                                         r"'observation.object_state'\]"):
        w.add_episode(make_episode(3, object_dim=0))


@case
def rejected_episode_adds_no_task(tmp_path):
    w = DemoWriter(tmp_path / "w")
    w.add_episode(make_episode(3), task="a")
    bad = make_episode(3)
    bad[keys.ACTION][0, 0] = float("nan")
    with pytest.raises(ValueError):
        w.add_episode(bad, task="b")
    assert [t["name"] for t in w.metadata["tasks"]] == ["a"]


@case
def writer_on_an_existing_dataset(tmp_path):
    ds = _ds(tmp_path)
    with pytest.raises(ValueError, match="a demo dataset already exists here; pass resume=True"):
        DemoWriter(ds.root)


@case
def writer_on_a_user_directory(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="is not empty and holds no metadata.json"):
        DemoWriter(tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


@case
def reserved_metadata_key(tmp_path):
    with pytest.raises(ValueError, match=r"metadata keys \['episodes'\] are reserved"):
        DemoWriter(tmp_path / "w", metadata={"episodes": []})


@case
def metadata_not_json_serialisable(tmp_path):
    with pytest.raises(TypeError, match="metadata must be JSON-serialisable"):
        DemoWriter(tmp_path / "w", metadata={"when": object()})


@case
def close_without_episodes(tmp_path):
    with pytest.raises(ValueError, match="no episode was written"):
        DemoWriter(tmp_path / "w").close()


@case
def add_after_close(tmp_path):
    w = DemoWriter(tmp_path / "w")
    w.add_episode(make_episode(3))
    w.close()
    with pytest.raises(ValueError, match="writer is closed"):
        w.add_episode(make_episode(3))


@case
def max_steps_exceeded(tmp_path):
    w = DemoWriter(tmp_path / "w", max_steps=5)
    w.add_episode(make_episode(4))
    with pytest.raises(ValueError, match="would exceed max_steps=5"):
        w.add_episode(make_episode(4))


@case
def opening_a_killed_dataset(tmp_path):
    _killed_writer(tmp_path)
    with pytest.raises(ValueError, match="dataset is incomplete .* 2 complete episodes"):
        DemoDataset.open(tmp_path / "killed")
    assert DemoDataset.open(tmp_path / "killed", allow_incomplete=True).num_episodes == 2


@case
def one_task_two_languages(tmp_path):
    w = DemoWriter(tmp_path / "w")
    w.add_episode(make_episode(3), task="lift", language="lift the cube")
    with pytest.raises(ValueError, match="task 'lift' already has language 'lift the cube'"):
        w.add_episode(make_episode(3), task="lift", language="raise the block")


@case
def disk_full_before_an_episode(tmp_path, monkeypatch):
    w = DemoWriter(tmp_path / "w")
    w.add_episode(make_episode(3))
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(integrity.shutil, "disk_usage", lambda p: usage._replace(free=1000))
    with pytest.raises(OSError, match="not enough disk space to write episode 1") as err:
        w.add_episode(make_episode(3))
    assert err.value.errno == errno.ENOSPC
    assert not list((tmp_path / "w" / "chunks").glob(".tmp-*")) and w.num_episodes == 1


@case
def disk_full_at_consolidation(tmp_path, monkeypatch):
    w = _killed_writer(tmp_path)
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(integrity.shutil, "disk_usage", lambda p: usage._replace(free=1000))
    with pytest.raises(OSError, match="not enough disk space to consolidate"):
        w.close()
    monkeypatch.undo()
    assert not list((tmp_path / "killed").glob(".storage.tmp*"))
    assert DemoDataset.open(tmp_path / "killed", allow_incomplete=True).num_episodes == 2  # the episodes are safe


@case
def dead_process_temp_files_removed_on_resume(tmp_path):
    _killed_writer(tmp_path)
    root = tmp_path / "killed"
    (root / ".metadata.json.tmp-999999").write_text("{half")
    (root / ".storage.tmp-999999").mkdir()
    (root / "chunks" / ".tmp-00000007").mkdir()
    DemoWriter(root, resume=True).close()
    left = sorted(p.name for p in root.rglob(".*"))
    assert left == [] and DemoDataset.open(root).num_episodes == 2


# ------------------------------------------------------------------------------------------------ HDF5 import
def _h5(tmp_path, name="lift.hdf5", **kw):
    path = tmp_path / name
    write_robomimic_hdf5(path, kw.pop("num_demos", 2), image_size=8, **kw)
    return path


def _import(path, tmp_path, **kw):
    return import_robomimic(path, tmp_path / "imported", image_keys={"agentview_image": keys.IMAGE}, **kw)


@case
def hdf5_not_hdf5(tmp_path):
    p = tmp_path / "notes.hdf5"
    p.write_text("hello")
    with pytest.raises(ValueError, match=r"notes.hdf5: not an HDF5 file"):
        _import(p, tmp_path)


@case
def hdf5_truncated(tmp_path):
    p = _h5(tmp_path)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"lift.hdf5.*(truncated or corrupt|not an HDF5 file)"):
        _import(p, tmp_path)
    assert not (tmp_path / "imported").exists() and not list(tmp_path.glob(".imported.import-*"))


@case
def hdf5_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"gone.hdf5: no such file"):
        _import(tmp_path / "gone.hdf5", tmp_path)


@case
def hdf5_without_data_group(tmp_path):
    p = tmp_path / "empty.hdf5"
    with h5py.File(p, "w") as f:
        f.create_group("stuff")
    with pytest.raises(KeyError, match=r"empty.hdf5: no 'data' group \(found: \['stuff'\]\)"):
        _import(p, tmp_path)


def _edit_h5(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


def _rewrite(path, name, fn):
    """Replace the dataset ``name`` of an HDF5 file with ``fn(its array)``."""
    with h5py.File(path, "a") as f:
        arr = fn(f[name][()])
        del f[name]
        f[name] = arr


def _poke(index, value):
    def fn(arr):
        arr[index] = value
        return arr

    return fn


@case
def hdf5_nan_observation(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_1/obs/robot0_eef_pos", _poke((2, 1), np.nan))
    with pytest.raises(ValueError, match=r"data/demo_1/obs/robot0_eef_pos has 1 NaN or inf values \(steps \[2\]\)"):
        _import(p, tmp_path)


@case
def hdf5_inf_reward(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_0/rewards", _poke(0, np.inf))
    with pytest.raises(ValueError, match=r"data/demo_0/rewards has 1 NaN or inf values"):
        _import(p, tmp_path)


@case
def hdf5_nan_action(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_0/actions", _poke((1, 3), np.nan))
    with pytest.raises(ValueError, match=r"data/demo_0/actions has 1 NaN or inf values \(steps \[1\]\)"):
        _import(p, tmp_path)


@case
def hdf5_four_channel_images(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_0/obs/agentview_image", lambda arr: np.concatenate([arr, arr[..., :1]], -1))
    with pytest.raises(ValueError, match=r"data/demo_0/obs/agentview_image has 4 channels"):
        _import(p, tmp_path)


@case
def hdf5_complex_observation(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_0/obs/robot0_eef_pos", lambda arr: arr.astype(np.complex64))
    with pytest.raises(TypeError, match=r"data/demo_0/obs/robot0_eef_pos has complex dtype complex64"):
        _import(p, tmp_path)


@case
def hdf5_mask_lists_a_demo_twice(tmp_path):
    p = _h5(tmp_path, num_demos=3, masks={"train": ["demo_0", "demo_1", "demo_0"]})
    with pytest.raises(ValueError, match=r"mask/train lists demos more than once: \['demo_0'\]"):
        _import(p, tmp_path)


@case
def hdf5_mask_names_a_missing_demo_without_filter_key(tmp_path):
    p = _h5(tmp_path, masks={"valid": ["demo_7"]})
    with pytest.raises(KeyError, match=r"mask/valid lists demos that are not in data/: \['demo_7'\]"):
        _import(p, tmp_path)


@case
def hdf5_same_file_twice(tmp_path):
    p = _h5(tmp_path)
    with pytest.raises(ValueError, match=r"lift.hdf5: given twice"):
        import_robomimic([p, tmp_path / "." / "lift.hdf5"], tmp_path / "imported",
                         image_keys={"agentview_image": keys.IMAGE})


@case
def hdf5_non_demo_group_is_skipped(tmp_path, caplog):
    p = _h5(tmp_path)
    _edit_h5(p, lambda f: f["data"].create_group("stats").create_dataset("mean", data=np.zeros(3)))
    with caplog.at_level(logging.WARNING):
        ds = _import(p, tmp_path)
    assert ds.num_episodes == 2
    assert "skipping 1 group(s) under data/ that hold no 'actions' (not demos): ['stats']" in caplog.text


@case
def hdf5_unknown_filter_key(tmp_path):
    p = _h5(tmp_path)
    with pytest.raises(KeyError, match=r"no mask/test \(found filter keys: \['train', 'valid'\]\)"):
        _import(p, tmp_path, filter_key="test")


@case
def hdf5_arrays_of_different_lengths(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_0/obs/robot0_eef_pos", lambda arr: arr[:-1])
    with pytest.raises(ValueError, match=r"data/demo_0/obs/robot0_eef_pos has \d+ steps but .*actions has"):
        _import(p, tmp_path)


@case
def hdf5_error_names_the_users_file_not_the_temp_dir(tmp_path):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_1/obs/robot0_eef_pos", lambda arr: np.concatenate([arr, arr], -1))
    with pytest.raises(ValueError) as err:
        _import(p, tmp_path)
    msg = str(err.value)
    assert msg.startswith(f"{p}: data/demo_1: ") and ".import-" not in msg and "has shape" in msg


@case
def hdf5_failed_import_leaves_nothing_and_gives_no_resume_advice(tmp_path, caplog):
    p = _h5(tmp_path)

    _rewrite(p, "data/demo_1/actions", _poke((0, 0), np.inf))
    with caplog.at_level(logging.WARNING), pytest.raises(ValueError):
        _import(p, tmp_path)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["lift.hdf5"]
    assert "resume=True" not in caplog.text


@case
def hdf5_existing_root(tmp_path):
    p = _h5(tmp_path)
    _import(p, tmp_path)
    with pytest.raises(ValueError, match="already exists; pass overwrite=True"):
        _import(p, tmp_path)


# ------------------------------------------------------------------------------------------------ evaluation
class _FaultyEnv:
    """ToyVLAEnv that raises in ``_step`` at chosen (episode, step) pairs and records every action it receives."""

    @staticmethod
    def make(fail_at=(), nan_obs_at=()):
        from torchrl.envs import ToyVLAEnv

        class Env(ToyVLAEnv):
            def __init__(self):
                super().__init__(action_dim=2, state_dim=4, success_steps=2)
                self.episode, self.t, self.actions = -1, 0, []

            def _reset(self, td=None, **kw):
                self.episode, self.t = self.episode + 1, 0
                return super()._reset(td, **kw)

            def _step(self, td):
                self.actions.append(td["action"].clone())
                self.t += 1
                if (self.episode, self.t) in fail_at:
                    raise RuntimeError(f"MuJoCo instability in episode {self.episode}")
                out = super()._step(td)
                if (self.episode, self.t) in nan_obs_at:
                    out["observation", "state"] = torch.full_like(out["observation", "state"], float("nan"))
                return out

        return Env()


def _oracle(td):
    td["action"] = td["observation", "state"][..., 2:4]
    return td


@case
def policy_error_stays_in_its_episode(tmp_path):
    env = _FaultyEnv.make()
    calls = {"n": 0}

    def flaky(td):
        calls["n"] += 1
        if env.episode == 1:
            raise ValueError("bad checkpoint tensor")
        return _oracle(td)

    res = rollout_episodes(env, flaky, 3, max_steps=10, seed=0)
    assert res.failure == [None, "policy_error", None] and res.success.tolist() == [True, False, True]
    assert "ValueError: bad checkpoint tensor" in res.failure_message[1] and res.faults == {"policy_error": 1}


@case
def nan_action_never_reaches_the_simulator(tmp_path):
    env = _FaultyEnv.make()

    def nan_policy(td):
        td = _oracle(td)
        if env.episode == 0:
            td["action"] = torch.full_like(td["action"], float("nan"))
        return td

    res = rollout_episodes(env, nan_policy, 2, max_steps=10, seed=0)
    assert res.failure == ["nan_action", None] and res.length[0] == 0
    assert all(torch.isfinite(a).all() for a in env.actions)


@case
def nan_observation_ends_the_episode(tmp_path):
    env = _FaultyEnv.make(nan_obs_at={(0, 1)})
    res = rollout_episodes(env, _oracle, 2, max_steps=10, seed=0)
    assert res.failure[0] == "nan_observation" and res.failure[1] is None and bool(res.success[1])


@case
def sim_error_goes_on_with_a_fresh_env(tmp_path):
    env = _FaultyEnv.make(fail_at={(1, 1)})
    fresh = []

    def make_env():
        fresh.append(_FaultyEnv.make())
        return fresh[-1]

    res = rollout_episodes(env, _oracle, 4, max_steps=10, seed=0, make_env=make_env)
    assert res.failure == [None, "sim_error", None, None] and len(fresh) == 1
    assert res.success.tolist() == [True, False, True, True] and fresh[0].episode == 1  # episodes 3 and 4 ran there


@case
def consecutive_faults_abort_with_the_partial_result(tmp_path):
    env = _FaultyEnv.make()

    def broken(td):
        if env.episode >= 1:
            raise RuntimeError("cuda error")
        return _oracle(td)

    with pytest.raises(EvaluationAborted, match=r"aborted after 3 faulty rounds in a row .*policy_error") as err:
        rollout_episodes(env, broken, 10, max_steps=10, seed=0, max_consecutive_faults=3)
    assert err.value.result.failure == [None, "policy_error", "policy_error", "policy_error"]


@case
def faults_are_in_the_summary(tmp_path):
    env = _FaultyEnv.make(fail_at={(0, 1)})
    res = rollout_episodes(env, _oracle, 2, max_steps=10, seed=0)
    assert res.as_dict()["faults"] == {"sim_error": 1} and res.as_dict()["num_episodes"] == 2


# ------------------------------------------------------------------------------------------------ checkpoints, CLI
def _net_ckpt(tmp_path, name="ckpt_0001.pt", width=3):
    net = torch.nn.Linear(2, width)
    return net, save_checkpoint(tmp_path / "ck" / name, {"model": net}, epoch=int(name[5:9]))


@case
def corrupt_checkpoint(tmp_path):
    net, p = _net_ckpt(tmp_path)
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(CorruptCheckpointError, match=r"ckpt_0001.pt: corrupt checkpoint, cannot be read"):
        load_checkpoint(p, {"model": net})


@case
def corrupt_latest_checkpoint_falls_back(tmp_path, caplog):
    net, _ = _net_ckpt(tmp_path, "ckpt_0001.pt")
    _, latest = _net_ckpt(tmp_path, "ckpt_0002.pt")
    latest.write_bytes(b"\0" * 64)
    with caplog.at_level(logging.WARNING):
        path, state = resume_checkpoint(tmp_path / "ck", {"model": net})
    assert path.name == "ckpt_0001.pt" and state["epoch"] == 1
    assert "ckpt_0002.pt: corrupt checkpoint" in caplog.text and "falling back" in caplog.text


@case
def changed_architecture_on_resume(tmp_path):
    _, p = _net_ckpt(tmp_path, width=3)
    with pytest.raises(ValueError, match=r"module 'model' does not fit this checkpoint \(the architecture changed"):
        load_checkpoint(p, {"model": torch.nn.Linear(2, 5)})


@case
def unknown_device(tmp_path):
    with pytest.raises(ValueError, match=r"optim.device='gpu' is not a torch device"):
        check_device("gpu", "optim.device")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@case
def cuda_device_on_a_cpu_machine(tmp_path):
    with pytest.raises(ValueError, match=r"optim.device='cuda' but this machine has no usable CUDA device"):
        check_device("cuda", "optim.device")


def _cli(argv, capsys):
    from torchrl_skills.recipes.cli import main as cli_main

    rc = cli_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, [line for line in err if "WARNING" not in line and "robosuite" not in line]


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@case
def cli_cuda_device_is_one_line(tmp_path, capsys):
    rc, err = _cli(["train-bc", "--preset", "smoke", "optim.device=cuda", f"log.run_dir={tmp_path / 'run'}"], capsys)
    assert rc == 2 and len(err) == 1 and "optim.device='cuda' but this machine has no usable CUDA device" in err[0]
    assert not (tmp_path / "run").exists()  # refused before any work


@case
def cli_verify_of_a_corrupt_dataset_is_one_line(tmp_path, capsys):
    ds = _ds(tmp_path)
    _leaf(ds).unlink()
    rc, err = _cli(["verify", str(ds.root)], capsys)
    assert rc == 2 and len(err) == 1 and "leaf 'action' is missing" in err[0]


@case
def cli_verify_of_a_good_dataset(tmp_path, capsys):
    ds = _ds(tmp_path)
    from torchrl_skills.recipes.cli import main as cli_main

    assert cli_main(["verify", str(ds.root)]) == 0
    assert json.loads(capsys.readouterr().out)["datasets"][0]["checksums"] == "checked"


@case
def cli_run_dir_is_a_file(tmp_path, capsys):
    f = tmp_path / "run.txt"
    f.write_text("x")
    rc, err = _cli(["train-bc", "--preset", "smoke", f"log.run_dir={f}"], capsys)
    assert rc == 2 and len(err) == 1 and "is a file" in err[0]


@case
def cli_unknown_config_key(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        _cli(["train-bc", "--preset", "smoke", "optim.lr_typo=1"], capsys)
    assert err.value.code == 2


@case
def cli_disk_full_is_one_line(tmp_path, capsys, monkeypatch):
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(integrity.shutil, "disk_usage", lambda p: usage._replace(free=1000))
    rc, err = _cli(["collect-demos", "--preset", "smoke", f"out_dir={tmp_path / 'demos'}"], capsys)
    assert rc == 2 and len(err) == 1 and "not enough disk space" in err[0]


# ------------------------------------------------------------------------------------------------ envs
@case
def reset_of_a_closed_robosuite_env(tmp_path):
    from torchrl_skills.envs import RobosuiteEnv

    env = RobosuiteEnv("Lift", "Panda", cameras=(), seed=0)
    env.close()
    with pytest.raises(RuntimeError, match=r"RobosuiteEnv\('Lift'\) is closed; build a new env"):
        env.reset()


@case
def typo_robot_leaves_no_dataset(tmp_path):
    from torchrl_skills.envs.collect import collect_dataset

    with pytest.raises(Exception, match="Pandaa"):
        collect_dataset(tmp_path / "demos", ["robosuite/Lift"], 1, robot="Pandaa", cameras=(), progress=False)
    assert not (tmp_path / "demos").exists()  # the corrected rerun starts clean
    out = collect_dataset(tmp_path / "demos", ["robosuite/Lift"], 1, robot="Panda", cameras=(), progress=False,
                          horizon=5, success_only=False)
    assert DemoDataset.open(out["root"] if "root" in out else tmp_path / "demos").num_episodes == 1


@case
def import_overwrite_spares_a_user_directory(tmp_path):
    p = _h5(tmp_path)
    (tmp_path / "imported").mkdir()
    (tmp_path / "imported" / "thesis.tex").write_text("years of work")
    with pytest.raises(ValueError, match="holds files but no demo dataset .* overwrite=True only replaces a dataset"):
        _import(p, tmp_path, overwrite=True)
    assert (tmp_path / "imported" / "thesis.tex").read_text() == "years of work"


@case
def import_overwrite_of_a_regular_file(tmp_path):
    p = _h5(tmp_path)
    (tmp_path / "imported").write_text("a file")
    with pytest.raises(ValueError, match="is a file, not a demo dataset"):
        _import(p, tmp_path, overwrite=True)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["imported", "lift.hdf5"]  # no .old-<pid> left


@case
def import_overwrite_replaces_a_dataset(tmp_path):
    p = _h5(tmp_path)
    _import(p, tmp_path)
    assert _import(p, tmp_path, overwrite=True).num_episodes == 2


@case
def exported_env_args_rebuild_the_robosuite_env(tmp_path):
    import robosuite

    from torchrl_skills.data import export_robomimic
    from torchrl_skills.envs.collect import collect_dataset

    collect_dataset(tmp_path / "demos", ["robosuite/Lift"], 1, cameras=(), progress=False, horizon=4,
                    success_only=False)
    out = export_robomimic(DemoDataset.open(tmp_path / "demos"), tmp_path / "lift.hdf5")
    with h5py.File(out) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
    assert env_args["env_name"] == "Lift" and env_args["env_kwargs"]["robots"] == ["Panda"]
    env = robosuite.make(env_args["env_name"], **env_args["env_kwargs"])  # what robomimic's create_env does
    try:
        assert type(env).__name__ == "Lift" and env.robots[0].name == "Panda"
    finally:
        env.close()


@case
def export_on_a_full_disk(tmp_path, monkeypatch):
    from torchrl_skills.data import export_robomimic

    ds = _ds(tmp_path)
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(integrity.shutil, "disk_usage", lambda p: usage._replace(free=1000))
    with pytest.raises(OSError, match="not enough disk space to export 3 episodes to out.hdf5"):
        export_robomimic(ds, tmp_path / "out.hdf5")
    assert not list(tmp_path.glob("*.hdf5")) and not list(tmp_path.glob(".out.hdf5*"))


@case
def nan_expert_noise(tmp_path):
    from torchrl_skills.recipes import collect_demos

    with pytest.raises(ValueError, match="noise must be a finite std >= 0, got nan"):
        collect_demos.CollectDemosConfig(noise=float("nan"))


@case
def cli_inf_noise_is_one_line_and_leaves_nothing(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        _cli(["collect-demos", "--preset", "smoke", "noise=inf", f"out_dir={tmp_path / 'demos'}"], capsys)
    assert err.value.code == 2 and not (tmp_path / "demos").exists()


# ------------------------------------------------------------------------------------------------ round 3 (issue 26)
# Each class of the round-3 corpus: silent data loss in the importers, configs that cannot be right, verify passing
# what it has not checked, checkpoints loaded unchecked, run directories shared or left behind, a policy bug taken for
# simulator faults. Every case failed (a silent result or a crash) before the fixes.
def _add_camera(path, name, arr):
    def fn(f):
        for demo in ("demo_0", "demo_1"):
            f.create_dataset(f"data/{demo}/obs/{name}", data=arr)
    _edit_h5(path, fn)


_T = 12  # write_robomimic_hdf5's default episode length in these cases


def _camera_case(tmp_path, arr, match):
    p = _h5(tmp_path, lengths=[_T, _T])
    _add_camera(p, "side_image", arr)
    with pytest.raises(ValueError, match=match):
        import_robomimic(p, tmp_path / "imported")
    assert not (tmp_path / "imported").exists()
    # the explicit opt-out imports without it
    ds = import_robomimic(p, tmp_path / "imported", skip_cameras=["side_image"])
    assert ds.num_episodes == 2 and ("observation", "side_image") not in ds.td.keys(True, True)


@case
def hdf5_float32_camera_is_not_dropped_silently(tmp_path):
    _camera_case(tmp_path, np.random.rand(_T, 8, 8, 3).astype(np.float32),
                 r"lift.hdf5: data/demo_0/obs/side_image is an image-like array with dtype float32.*skip_cameras")


@case
def hdf5_two_channel_camera_is_not_dropped_silently(tmp_path):
    _camera_case(tmp_path, np.zeros((_T, 8, 8, 2), np.uint8), r"data/demo_0/obs/side_image .* 2 channels")


@case
def hdf5_rgba_camera_is_not_dropped_silently(tmp_path):
    _camera_case(tmp_path, np.zeros((_T, 8, 8, 4), np.uint8), r"data/demo_0/obs/side_image .* 4 channels")


@case
def hdf5_channels_first_camera_is_not_dropped_silently(tmp_path):
    _camera_case(tmp_path, np.zeros((_T, 3, 8, 8), np.uint8), r"side_image .* looks channels-first.*transpose")


@case
def hdf5_camera_without_channel_axis_is_not_dropped_silently(tmp_path):
    _camera_case(tmp_path, np.zeros((_T, 8, 8), np.uint8), r"side_image .* \(T, H, W: one channel without a channel axis")


@case
def hdf5_low_dim_import_may_drop_every_camera_on_purpose(tmp_path):
    p = _h5(tmp_path, lengths=[_T, _T])
    _add_camera(p, "side_image", np.zeros((_T, 3, 8, 8), np.float32))
    ds = import_robomimic(p, tmp_path / "imported", image_keys=())
    assert keys.IMAGE not in ds.td.keys(True, True)


@case
def hdf5_demo_without_actions_is_an_error(tmp_path):
    p = _h5(tmp_path, masks={"train": ["demo_0", "demo_1"]})
    _edit_h5(p, lambda f: f["data/demo_1"].__delitem__("actions"))
    # not "mask/train lists demos that are not in data/": the missing actions are the fault, named
    with pytest.raises(KeyError, match=r"lift.hdf5: data/demo_1 has no 'actions'"):
        _import(p, tmp_path)


@case
def hdf5_robomimic_without_rewards_needs_success(tmp_path):
    p = _h5(tmp_path)
    _edit_h5(p, lambda f: [f[f"data/{d}"].__delitem__("rewards") for d in ("demo_0", "demo_1")])
    with pytest.raises(KeyError, match=r"data/demo_0 has no 'rewards'.*pass success=True"):
        _import(p, tmp_path)
    assert _import(p, tmp_path, success=True).episode_success == [True, True]


@case
def hdf5_error_names_the_demo_the_layout_came_from(tmp_path):
    p = _h5(tmp_path)
    _rewrite(p, "data/demo_0/obs/agentview_image", lambda a: np.zeros((a.shape[0], 6, 6, 3), np.uint8))
    with pytest.raises(ValueError, match=r"data/demo_1: .*the first demo imported, .*data/demo_0"):
        _import(p, tmp_path)


def _libero_file(tmp_path, **kw):
    from torchrl_skills.testing import write_libero_hdf5

    p = tmp_path / "KITCHEN_SCENE1_open_the_drawer_demo.hdf5"
    write_libero_hdf5(p, 2, image_size=8, **kw)
    return p


@case
def libero_without_problem_info_needs_a_language(tmp_path):
    from torchrl_skills.data import import_libero

    p = _libero_file(tmp_path)
    _edit_h5(p, lambda f: f["data"].attrs.__delitem__("problem_info"))
    with pytest.raises(ValueError, match=r"open_the_drawer_demo.hdf5: no data attrs 'problem_info'.*language="):
        import_libero(p, tmp_path / "ds")
    assert import_libero(p, tmp_path / "ds", language="open it").tasks[0]["language"] == "open it"


@case
def libero_with_a_non_string_language_needs_a_language(tmp_path):
    from torchrl_skills.data import import_libero

    p = _libero_file(tmp_path)
    _edit_h5(p, lambda f: f["data"].attrs.__setitem__("problem_info", json.dumps({"language_instruction": 7})))
    with pytest.raises(ValueError, match=r"problem_info\['language_instruction'\] is 7, not a text"):
        import_libero(p, tmp_path / "ds")
    ds = import_libero(p, tmp_path / "ds", language_from_filename=True)
    assert ds.tasks[0]["language"] == "open the drawer"


@case
def config_nan_learning_rate_is_refused(tmp_path):
    from torchrl_skills.recipes.cli import make_config

    with pytest.raises(ValueError, match=r"optim.lr=nan.*finite"):
        make_config("train-bc", "smoke", ["optim.lr=nan"])
    from torchrl_skills.utils.training import OptimConfig

    with pytest.raises(ValueError, match=r"optim.lr must be a finite number > 0, got nan"):
        OptimConfig(lr=float("nan"))


@case
def config_negative_size_in_an_unused_field_is_refused(tmp_path):
    from torchrl_skills.recipes.cli import make_config

    # the Markov subpolicy does not use lstm_hidden, and the model has no cameras: both are still checked
    with pytest.raises(ValueError, match=r"SkillModelConfig.lstm_hidden must be >= 0, got -5"):
        make_config("pretrain-skills", "smoke", ["model.lstm_hidden=-5"])
    with pytest.raises(ValueError, match=r"SkillModelConfig.q_head_hidden holds layer widths, each must be >= 1"):
        make_config("pretrain-skills", "smoke", ["model.q_head_hidden=[16,-1]"])
    with pytest.raises(ValueError, match=r"BCModelConfig.camera_dim must be >= 0, got -2"):
        make_config("train-bc", "smoke", ["model.camera_dim=-2"])


@case
def cli_two_presets_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        _cli(["train-bc", "--preset", "smoke", "--preset", "paper", f"log.run_dir={tmp_path / 'run'}"], capsys)
    assert err.value.code == 2 and not (tmp_path / "run").exists()


@case
def cli_verify_of_an_unreadable_leaf_is_one_line(tmp_path, capsys):
    if os.geteuid() == 0:  # root reads anything: make the leaf a directory instead, which no one can read as a file
        ds = _ds(tmp_path)
        leaf = _leaf(ds)
        data = leaf.read_bytes()
        leaf.unlink()
        leaf.mkdir()
        (leaf / "x").write_bytes(data)
        from torchrl_skills.data.integrity import _leaf_checksum

        with pytest.raises(ValueError, match=r"leaf 'action' .* cannot be read"):
            _leaf_checksum(ds.root, ds.root / "storage", "action")
        return
    ds = _ds(tmp_path)
    _leaf(ds).chmod(0)
    rc, err = _cli(["verify", str(ds.root)], capsys)
    assert rc == 2 and len(err) == 1 and "cannot be read" in err[0]


@case
def cli_verify_add_checksums(tmp_path, capsys):
    ds = _ds(tmp_path)
    _edit_meta(ds.root, lambda m: m.pop("checksums"))
    rc, err = _cli(["verify", str(ds.root)], capsys)
    assert rc == 2 and len(err) == 1 and "verify --add-checksums" in err[0]
    from torchrl_skills.recipes.cli import main as cli_main

    assert cli_main(["verify", "--add-checksums", str(ds.root)]) == 0
    assert json.loads(capsys.readouterr().out)["datasets"][0]["checksums_added"] is True


@case
def checkpoint_with_flipped_bytes_is_refused_and_resume_falls_back(tmp_path, caplog):
    """torch does not check the zip CRCs: 64 flipped bytes inside a tensor used to load silently."""
    net, _ = _net_ckpt(tmp_path, "ckpt_0001.pt")
    _, latest = _net_ckpt(tmp_path, "ckpt_0002.pt")
    raw = bytearray(latest.read_bytes())
    start = raw.find(b"data/0") + 200  # inside the first tensor's storage record
    for i in range(start, start + 64):
        raw[i] ^= 0xFF
    latest.write_bytes(bytes(raw))
    with pytest.raises(CorruptCheckpointError, match=r"ckpt_0002.pt: corrupt checkpoint"):
        load_checkpoint(latest, {"model": net})
    with caplog.at_level(logging.WARNING):
        path, state = resume_checkpoint(tmp_path / "ck", {"model": net})
    assert path.name == "ckpt_0001.pt" and state["epoch"] == 1
    assert "falling back to" in caplog.text and "ckpt_0001.pt" in caplog.text and "ckpt_0002.pt" in caplog.text


def _bc_run(tmp_path, **kw):
    from torchrl_skills.recipes import train_bc
    from torchrl_skills.testing import write_multitask_demos

    root = tmp_path / "demos"
    if not root.exists():
        write_multitask_demos(root, per_task=1)
    cfg = train_bc.smoke()
    cfg.data.root, cfg.log.run_dir = str(root), str(kw.pop("run_dir", tmp_path / "run"))
    for k, v in kw.items():
        setattr(cfg.optim, k, v)
    return train_bc, cfg


@case
def rerun_with_deleted_or_truncated_config_is_refused(tmp_path):
    train_bc, cfg = _bc_run(tmp_path)
    train_bc.main(cfg)
    run = Path(cfg.log.run_dir)
    (run / "config.json").write_text('{"data": {')
    with pytest.raises(ValueError, match=r"holds checkpoints but its config.json cannot be read"):
        train_bc.main(cfg)
    assert (run / "config.json").read_text() == '{"data": {'  # not rewritten
    (run / "config.json").unlink()
    with pytest.raises(ValueError, match=r"holds checkpoints but its config.json is missing"):
        train_bc.main(cfg)
    assert not (run / "config.json").exists()


@case
def checkpoint_write_into_a_full_disk_is_one_line_and_leaves_no_temp(tmp_path, monkeypatch):
    net = torch.nn.Linear(2, 2)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match=r"no space left to write the checkpoint .*ckpt_0001.pt .*rerun") as err:
        save_checkpoint(tmp_path / "ck" / "ckpt_0001.pt", {"model": net})
    assert err.value.errno == errno.ENOSPC and "\n" not in str(err.value)
    assert list((tmp_path / "ck").iterdir()) == []


@case
def second_process_on_one_run_dir_is_refused(tmp_path):
    import subprocess
    import sys

    run = tmp_path / "run"
    from torchrl_skills.utils.lock import lock_run_dir, unlock_run_dir

    lock_run_dir(run)  # this process holds it, as a running job would
    try:
        code = ("from torchrl_skills.utils.lock import lock_run_dir\n"
                f"lock_run_dir({str(run)!r})\n")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and "RunDirBusyError" in proc.stderr and f"pid {os.getpid()}" in proc.stderr
    finally:
        unlock_run_dir(run)


@case
def a_killed_run_leaves_no_stale_lock(tmp_path):
    import signal
    import subprocess
    import sys
    import time as _time

    run = tmp_path / "run"
    code = ("import time\nfrom torchrl_skills.utils.lock import lock_run_dir\n"
            f"lock_run_dir({str(run)!r})\nprint('locked', flush=True)\ntime.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    from torchrl_skills.utils.lock import RunDirBusyError, lock_run_dir, unlock_run_dir

    with pytest.raises(RunDirBusyError, match=f"pid {proc.pid}"):
        lock_run_dir(run)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    _time.sleep(0.1)
    lock_run_dir(run)  # the kernel dropped the dead process's lock: no stale lock to clear by hand
    unlock_run_dir(run)


@case
def a_moved_run_dir_resumes(tmp_path):
    train_bc, cfg = _bc_run(tmp_path)
    first = train_bc.main(cfg)
    moved = tmp_path / "moved"
    shutil.move(cfg.log.run_dir, moved)
    train_bc2, cfg2 = _bc_run(tmp_path, run_dir=moved, epochs=3)
    out = train_bc2.main(cfg2)
    assert out["resumed_from"] == first["epochs"] and out["epochs"] == 3


@case
def a_refused_run_leaves_nothing_behind(tmp_path, capsys):
    from torchrl_skills.testing import write_multitask_demos

    write_multitask_demos(tmp_path / "demos", per_task=1)
    run = tmp_path / "ft"
    rc, err = _cli(["train-bc", "--preset", "smoke", "stage=finetune", f"init_from={tmp_path / 'missing'}",
                    f"data.root={tmp_path / 'demos'}", "data.tasks=[Lift]", f"log.run_dir={run}"], capsys)
    assert rc == 2 and len(err) == 1 and "no checkpoint at" in err[0]
    assert not run.exists()


@case
def writer_errors_name_the_users_paths(tmp_path, monkeypatch):
    from torchrl_skills.data import writer as writer_mod

    real = os.replace

    def refuse(src, dst):
        if str(dst).endswith("metadata.json"):
            raise OSError(errno.EACCES, "Permission denied")
        return real(src, dst)

    monkeypatch.setattr(writer_mod.os, "replace", refuse)
    with pytest.raises(OSError) as err:
        writer_mod.write_json_atomic(tmp_path / "metadata.json", {"a": 1})
    assert str(tmp_path / "metadata.json") in str(err.value) and ".tmp-" not in str(err.value)
    assert [p.name for p in tmp_path.iterdir()] == []


def _tiny_env():
    from torchrl.envs import ToyVLAEnv

    return ToyVLAEnv()


@case
def policy_without_an_action_is_one_error_for_the_run(tmp_path):
    from torchrl_skills.evaluation.rollout import PolicyOutputError

    env = _tiny_env()
    with pytest.raises(PolicyOutputError, match=r"the policy wrote no 'action' entry"):
        rollout_episodes(env, lambda td: td, 5, max_steps=4)


@case
def policy_with_a_wrong_action_shape_is_one_error_for_the_run(tmp_path):
    from torchrl_skills.evaluation.rollout import PolicyOutputError

    env = _tiny_env()
    shape = tuple(env.action_spec.shape)

    def policy(td):
        td.set("action", torch.zeros(*shape[:-1], shape[-1] + 1))
        return td

    with pytest.raises(PolicyOutputError, match=r"action has shape .* the env takes"):
        rollout_episodes(env, policy, 5, max_steps=4)


# ------------------------------------------------------------------------------------------------ the tests
@pytest.mark.parametrize("name", sorted(CASES))
def test_case(name, tmp_path, request):
    fn = CASES[name]
    import inspect

    kwargs = {"tmp_path": tmp_path}
    for fixture in inspect.signature(fn).parameters:
        if fixture != "tmp_path":
            kwargs[fixture] = request.getfixturevalue(fixture)
    marks = getattr(fn, "pytestmark", [])
    for m in marks:
        if m.name == "skipif" and m.args and m.args[0]:
            pytest.skip(m.kwargs.get("reason", ""))
    fn(**kwargs)


def test_corpus_size():
    assert len(CASES) >= 50, len(CASES)
