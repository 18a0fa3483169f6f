"""Shift datasets: each shifted source differs from the in-distribution one in exactly its factor."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.envs import shift_datasets as sd
from torchrl_skills.envs.shift_datasets import SHIFTS, CollectionSpec, make_collection_env, make_shift_spec


@pytest.mark.parametrize("shift", SHIFTS)
def test_each_magnitude_changes_only_its_factor(shift):
    spec = make_shift_spec(shift)
    assert spec.source(spec.in_dist) == spec.target
    assert spec.changed_fields(spec.in_dist) == ()
    assert len(spec.magnitudes) >= 4, "in-distribution plus at least 3 shifted magnitudes"
    for m in spec.magnitudes[1:]:
        changed = spec.changed_fields(m)
        assert changed, f"{shift}/{m} is identical to the target"
        assert set(changed) <= set(spec.factors), f"{shift}/{m} changes {changed}, allowed {spec.factors}"
    # distinct magnitudes are distinct datasets
    assert len({s.fingerprint() for s in spec.sources}) == len(spec.sources)


def test_paper_magnitudes():
    cam = make_shift_spec("camera")
    assert [cam.source(m).camera_yaw for m in cam.magnitudes] == [(0.0, 0.0), (-10.0, 10.0), (0.0, 20.0), (10.0, 30.0)]
    noise = make_shift_spec("noise")
    assert [noise.source(m).noise for m in noise.magnitudes[:5]] == [0.05, 0.8, 1.6, 2.4, 3.2]
    assert noise.source("multi-op").variation == "diverse" and noise.source("multi-op").noise == 0.05
    morph = make_shift_spec("morphology")
    assert morph.target.robots == ("Panda",)
    assert "Panda" not in morph.source("held-out-5").robots and len(morph.source("held-out-5").robots) == 5
    task = make_shift_spec("task")
    assert set(task.source("ML10-train").tasks).isdisjoint(sd.ML10_TEST)
    assert len(task.source("ML10-train").tasks) == 10
    assert make_shift_spec("color").source("object").color_bodies == ("drawer",)


def test_spec_errors():
    with pytest.raises(ValueError, match="unknown shift"):
        make_shift_spec("lighting")
    with pytest.raises(ValueError, match="ML10 test task"):
        make_shift_spec("camera", task="reach-v3")
    with pytest.raises(ValueError, match="no magnitude"):
        make_shift_spec("camera").source("shift-9")
    with pytest.raises(ValueError, match="robots"):
        CollectionSpec("robosuite", ("Lift",))
    with pytest.raises(ValueError, match="low <= high"):
        CollectionSpec("metaworld", ("drawer-open-v3",), camera_yaw=(10.0, 0.0))


def _reset(spec, seed=3):
    env = make_collection_env(spec, seed=0)
    env.set_seed(seed)
    td = env.reset()
    model = env.base_env.model
    cid = [model.camera(i).name for i in range(model.ncam)].index(spec.camera)
    state = {
        "image": td[keys.IMAGE].clone(),
        "object_state": td[keys.OBJECT_STATE].clone(),
        "cam": np.concatenate([model.cam_pos[cid], model.cam_quat[cid]]).copy(),
        "geom_rgba": model.geom_rgba.copy(),
        "geom_matid": model.geom_matid.copy(),
    }
    return env, state


def test_camera_and_color_shift_rendered_frames():
    """Tiny 32² MetaWorld frames: camera shift moves only the camera, colour shift changes only the drawer's rgba."""
    cam = make_shift_spec("camera", image_size=32, horizon=5)
    col = make_shift_spec("color", image_size=32, horizon=5)
    assert cam.target == col.target
    envs = []
    try:
        env, base = _reset(cam.target)
        envs.append(env)
        env, moved = _reset(cam.source("shift-2"))
        envs.append(env)
        env, recoloured = _reset(col.source("object"))
        envs.append(env)
        drawer = env.base_env.model.body("drawer").id
        model = env.base_env.model
        # camera shift: pose differs; colours and scene identical
        assert not np.allclose(base["cam"], moved["cam"])
        np.testing.assert_array_equal(base["geom_rgba"], moved["geom_rgba"])
        torch.testing.assert_close(base["object_state"], moved["object_state"])
        assert not torch.equal(base["image"], moved["image"])
        # colour shift: only geoms of the drawer's subtree change colour; camera and scene identical
        np.testing.assert_allclose(base["cam"], recoloured["cam"])
        torch.testing.assert_close(base["object_state"], recoloured["object_state"])
        changed = np.flatnonzero((base["geom_rgba"] != recoloured["geom_rgba"]).any(1)
                                 | (base["geom_matid"] != recoloured["geom_matid"]))
        assert changed.size > 0
        roots = set()
        for g in changed:
            b = int(model.geom_bodyid[g])
            while model.body_parentid[b] != 0:
                b = int(model.body_parentid[b])
            roots.add(b)
        assert roots == {drawer}
        assert not torch.equal(base["image"], recoloured["image"])
    finally:
        for e in envs:
            e.close()


