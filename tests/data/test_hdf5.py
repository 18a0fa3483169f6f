"""HDF5 import (robomimic, LIBERO) and export (robomimic): values, orientation, sorting, errors, atomicity."""
import json

import h5py
import numpy as np
import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.data import (
    SIM_STATE, DemoDataset, export_robomimic, import_libero, import_robomimic, sorted_demo_names,
)
from torchrl_skills.data import hdf5 as hdf5_mod
from torchrl_skills.testing import make_dataset, rotate_180, write_libero_hdf5, write_robomimic_hdf5

OBS = keys.OBSERVATION


def _chw(x):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def test_sorted_demo_names_numeric():
    assert sorted_demo_names(["demo_10", "demo_2", "demo_1", "demo_0", "demo_9"]) == [
        "demo_0", "demo_1", "demo_2", "demo_9", "demo_10"]


def test_import_robomimic_values_sorting_masks(tmp_path):
    names = ["demo_10", "demo_9", "demo_0", "demo_2"]  # written out of order
    truth = write_robomimic_hdf5(tmp_path / "lift.hdf5", 4, lengths=[3, 4, 5, 6], image_size=8,
                                 demo_names=names, masks={"train": ["demo_0", "demo_9", "demo_10"], "valid": ["demo_2"]})
    ds = import_robomimic(tmp_path / "lift.hdf5", tmp_path / "lift", metadata={"robot": "Panda"})
    order = ["demo_0", "demo_2", "demo_9", "demo_10"]
    assert ds.episode_lengths == [len(truth[n]["actions"]) for n in order]
    assert [d for _, d in ds.metadata["source"]["demos"]] == order
    assert ds.tasks == {0: {"name": "Lift", "language": "Lift"}}
    assert ds.metadata["robot"] == "Panda" and ds.metadata["env_args"]["env_name"] == "Lift"
    assert ds.metadata["masks"] == {"train": [0, 2, 3], "valid": [1]}
    assert ds.metadata["state_layout"] == [["robot0_joint_pos", 7], ["robot0_gripper_qpos", 2]]
    for ep, name in zip(ds.episode_ids, order):
        t, got = truth[name], ds.episode(ep)
        torch.testing.assert_close(got[keys.IMAGE], _chw(t["obs/agentview_image"]))  # no flip by default
        torch.testing.assert_close(got[keys.WRIST_IMAGE], _chw(t["obs/robot0_eye_in_hand_image"]))
        state = np.concatenate([t["obs/robot0_joint_pos"], t["obs/robot0_gripper_qpos"]], -1)
        nstate = np.concatenate([t["next_obs/robot0_joint_pos"], t["next_obs/robot0_gripper_qpos"]], -1)
        torch.testing.assert_close(got[keys.STATE], torch.from_numpy(state).float())
        torch.testing.assert_close(got[(keys.NEXT,) + keys.STATE], torch.from_numpy(nstate).float())
        torch.testing.assert_close(got[keys.OBJECT_STATE], torch.from_numpy(t["obs/object"]).float())
        torch.testing.assert_close(got[OBS, "robot0_eef_pos"], torch.from_numpy(t["obs/robot0_eef_pos"]).float())
        torch.testing.assert_close(got[keys.ACTION], torch.from_numpy(t["actions"]).float())
        torch.testing.assert_close(got[SIM_STATE], torch.from_numpy(t["states"]))
        assert got["next", "done"].squeeze(-1).tolist() == [False] * (len(t["actions"]) - 1) + [True]
        assert got["next", "success"][-1].item() and got["next", "terminated"][-1].item()
    assert (keys.NEXT,) + keys.IMAGE not in ds.td.keys(True)
    only_train = import_robomimic(tmp_path / "lift.hdf5", tmp_path / "train", filter_key="train")
    assert [d for _, d in only_train.metadata["source"]["demos"]] == ["demo_0", "demo_9", "demo_10"]


