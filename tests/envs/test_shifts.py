"""Shift knobs on a tiny MuJoCo scene: camera orbit geometry, colour targets, action-noise statistics."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_skills.envs.shifts import ActionNoise, CameraOrbit, ColorRandomizer, NoisyPolicy, camera_target, orbit_camera

XML = """
<mujoco>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0 0 0" width="32" height="32"/>
    <material name="floor_mat" texture="grid" rgba="1 1 1 1"/>
    <material name="shared" rgba="0 1 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 .1" material="floor_mat"/>
    <body name="box" pos="0.3 0 0.1">
      <geom name="box_geom" type="box" size=".1 .1 .1" rgba="1 0 0 1"/>
      <body name="lid" pos="0 0 0.12"><geom name="lid_geom" type="box" size=".05 .05 .02" material="shared"/></body>
    </body>
    <body name="other" pos="-0.3 0 0.1"><geom name="other_geom" type="sphere" size=".1" material="shared"/></body>
    <body name="cam_body" pos="0 -1 1"><camera name="body_cam" pos="0 0 0" xyaxes="1 0 0 0 1 1"/></body>
    <camera name="cam" pos="0 -1 1" xyaxes="1 0 0 0 1 1"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture
def scene():
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _forward(d, cid):
    return -d.cam_xmat[cid].reshape(3, 3)[:, 2]


def test_camera_target_is_the_looked_at_surface(scene):
    m, d = scene
    np.testing.assert_allclose(camera_target(m, d, "cam"), [0.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("camera", ["cam", "body_cam"])
def test_orbit_geometry(scene, camera):
    m, d = scene
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    target = np.zeros(3)
    r0 = np.linalg.norm(d.cam_xpos[cid] - target)
    orbit_camera(m, d, camera, yaw_deg=30.0, pitch_deg=10.0)
    pos = d.cam_xpos[cid].copy()
    # distance to the target kept, still looking at it, horizon level (right axis horizontal)
    assert np.linalg.norm(pos - target) == pytest.approx(r0, rel=1e-9)
    to_target = (target - pos) / np.linalg.norm(target - pos)
    np.testing.assert_allclose(_forward(d, cid), to_target, atol=1e-9)
    assert abs(d.cam_xmat[cid].reshape(3, 3)[2, 0]) < 1e-9
    # yaw 30 deg counter-clockwise from above: azimuth of the camera position moved by +30 deg
    az0 = math.degrees(math.atan2(-1.0, 0.0))
    assert math.degrees(math.atan2(pos[1], pos[0])) == pytest.approx(az0 + 30.0, abs=1e-6)
    # pitch +10 deg: elevation went from 45 to 55 deg
    assert math.degrees(math.asin(pos[2] / r0)) == pytest.approx(55.0, abs=1e-6)


def test_orbit_unknown_camera(scene):
    m, d = scene
    with pytest.raises(ValueError, match=r"valid cameras: \['cam', 'body_cam'\]"):
        orbit_camera(m, d, "nope", 1.0, 0.0)


def test_camera_orbit_deterministic_and_not_accumulating(scene):
    m, d = scene
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "cam")
    pos0 = m.cam_pos[cid].copy()
    knob = CameraOrbit("cam", yaw=(-10.0, 10.0), pitch=(0.0, 5.0))
    a = knob.apply(m, d, np.random.default_rng(0))
    pa = d.cam_xpos[cid].copy()
    assert np.linalg.norm(pa - pos0) > 1e-3
    knob.apply(m, d, np.random.default_rng(1))
    b = knob.apply(m, d, np.random.default_rng(0))
    assert a == b and -10 <= a[0] <= 10 and 0 <= a[1] <= 5
    np.testing.assert_allclose(d.cam_xpos[cid], pa, atol=1e-12)  # same draw, same pose: no accumulation
    knob.restore(m, d)
    np.testing.assert_allclose(m.cam_pos[cid], pos0)
    with pytest.raises(ValueError, match="low <= high"):
        CameraOrbit("cam", yaw=(5.0, -5.0))


def test_color_randomizer_targets_only_named_bodies(scene):
    m, d = scene
    rgba0, matid0, mat0 = m.geom_rgba.copy(), m.geom_matid.copy(), m.mat_rgba.copy()
    knob = ColorRandomizer(bodies=["box"])
    colors = knob.apply(m, np.random.default_rng(0))
    box, lid, other, floor = (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("box_geom", "lid_geom", "other_geom", "floor"))
    # the box subtree (box + lid) shares one colour; the lid's shared material is detached, not edited
    np.testing.assert_allclose(m.geom_rgba[box, :3], colors["box"])
    np.testing.assert_allclose(m.geom_rgba[lid, :3], colors["box"])
    assert m.geom_matid[lid] == -1
    np.testing.assert_array_equal(m.mat_rgba, mat0)
    for g in (other, floor):
        np.testing.assert_array_equal(m.geom_rgba[g], rgba0[g])
        assert m.geom_matid[g] == matid0[g]
    # deterministic and re-drawn from the originals
    again = knob.apply(m, np.random.default_rng(0))
    assert again == colors
    assert knob.apply(m, np.random.default_rng(1)) != colors
    knob.restore(m)
    np.testing.assert_array_equal(m.geom_rgba, rgba0)
    np.testing.assert_array_equal(m.geom_matid, matid0)


def test_color_randomizer_tint_and_whole_scene(scene):
    m, _ = scene
    tint = ColorRandomizer(geoms=["other_geom"], mode="tint")
    colors = tint.apply(m, np.random.default_rng(0))
    shared = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "shared")
    np.testing.assert_allclose(m.mat_rgba[shared, :3], colors["other_geom"])  # material kept, tinted
    tint.restore(m)
    everything = ColorRandomizer().apply(m, np.random.default_rng(0))
    assert len(everything) == m.ngeom
    with pytest.raises(ValueError, match="valid bodies: .*'box'"):
        ColorRandomizer(bodies=["boxx"]).apply(m)
    with pytest.raises(ValueError, match="mode"):
        ColorRandomizer(mode="paint")