def test_collection_resumes_and_is_deterministic(tmp_path, monkeypatch):
    """A collection killed after one episode resumes to the same data as an uninterrupted one; complete data is reused."""
    spec = dataclasses.replace(make_shift_spec("camera", image_size=32, horizon=4).source("shift-1"))
    full = sd.collect_dataset(spec, tmp_path / "full", 2, seed=0, progress=False)

    from torchrl_skills.envs import collect as shared_loop  # the one collection loop both datasets use

    real = shared_loop.episode_seed

    def crash_on_second(seed, i):
        if i == 1:
            raise RuntimeError("killed")
        return real(seed, i)

    monkeypatch.setattr(shared_loop, "episode_seed", crash_on_second)
    with pytest.raises(RuntimeError, match="killed"):
        sd.collect_dataset(spec, tmp_path / "resumed", 2, seed=0, progress=False)
    monkeypatch.setattr(shared_loop, "episode_seed", real)
    resumed = sd.collect_dataset(spec, tmp_path / "resumed", 2, seed=0, progress=False)
    assert resumed.num_episodes == full.num_episodes == 2
    torch.testing.assert_close(resumed.td[keys.IMAGE], full.td[keys.IMAGE])
    torch.testing.assert_close(resumed.td[keys.ACTION], full.td[keys.ACTION])
    # shift-1 draws a new camera yaw per video: the two videos' first frames differ
    starts = torch.nonzero(full.td[keys.IS_INIT].squeeze(-1)).squeeze(-1)
    assert not torch.equal(full.td[keys.IMAGE][starts[0]], full.td[keys.IMAGE][starts[1]])

    # complete: reused without building an env
    def no_env(*a, **k):
        raise AssertionError("a complete dataset must not be collected again")

    monkeypatch.setattr(sd, "make_collection_env", no_env)
    again = sd.collect_dataset(spec, tmp_path / "full", 2, seed=0, progress=False)
    assert again.num_episodes == 2
    with pytest.raises(ValueError, match="different dataset"):
        sd.collect_dataset(dataclasses.replace(spec, camera_yaw=(0.0, 20.0)), tmp_path / "full", 2, seed=0)


def test_noise_shift_changes_only_the_actions():
    """Same seed, σ 0.05 vs 1.6 on robosuite Lift: identical first frame and scene, different actions."""
    spec = make_shift_spec("noise", image_size=32, horizon=3)
    low, high = spec.target, spec.source("1.6")
    assert spec.changed_fields("1.6") == ("noise",)
    env = make_collection_env(low, seed=0)
    try:
        out = {}
        for s in (low, high):
            expert = sd._make_expert(env, s, seed=0)
            env.set_seed(7)
            expert.reset(7)
            out[s.noise] = env.rollout(3, expert, break_when_any_done=True)
        a, b = out[0.05], out[1.6]
        torch.testing.assert_close(a[keys.IMAGE][0], b[keys.IMAGE][0])
        torch.testing.assert_close(a[keys.OBJECT_STATE][0], b[keys.OBJECT_STATE][0])
        assert not torch.allclose(a[keys.ACTION], b[keys.ACTION])
        assert (b[keys.ACTION] - a[keys.ACTION]).abs().max() > 0.3
    finally:
        env.close()


def test_metaworld_noise_shift_shares_the_camera_target():
    noise = make_shift_spec("noise", suite="metaworld")
    assert noise.target == make_shift_spec("camera").target  # same target demos and eval env
    assert [noise.changed_fields(m) for m in noise.magnitudes[1:]] == [("noise",)] * 4 + [("variation",)]
    with pytest.raises(ValueError, match="runs on metaworld only"):
        make_shift_spec("camera", suite="robosuite")
    with pytest.raises(ValueError, match="suite must be one of"):
        make_shift_spec("noise", suite="libero")


def test_mixed_robot_videos_leave_out_the_proprio_state(tmp_path):
    """Sawyer (proprio 9) and IIWA (13) in one dataset: written without the proprio state, images kept per robot.

    Before, the second robot's episode was refused ("has shape [13]; the dataset stores shape [9]").
    """
    spec = dataclasses.replace(make_shift_spec("morphology", image_size=16, horizon=3).source("held-out-5"),
                               robots=("Sawyer", "IIWA"))
    assert sd.robot_specific_entries(spec) == (keys.STATE, (keys.NEXT, *keys.STATE))
    ds = sd.collect_dataset(spec, tmp_path / "mixed", 2, seed=0, progress=False)
    assert ds.num_episodes == 2
    assert keys.STATE not in ds.td.keys(True) and (keys.NEXT, *keys.STATE) not in ds.td.keys(True)
    assert ds.td[keys.IMAGE].shape[-3:] == (3, 16, 16) and ds.td[keys.ACTION].shape[-1] == 7
    assert ds.metadata["shift_dataset"]["dropped_entries"] == ["observation.state", "next.observation.state"]
    # one robot: nothing is left out
    single = dataclasses.replace(spec, robots=("IIWA",))
    assert sd.robot_specific_entries(single) == ()
    assert keys.STATE in sd.collect_dataset(single, tmp_path / "one", 1, seed=0, progress=False).td.keys(True)