def test_import_libero_orientation_state_language(tmp_path):
    f = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    truth = write_libero_hdf5(f, 3, lengths=[4, 2, 5], image_size=16, language="turn on the stove",
                              demo_names=["demo_0", "demo_1", "demo_10"])
    ds = import_libero(f, tmp_path / "libero")
    assert ds.tasks == {0: {"name": "KITCHEN_SCENE3_turn_on_the_stove", "language": "turn on the stove"}}
    for ep, name in zip(ds.episode_ids, ["demo_0", "demo_1", "demo_10"]):
        t, got = truth[name], ds.episode(ep)
        # stored upside down, imported upright
        torch.testing.assert_close(got[keys.IMAGE], _chw(t["upright/agentview_rgb"]))
        torch.testing.assert_close(got[keys.WRIST_IMAGE], _chw(t["upright/eye_in_hand_rgb"]))
        assert not torch.equal(got[keys.IMAGE], _chw(t["obs/agentview_rgb"]))
        state = np.concatenate([t["obs/joint_states"], t["obs/gripper_states"]], -1)
        torch.testing.assert_close(got[keys.STATE], torch.from_numpy(state).float())
        assert got[keys.STATE].shape[-1] == 9
        # no next_obs in LIBERO: shifted by one, last repeated
        nxt = got[(keys.NEXT,) + keys.STATE]
        torch.testing.assert_close(nxt[:-1], got[keys.STATE][1:])
        torch.testing.assert_close(nxt[-1], got[keys.STATE][-1])
        for k in ("ee_states", "ee_pos", "ee_ori"):
            torch.testing.assert_close(got[OBS, k], torch.from_numpy(t[f"obs/{k}"]).float())
        torch.testing.assert_close(got[SIM_STATE], torch.from_numpy(t["states"]))
        assert got["next", "reward"].squeeze(-1).tolist() == [0.0] * (len(t["actions"]) - 1) + [1.0]
    assert ds.episode_success == [True, True, True]
    raw = import_libero(f, tmp_path / "raw", flip_images=False)
    torch.testing.assert_close(raw.episode(0)[keys.IMAGE], _chw(truth["demo_0"]["obs/agentview_rgb"]))
    rot = import_libero(f, tmp_path / "rot", flip_images="rotate180")
    torch.testing.assert_close(rot.episode(0)[keys.IMAGE], _chw(rotate_180(truth["demo_0"]["obs/agentview_rgb"])))
    with pytest.raises(ValueError, match="flip_images must be"):
        import_libero(f, tmp_path / "bad", flip_images="sideways")