def test_color_change_reaches_the_renderer(scene):
    m, d = scene
    with mujoco.Renderer(m, 32, 32) as renderer:
        renderer.update_scene(d, "cam")
        before = renderer.render().astype(int)
        ColorRandomizer(bodies=["other"]).apply(m, np.random.default_rng(0))
        renderer.update_scene(d, "cam")
        after = renderer.render().astype(int)
    assert np.abs(after - before).max() > 30


def test_action_noise_has_the_asked_std():
    t = ActionNoise(0.3, seed=0, low=-10.0, high=10.0)
    out = t.inv(TensorDict({"action": torch.zeros(20000, 7)}, [20000]))["action"]
    assert out.std().item() == pytest.approx(0.3, rel=0.02)
    assert out.mean().abs().item() < 0.01
    # same seed, same noise; clipped to the bounds
    t2 = ActionNoise(0.3, seed=0, low=-10.0, high=10.0)
    assert torch.equal(t2.inv(TensorDict({"action": torch.zeros(20000, 7)}, [20000]))["action"], out)
    clipped = ActionNoise(2.0, seed=1, low=-1.0, high=1.0).inv(TensorDict({"action": torch.zeros(1000, 7)}, [1000]))["action"]
    assert clipped.abs().max().item() == 1.0
    with pytest.raises(ValueError, match=">= 0"):
        ActionNoise(-1.0)


def test_noisy_policy_records_noisy_action():
    clean = lambda td: td.set("action", torch.full((4000, 7), 0.5))  # noqa: E731
    noisy = NoisyPolicy(clean, sigma=[0.1] * 6 + [0.0], low=-5, high=5, seed=3)
    a = noisy(TensorDict({}, [4000]))["action"]
    assert (a[:, :6] - 0.5).std().item() == pytest.approx(0.1, rel=0.05)
    assert torch.equal(a[:, 6], torch.full((4000,), 0.5))
    noisy.seed(3)
    assert torch.equal(noisy(TensorDict({}, [4000]))["action"], a)
    array = NoisyPolicy(lambda obs: np.zeros(7), sigma=0.2, seed=0)(None)
    assert array.shape == (7,) and np.abs(array).max() <= 1


def test_noisy_expert_drives_env_rollout():
    """issue 15: ``env.rollout(n, NoisyPolicy(make_expert(env), σ))`` failed inside torchrl's policy wrapper."""
    from torchrl_skills.envs import make_env
    from torchrl_skills.envs.experts import make_expert

    env = make_env("robosuite/Lift", cameras=())
    try:
        clean_expert = make_expert(env)
        noisy = NoisyPolicy(make_expert(env), sigma=0.3, seed=0)
        assert noisy.out_keys[-1] == "action"
        env.set_seed(5)
        noisy.reset(5)
        td = env.rollout(15, noisy, break_when_any_done=False)
        assert td["action"].shape == (15, 7) and bool((td["action"].abs() <= 1).all())
        env.set_seed(5)
        clean_expert.reset(5)
        clean = env.rollout(15, clean_expert, break_when_any_done=False)
        # same first observation, but the executed actions carry the noise
        assert torch.equal(td[0]["observation", "state"], clean[0]["observation", "state"])
        assert not torch.allclose(td["action"], clean["action"])
        env.set_seed(5)
        noisy.reset(5)
        again = env.rollout(15, noisy, break_when_any_done=False)
        assert torch.equal(again["action"], td["action"]), "reset(seed) restarts the expert and the noise together"
    finally:
        env.close()