def test_import_libero_many_files_language_fallback(tmp_path):
    a = tmp_path / "LIVING_ROOM_SCENE2_put_the_bowl_on_the_plate_demo.hdf5"
    b = tmp_path / "STUDY_SCENE1_pick_up_the_book_demo.hdf5"
    write_libero_hdf5(a, 2, image_size=8, language="put the bowl on the plate")
    write_libero_hdf5(b, 2, image_size=8, language="")  # empty instruction -> from the file name, when asked
    with pytest.raises(ValueError, match=r"STUDY_SCENE1_pick_up_the_book_demo.hdf5: problem_info\['language_instruction'\] "
                                         r"is '', not a text.*language_from_filename=True"):
        import_libero([a, b], tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    ds = import_libero([a, b], tmp_path / "ds", language_from_filename=True)
    assert [t["language"] for t in ds.tasks.values()] == ["put the bowl on the plate", "pick up the book"]
    assert ds.episode_task_ids == [0, 0, 1, 1]
    assert ds.filter(tasks=["STUDY_SCENE1_pick_up_the_book"]).episode_ids == [2, 3]
    batch = ds.window_buffer(batch_size=6, slice_len=3, seed=0).sample()
    for b_ in range(6):
        assert batch[keys.LANGUAGE][b_][0] == ds.languages[int(batch[keys.TASK_ID][b_, 0])]


def _robomimic_style_read(path, filter_key=None):
    """Read a file the way robomimic's SequenceDataset / FileUtils do (same accesses, same sorting)."""
    out = {}
    with h5py.File(path, "r") as f:
        env_meta = json.loads(f["data"].attrs["env_args"])
        if filter_key is not None:
            demos = [e.decode("utf-8") for e in np.array(f[f"mask/{filter_key}"][:])]
        else:
            demos = list(f["data"].keys())
        demos = [demos[i] for i in np.argsort([int(e[5:]) for e in demos])]
        for ep in demos:
            g = f[f"data/{ep}"]
            n = g.attrs["num_samples"]
            out[ep] = {"num_samples": int(n), "actions": g["actions"][()].astype("float32"),
                       "obs": {k: g[f"obs/{k}"][()] for k in g["obs"]},
                       "next_obs": {k: g[f"next_obs/{k}"][()] for k in g["next_obs"]}}
            assert all(v.shape[0] == n for v in out[ep]["obs"].values())
        total = int(f["data"].attrs["total"])
    return env_meta, total, out


def test_export_robomimic_layout_and_round_trip(tmp_path):
    src = write_robomimic_hdf5(tmp_path / "src.hdf5", 3, lengths=[4, 6, 3], image_size=8)
    ds = import_robomimic(tmp_path / "src.hdf5", tmp_path / "a", metadata={"env": "Lift"})
    out = export_robomimic(ds, tmp_path / "out.hdf5")
    env_meta, total, demos = _robomimic_style_read(out)
    assert env_meta["env_name"] == "Lift" and total == 13
    assert list(demos) == ["demo_0", "demo_1", "demo_2"] and demos["demo_1"]["num_samples"] == 6
    np.testing.assert_array_equal(demos["demo_1"]["obs"]["agentview_image"], src["demo_1"]["obs/agentview_image"])
    np.testing.assert_allclose(demos["demo_2"]["next_obs"]["robot0_gripper_qpos"],
                               src["demo_2"]["next_obs/robot0_gripper_qpos"], rtol=1e-6)
    _, _, valid = _robomimic_style_read(out, filter_key="valid")
    assert list(valid) == ["demo_2"]
    with h5py.File(out) as f:
        np.testing.assert_allclose(f["data/demo_0/states"][()], src["demo_0"]["states"])
        assert f["data/demo_0/dones"][()].tolist() == [0, 0, 0, 1]
    again = import_robomimic(out, tmp_path / "b")
    assert again.tasks == ds.tasks and again.metadata["masks"] == ds.metadata["masks"]
    a, b = ds.td, again.td
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for k in a.keys(True, True):
        torch.testing.assert_close(b[k], a[k], msg=f"{k} differs after export -> import")


def test_export_synthetic_dataset_round_trip_subset(tmp_path):
    ds = make_dataset(tmp_path / "ds", 5, num_tasks=2, image_keys=(keys.IMAGE, keys.WRIST_IMAGE))
    sub = ds.filter(tasks=["task_1"])
    out = export_robomimic(sub, tmp_path / "sub.hdf5")
    with h5py.File(out) as f:
        assert sorted_demo_names(f["data"].keys()) == ["demo_1", "demo_3"]
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "synthetic"
        assert f["data/demo_1/obs/robot0_joint_pos"].shape[-1] == 7
        assert f["data/demo_1/obs/robot0_eye_in_hand_image"].dtype == np.uint8
    back = import_robomimic(out, tmp_path / "back")
    assert [t["language"] for t in back.tasks.values()] == ["do task 1"]
    for i, ep in enumerate(sub.episode_ids):
        x, y = sub.episode(ep), back.episode(back.episode_ids[i])
        for k in (keys.IMAGE, keys.WRIST_IMAGE, keys.STATE, keys.OBJECT_STATE, keys.ACTION, ("next", "reward"),
                  (keys.NEXT,) + keys.STATE, ("next", "done"), ("next", "success")):
            torch.testing.assert_close(y[k], x[k], msg=str(k))
    with pytest.raises(ValueError, match="already exists; pass overwrite=True"):
        export_robomimic(sub, out)
    export_robomimic(sub, out, overwrite=True)


# ------------------------------------------------------------------ bad inputs
@pytest.fixture
def lib(tmp_path):
    path = tmp_path / "task_demo.hdf5"
    write_libero_hdf5(path, 4, lengths=[3, 4, 3, 5], image_size=8)
    return path


def _edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


def _replace(f, name, value):
    del f[name]
    f.create_dataset(name, data=value)


def test_error_missing_obs_key(lib, tmp_path):
    _edit(lib, lambda f: f["data/demo_3/obs"].pop("agentview_rgb") and None)
    with pytest.raises(KeyError, match=r"task_demo.hdf5: data/demo_3/obs has no key 'agentview_rgb' \(found: \[.*"
                                       r"'eye_in_hand_rgb'.*\]\); pass image_keys="):
        import_libero(lib, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_error_missing_robomimic_camera_hint(tmp_path):
    path = tmp_path / "low.hdf5"
    write_robomimic_hdf5(path, 2, image_names=(), image_size=8)
    with pytest.raises(KeyError, match=r"data/demo_0/obs has no key 'agentview_image'.*image_keys=\(\) for low-dim"):
        import_robomimic(path, tmp_path / "out", image_keys=["agentview_image"])
    ds = import_robomimic(path, tmp_path / "out")  # the cameras are read from the file: none here
    assert keys.IMAGE not in ds.td.keys(True) and ds.td[keys.STATE].shape[-1] == 9


def test_robomimic_cameras_are_inferred_from_the_file(tmp_path):
    """issue 15: our own single-camera export could not be read back without image_keys=."""
    from torchrl_skills.data.hdf5 import infer_robomimic_image_keys

    path = tmp_path / "one_cam.hdf5"
    write_robomimic_hdf5(path, 2, image_names=("robot0_eye_in_hand_image", "sideview_image"), image_size=8)
    assert infer_robomimic_image_keys(path) == {"robot0_eye_in_hand_image": keys.WRIST_IMAGE,
                                                "sideview_image": ("observation", "sideview_image")}
    ds = import_robomimic(path, tmp_path / "out")
    assert ds.td[keys.WRIST_IMAGE].shape[1:] == (3, 8, 8) and keys.IMAGE not in ds.td.keys(True)
    assert ds.td["observation", "sideview_image"].shape[1:] == (3, 8, 8)
    (tmp_path / "junk.hdf5").write_bytes(b"not an hdf5 file")  # left to the import's own error (tested below)
    assert infer_robomimic_image_keys(tmp_path / "junk.hdf5") == {"agentview_image": keys.IMAGE,
                                                                  "robot0_eye_in_hand_image": keys.WRIST_IMAGE}


def test_error_lengths_differ(lib, tmp_path):
    _edit(lib, lambda f: _replace(f, "data/demo_1/obs/joint_states", np.zeros((7, 7))))
    with pytest.raises(ValueError, match=r"data/demo_1/obs/joint_states has 7 steps but .*data/demo_1/actions has 4"):
        import_libero(lib, tmp_path / "out")


def test_error_nan_actions_and_import_is_atomic(lib, tmp_path):
    def poison(f):
        a = f["data/demo_2/actions"][()]
        a[1, 3] = np.nan
        a[2, 0] = np.inf
        _replace(f, "data/demo_2/actions", a)
    _edit(lib, poison)
    with pytest.raises(ValueError, match=r"task_demo.hdf5: data/demo_2/actions has 2 NaN or inf values \(steps \[1, 2\]\)"):
        import_libero(lib, tmp_path / "out")
    # demos 0 and 1 were written before the failure: nothing of them is left anywhere
    assert not (tmp_path / "out").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_failed_overwrite_keeps_previous_dataset(lib, tmp_path):
    first = import_libero(lib, tmp_path / "out")
    n = first.num_episodes
    _edit(lib, lambda f: _replace(f, "data/demo_3/actions", np.zeros((5, 7), dtype=np.int64)))
    with pytest.raises(TypeError, match=r"data/demo_3/actions has dtype int64; expected floating-point actions"):
        import_libero(lib, tmp_path / "out", overwrite=True)
    assert DemoDataset.open(tmp_path / "out").num_episodes == n
    with pytest.raises(ValueError, match="already exists; pass overwrite=True"):
        import_libero(lib, tmp_path / "out")


def test_error_empty_demo(lib, tmp_path):
    def empty(f):
        for k in list(f["data/demo_1"].keys()):
            del f[f"data/demo_1/{k}"]
        f.create_dataset("data/demo_1/actions", data=np.zeros((0, 7)))
    _edit(lib, empty)
    with pytest.raises(ValueError, match=r"data/demo_1 is empty \(actions has 0 steps\)"):
        import_libero(lib, tmp_path / "out")


def test_error_wrong_image_dtype_and_shape(lib, tmp_path):
    _edit(lib, lambda f: _replace(f, "data/demo_0/obs/eye_in_hand_rgb", np.zeros((3, 8, 8, 3), np.float32)))
    with pytest.raises(TypeError, match=r"data/demo_0/obs/eye_in_hand_rgb has dtype float32; expected uint8 HWC"):
        import_libero(lib, tmp_path / "out")
    _edit(lib, lambda f: _replace(f, "data/demo_0/obs/eye_in_hand_rgb", np.zeros((3, 8, 8), np.uint8)))
    with pytest.raises(ValueError, match=r"data/demo_0/obs/eye_in_hand_rgb has shape \[3, 8, 8\]; expected \(T, H, W, 3\)"):
        import_libero(lib, tmp_path / "out")


def test_error_wrong_lowdim_dtype(lib, tmp_path):
    _edit(lib, lambda f: _replace(f, "data/demo_2/obs/gripper_states", np.array([b"a", b"b", b"c"])))
    with pytest.raises(TypeError, match=r"data/demo_2/obs/gripper_states has dtype \|S1; expected a numeric array"):
        import_libero(lib, tmp_path / "out")


def test_error_not_hdf5_missing_file_no_data(tmp_path):
    txt = tmp_path / "notes.hdf5"
    txt.write_text("not hdf5")
    with pytest.raises(ValueError, match=r"notes.hdf5: not an HDF5 file"):
        import_robomimic(txt, tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="missing.hdf5: no such file"):
        import_libero(tmp_path / "missing.hdf5", tmp_path / "out")
    other = tmp_path / "other.hdf5"
    with h5py.File(other, "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(KeyError, match=r"other.hdf5: no 'data' group \(found: \['x'\]\)"):
        import_robomimic(other, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_error_missing_filter_key_and_state_key(tmp_path):
    path = tmp_path / "r.hdf5"
    write_robomimic_hdf5(path, 2, image_size=8)
    with pytest.raises(KeyError, match=r"r.hdf5: no mask/20_percent \(found filter keys: \['train', 'valid'\]\)"):
        import_robomimic(path, tmp_path / "out", filter_key="20_percent")
    with pytest.raises(KeyError, match=r"data/demo_0/obs has no key 'robot0_joint_vel'.*pass state_keys="):
        import_robomimic(path, tmp_path / "out", state_keys=["robot0_joint_vel"])


def test_import_reads_demo_by_demo_in_numeric_order(lib, tmp_path, monkeypatch):
    """The importer reads one demo per call, in numeric order (it never reads the whole file at once)."""
    seen = []
    real = hdf5_mod._read_demo

    def spy(f, path, demo, **kw):
        seen.append(demo)
        return real(f, path, demo, **kw)

    monkeypatch.setattr(hdf5_mod, "_read_demo", spy)
    ds = import_libero(lib, tmp_path / "out")
    assert seen == ["demo_0", "demo_1", "demo_2", "demo_3"] and ds.num_episodes == 4


def test_error_raw_robomimic_file_without_obs(tmp_path):
    path = tmp_path / "demo.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("data/demo_0/states", data=np.zeros((3, 5)))
        f.create_dataset("data/demo_0/actions", data=np.zeros((3, 7)))
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Lift"})
        f["data"].attrs["repository_version"] = np.array([1, 4])  # non-scalar attrs are kept as lists
    with pytest.raises(KeyError, match=r"demo.hdf5: data/demo_0 has no key 'obs'.*dataset_states_to_obs"):
        import_robomimic(path, tmp_path / "out")
    with h5py.File(path, "a") as f:
        f.create_dataset("data/demo_0/obs/robot0_joint_pos", data=np.zeros((3, 7)))
        f.create_dataset("data/demo_0/obs/robot0_gripper_qpos", data=np.zeros((3, 2)))
    with pytest.raises(KeyError, match=r"demo.hdf5: data/demo_0 has no 'rewards'.*pass success=True"):
        import_robomimic(path, tmp_path / "out", image_keys=(), object_key=None)
    ds = import_robomimic(path, tmp_path / "out", image_keys=(), object_key=None, success=True)
    assert ds.episode_success == [True]
    assert ds.metadata["source"]["attrs"][0]["repository_version"] == [1, 4]
    assert ds.td[keys.STATE].shape == (3, 9)
