"""RobosuiteEnv / RobosuiteWrapper: specs, keys, upright images, seeding, flags, shifts, GL lifetime, batching."""
from __future__ import annotations

import gc
import pickle
import subprocess
import sys
import textwrap
from functools import partial

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_skills import keys
from torchrl_skills.envs import _gl
from torchrl_skills.envs.experts import ROBOSUITE_TASKS, make_expert
from torchrl_skills.envs.robosuite import OBJECT_STATE_SLOTS, RobosuiteEnv, RobosuiteWrapper, camera_keys
from torchrl_skills.envs.shifts import CameraOrbit, ColorRandomizer

SIZE = 48


@pytest.fixture(scope="module")
def two_cam():
    env = RobosuiteEnv("Lift", cameras=("agentview", "robot0_eye_in_hand"), image_size=32, seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def view():
    env = RobosuiteEnv("Lift", cameras=("agentview",), image_size=SIZE, seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def state_env():
    env = RobosuiteEnv("Lift", cameras=(), seed=0)
    yield env
    env.close()


def _project(model, data, camera: str, point: np.ndarray, size: int) -> tuple[int, int]:
    """Pinhole projection to (row, col) of an *upright* image (row 0 at the top), from MuJoCo's camera frame."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    pc = data.cam_xmat[cid].reshape(3, 3).T @ (point - data.cam_xpos[cid])  # x right, y up, -z forward
    f = (size / 2) / np.tan(np.radians(model.cam_fovy[cid]) / 2)
    return int(size / 2 - f * pc[1] / -pc[2]), int(size / 2 + f * pc[0] / -pc[2])


def test_specs_and_keys(two_cam):
    check_env_specs(two_cam)
    td = two_cam.reset()
    assert td[keys.IMAGE].shape == (3, 32, 32) and td[keys.IMAGE].dtype == torch.uint8
    assert td[keys.WRIST_IMAGE].shape == (3, 32, 32)
    assert td[keys.STATE].shape == (9,) and td[keys.STATE].dtype == torch.float32
    assert td[keys.OBJECT_STATE].shape == (23,)  # the "slots" layout
    assert td[keys.SUCCESS].shape == (1,) and td[keys.SUCCESS].dtype == torch.bool
    assert td[keys.LANGUAGE] == "lift the red cube"
    assert keys.TASK_ID not in td.keys()
    assert two_cam.action_spec.shape == (7,)
    assert torch.equal(two_cam.action_spec.space.low, -torch.ones(7))
    # the default state is joint positions + gripper qpos, read from the raw robosuite obs
    raw = two_cam.raw_obs
    expected = np.concatenate([raw["robot0_joint_pos"], raw["robot0_gripper_qpos"]]).astype(np.float32)
    np.testing.assert_array_equal(td[keys.STATE].numpy(), expected)
    assert two_cam.task == "Lift" and two_cam.robot == "Panda"
    assert two_cam.base_env is two_cam._env


def test_images_are_upright(view):
    """The red cube's pixel, projected with MuJoCo's camera model, is red; in the row-flipped frame it is not."""
    td = view.reset()
    img = td[keys.IMAGE].permute(1, 2, 0).numpy().astype(int)
    sim = view.base_env.sim
    row, col = _project(sim.model._model, sim.data._data, "agentview", view.raw_obs["cube_pos"], SIZE)
    assert abs(row - SIZE // 2) > 1, "the cube projects onto the middle row: the test could not see a flip"

    def red(px):
        return px[0] > 50 and px[0] > 1.8 * px[1] and px[0] > 1.8 * px[2]

    assert red(img[row, col]), f"cube pixel {img[row, col]} at {(row, col)} is not red"
    assert not red(img[SIZE - 1 - row, col]), "the row-flipped frame has the cube at the same place"


def test_wrist_and_custom_keys():
    assert camera_keys(["robot0_eye_in_hand"]) == {"robot0_eye_in_hand": keys.WRIST_IMAGE}
    assert camera_keys(["frontview", "agentview"])["agentview"] == ("observation", "agentview_image")
    assert camera_keys(["agentview"], {"agentview": ("observation", "pixels")}) == {"agentview": ("observation", "pixels")}
    with pytest.raises(ValueError, match="not rendered"):
        camera_keys(["agentview"], {"frontview": "x"})
    with pytest.raises(ValueError, match="same key"):
        camera_keys(["agentview", "frontview"], {"frontview": keys.IMAGE})


def test_seeding_reproduces_resets(state_env):
    def cube_after_reset(seed):
        state_env.set_seed(seed)
        td = state_env.reset()
        return state_env.raw_obs["cube_pos"].copy(), td[keys.STATE].clone()

    a, sa = cube_after_reset(1)
    b, sb = cube_after_reset(1)
    c, _ = cube_after_reset(2)
    np.testing.assert_array_equal(a, b)
    assert torch.equal(sa, sb)
    assert not np.allclose(a, c)
    # consecutive resets differ
    d = state_env.raw_obs["cube_pos"].copy()
    state_env.reset()
    assert not np.allclose(d, state_env.raw_obs["cube_pos"])
    # the constructor's seed gives the same first reset as set_seed with that seed
    # (it also fixes model-level draws such as Lift's cube size, made when robosuite builds the model)
    fresh = RobosuiteEnv("Lift", cameras=(), seed=5)
    fresh.reset()
    first = fresh.raw_obs["cube_pos"].copy()
    fresh.set_seed(5)
    fresh.reset()
    np.testing.assert_array_equal(fresh.raw_obs["cube_pos"], first)
    fresh.close()


def test_horizon_truncates(state_env):
    state_env.horizon = 3
    try:
        rollout = state_env.rollout(10, break_when_any_done=True)
    finally:
        state_env.horizon = 200
    assert rollout.shape == (3,)
    assert rollout["next", keys.TRUNCATED].flatten().tolist() == [False, False, True]
    assert rollout["next", keys.DONE].flatten().tolist() == [False, False, True]
    assert not rollout["next", keys.TERMINATED].any()


def _lift_cube(env):
    sim, base = env.base_env.sim, env.base_env
    joint = base.cube.joints[0]
    qpos = sim.data.get_joint_qpos(joint).copy()
    qpos[2] += 0.2
    sim.data.set_joint_qpos(joint, qpos)
    sim.forward()


def test_success_reward_and_terminate_on_success(state_env):
    state_env.reset()
    td = state_env.rand_step(state_env.reset())
    assert not td["next", keys.SUCCESS].item() and td["next", keys.REWARD].item() == 0.0
    for terminate in (False, True):
        state_env.terminate_on_success = terminate
        try:
            state_env.reset()
            _lift_cube(state_env)
            td = state_env.step(_zero())
        finally:
            state_env.terminate_on_success = False
        nxt = td["next"]
        assert nxt[keys.SUCCESS].item()
        assert nxt[keys.REWARD].item() == 1.0  # robosuite's sparse reward, scaled to 1
        assert nxt[keys.TERMINATED].item() is terminate
        assert nxt[keys.DONE].item() is terminate
        assert not nxt[keys.TRUNCATED].item()


def _zero():
    from tensordict import TensorDict

    return TensorDict({"action": torch.zeros(7)}, [])


def test_camera_shift_moves_image_deterministically(view):
    view.set_seed(0)
    base = view.reset()[keys.IMAGE].float()
    knob = CameraOrbit("agentview", yaw=20.0, pitch=5.0)
    view.camera_shift = knob
    try:
        view.set_seed(0)
        shifted = view.reset()[keys.IMAGE].float()
        view.set_seed(0)
        again = view.reset()[keys.IMAGE].float()
        assert view.shift_params["camera_yaw"] == 20.0
        knob.yaw, knob.pitch = (-10.0, 10.0), 0.0
        view.set_seed(3)
        view.reset()
        y1 = view.shift_params["camera_yaw"]
        view.set_seed(3)
        view.reset()
        assert view.shift_params["camera_yaw"] == y1 and -10 <= y1 <= 10
    finally:
        knob.restore(view.base_env.sim.model, view.base_env.sim.data)
        view.camera_shift = None
    assert (shifted - base).abs().mean() > 10  # the view moved
    assert torch.equal(shifted, again)  # re-applied from the original pose, not accumulated
    view.set_seed(0)
    assert torch.equal(view.reset()[keys.IMAGE].float(), base)  # restored


def test_color_shift_touches_only_the_object(view):
    view.set_seed(0)
    base = view.reset()[keys.IMAGE].int()
    knob = ColorRandomizer(bodies=["cube_main"])
    view.color_shift = knob
    try:
        view.set_seed(0)
        colored = view.reset()[keys.IMAGE].int()
        sim = view.base_env.sim
        seg = sim.render(camera_name="agentview", width=SIZE, height=SIZE, segmentation=True)[::-1]
        gids = knob.groups(sim.model)["cube_main"]
    finally:
        knob.restore(view.base_env.sim.model)
        view.color_shift = None
    mask = (seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 1], gids)
    grown = mask.copy()  # one pixel of slack for edge pixels
    grown[1:] |= mask[:-1]
    grown[:-1] |= mask[1:]
    grown[:, 1:] |= mask[:, :-1]
    grown[:, :-1] |= mask[:, 1:]
    changed = ((colored - base).abs().amax(0) > 2).numpy()
    assert mask.sum() > 5 and changed.sum() > 0.5 * mask.sum()
    assert not (changed & ~grown).any(), f"{int((changed & ~grown).sum())} pixels changed outside the cube"


def test_render_lifetime_two_envs(view):
    """Building, closing or garbage-collecting other envs leaves this env's frames exactly as they were."""
    view.set_seed(0)
    view.reset()
    before = view.render_images()[keys.IMAGE].clone()
    other = RobosuiteEnv("PickPlaceCan", cameras=("agentview",), image_size=32, seed=0)
    other.rollout(2)
    assert torch.equal(view.render_images()[keys.IMAGE], before)
    live = _gl.live_render_contexts()
    other.close()
    assert _gl.live_render_contexts() == live - 1
    assert torch.equal(view.render_images()[keys.IMAGE], before)
    third = RobosuiteEnv("Lift", cameras=("agentview",), image_size=32, seed=1)
    third.rollout(2)
    del third
    gc.collect()
    assert torch.equal(view.render_images()[keys.IMAGE], before)


def test_clean_interpreter_exit():
    code = textwrap.dedent(
        """
        from torchrl_skills.envs.robosuite import RobosuiteEnv
        a = RobosuiteEnv("Lift", cameras=("agentview",), image_size=16)
        b = RobosuiteEnv("Lift", cameras=("agentview",), image_size=16)
        a.rollout(2); b.rollout(2)
        a.close()
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for bad in ("EGLError", "Traceback", "Exception ignored"):
        assert bad not in proc.stderr, proc.stderr[-2000:]


def test_gl_backend_selection_and_missing_library(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert _gl.setup_gl_backend() == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert _gl.setup_gl_backend() == "osmesa"  # the user's choice is kept
    monkeypatch.setattr(_gl.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(ImportError, match="libOSMesa.*cameras=\\(\\)"):
        _gl.check_gl_backend()


def test_bad_inputs_list_valid_names():
    with pytest.raises(ValueError, match="valid tasks: .*'Lift'"):
        RobosuiteEnv("Lfit", cameras=())
    with pytest.raises(ValueError, match="valid robots: .*'Panda'"):
        RobosuiteEnv("Lift", "Pandaa", cameras=())
    with pytest.raises(ValueError, match="render_quality"):
        RobosuiteEnv("Lift", cameras=(), render_quality="ultra")
    with pytest.raises(ValueError, match="valid cameras: .*'agentview'"):
        RobosuiteEnv("Lift", cameras=("agentvew",), image_size=16)


def test_bad_state_key(state_env):
    with pytest.raises(ValueError, match="valid keys: .*robot0_eef_pos"):
        RobosuiteWrapper(state_env.base_env, state_keys=["robot0_eef_posx"])


def test_wrapper_state_keys_and_task_id(state_env):
    env = RobosuiteWrapper(state_env.base_env, state_keys=["robot0_eef_pos", "cube_pos"], task_id=3, horizon=4)
    check_env_specs(env)
    rollout = env.rollout(10)
    assert rollout.shape == (4,)
    assert rollout[keys.STATE].shape == (4, 6)
    assert rollout[keys.TASK_ID].unique().tolist() == [3] and rollout[keys.TASK_ID].dtype == torch.int64
    np.testing.assert_allclose(rollout["next", keys.STATE][-1, 3:].numpy(), env.raw_obs["cube_pos"], rtol=1e-6)


def test_pickle_rebuilds(state_env):
    clone = pickle.loads(pickle.dumps(state_env))
    assert clone is not state_env and clone.task == "Lift"
    assert clone.observation_spec == state_env.observation_spec
    clone.close()


def test_serial_env():
    env = SerialEnv(2, partial(RobosuiteEnv, "Lift", cameras=(), seed=0))
    try:
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout.shape == (2, 3) and rollout[keys.STATE].shape == (2, 3, 9)
    finally:
        env.close()


@pytest.mark.slow
def test_other_robot():
    env = RobosuiteEnv("Lift", "Sawyer", cameras=())
    td = env.reset()
    assert env.robot == "Sawyer" and env.action_spec.shape == (7,)
    assert td[keys.STATE].shape == (9,)  # 7 joints + 2 gripper fingers
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["Panda", "Sawyer", "IIWA", "Jaco", "Kinova3", "UR5e"])
@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan"])
def test_all_robots_load(task, robot):
    env = RobosuiteEnv(task, robot, cameras=("agentview",), image_size=16)
    check_env_specs(env)
    assert env.action_spec.shape == (7,)
    env.close()


@pytest.mark.slow
def test_parallel_env():
    env = ParallelEnv(2, partial(RobosuiteEnv, "Lift", cameras=("agentview",), image_size=16, seed=0))
    try:
        rollout = env.rollout(3)
        assert rollout[keys.IMAGE].shape == (2, 3, 3, 16, 16)
    finally:
        env.close()


@pytest.mark.slow
def test_hard_reset_keeps_guard_and_quality():
    env = RobosuiteEnv("Lift", cameras=("agentview",), image_size=16, hard_reset=True)
    env.reset()
    ctx = env.base_env.sim._render_context_offscreen
    assert hasattr(ctx, "_guarded_free") and env.base_env.sim.model.vis.quality.offsamples == 0
    env.close()


def test_action_noise_transform_reaches_the_simulator():
    from torchrl.envs import TransformedEnv

    from torchrl_skills.envs.shifts import ActionNoise

    base = RobosuiteEnv("Lift", cameras=())

    def eef_moves(env):
        base.set_seed(0)
        td = env.reset()
        start = base.raw_obs["robot0_eef_pos"].copy()
        out = env.step(td.set("action", torch.zeros(7)))
        return out["action"], float(np.linalg.norm(base.raw_obs["robot0_eef_pos"] - start))

    _, still = eef_moves(base)
    env = TransformedEnv(base, ActionNoise(0.8, seed=0))
    action, moved = eef_moves(env)
    env.close()
    assert torch.equal(action, torch.zeros(7))  # the recorded action stays the policy's
    assert moved > still + 1e-3  # the executed one was noisy


def _slot(td, name):
    return td[keys.OBJECT_STATE][..., OBJECT_STATE_SLOTS[name]].numpy().astype(np.float64)


def test_object_state_slots_every_task():
    for task in ROBOSUITE_TASKS:
        env = RobosuiteEnv(task, cameras=(), seed=0)
        try:
            td = env.reset()
            assert td[keys.OBJECT_STATE].shape == (23,) and td[keys.OBJECT_STATE].dtype == torch.float32, task
            assert env.observation_spec[keys.OBJECT_STATE].shape == (23,)
            raw, obj = env.raw_obs, env.task_plan.obj
            np.testing.assert_allclose(_slot(td, "object_pos"), raw[f"{obj}_pos"], atol=1e-6)
            np.testing.assert_allclose(_slot(td, "object_quat"), raw[f"{obj}_quat"], atol=1e-6)
            np.testing.assert_allclose(_slot(td, "object_to_eef"), raw[f"{obj}_pos"] - raw["robot0_eef_pos"], atol=1e-6)
            np.testing.assert_allclose(_slot(td, "target_to_object"), _slot(td, "target_pos") - _slot(td, "object_pos"),
                                       atol=1e-5)
            assert not bool(td[keys.SUCCESS]), task
        finally:
            env.close()


def test_object_state_slot_meanings():
    # Lift: the target is the cube's start + (0, 0, lift height), fixed while the cube moves
    lift = RobosuiteEnv("Lift", cameras=(), seed=0)
    expert = make_expert(lift, seed=0)
    lift.set_seed(3)
    expert.reset(3)
    td = lift.reset()
    start = lift.raw_obs["cube_pos"].copy()
    np.testing.assert_allclose(_slot(td, "target_pos"), start + np.array([0, 0, 0.10]), atol=1e-6)
    np.testing.assert_array_equal(_slot(td, "second_pos"), np.zeros(3))
    rollout = lift.rollout(60, expert, auto_reset=False, tensordict=td)
    lift.close()
    final = rollout["next"][-1]
    np.testing.assert_allclose(_slot(final, "target_pos"), start + np.array([0, 0, 0.10]), atol=1e-6)
    assert float(_slot(final, "object_pos")[2]) > start[2] + 0.03  # the cube moved, the target did not
    # Stack: the second object is the other cube, the target is on top of it; StackGreenOnRed swaps them
    for task, (obj, other) in {"Stack": ("cubeA", "cubeB"), "StackGreenOnRed": ("cubeB", "cubeA")}.items():
        env = RobosuiteEnv(task, cameras=(), seed=0)
        try:
            td, raw = env.reset(), env.raw_obs
            np.testing.assert_allclose(_slot(td, "object_pos"), raw[f"{obj}_pos"], atol=1e-6)
            np.testing.assert_allclose(_slot(td, "second_pos"), raw[f"{other}_pos"], atol=1e-6)
            np.testing.assert_allclose(_slot(td, "second_quat"), raw[f"{other}_quat"], atol=1e-6)
            target = _slot(td, "target_pos")
            np.testing.assert_allclose(target[:2], raw[f"{other}_pos"][:2], atol=1e-6)
            assert 0.04 < target[2] - raw[f"{other}_pos"][2] < 0.06
        finally:
            env.close()


def test_object_state_raw_layout_and_errors():
    # a wrapper closes the robosuite env it wraps when it is collected: this test has its own
    raw_env = RobosuiteEnv("Lift", cameras=(), seed=0, object_state_layout="raw")
    try:
        check_env_specs(raw_env)
        td = raw_env.reset()
        assert td[keys.OBJECT_STATE].shape == (10,)
        np.testing.assert_array_equal(td[keys.OBJECT_STATE].numpy(), raw_env.raw_obs["object-state"].astype(np.float32))
        with pytest.raises(ValueError, match=r"object_state_layout must be one of \['slots', 'raw'\]"):
            RobosuiteWrapper(raw_env.base_env, object_state_layout="named")
        with pytest.raises(ValueError, match="variations of 'Lift': .*'LiftHigh'"):
            RobosuiteWrapper(raw_env.base_env, task="StackGreenOnRed")
    finally:
        raw_env.close()
    with pytest.raises(ValueError, match=r"object_state_layout must be one of \['slots', 'raw'\], got 'flat'"):
        RobosuiteEnv("Lift", cameras=(), object_state_layout="flat")
    with pytest.raises(ValueError, match="no object-state slot layout.*object_state_layout='raw'"):
        RobosuiteEnv("Door", cameras=())


def test_variation_env_specs():
    env = RobosuiteEnv("LiftHigh", cameras=(), seed=0)
    try:
        check_env_specs(env)
        assert env.task == "LiftHigh" and type(env.base_env).__name__ == "Lift"
        assert env.horizon == 130 and env.language_instruction == "lift the red cube high above the table"
    finally:
        env.close()


def test_robosuite_logs_each_warning_once_and_no_build_chatter():
    import logging

    from torchrl_skills.envs.robosuite import quiet_robosuite_logs

    quiet_robosuite_logs()
    quiet_robosuite_logs()  # idempotent: one filter
    logger = logging.getLogger("robosuite_logs")
    seen = []

    class Grab(logging.Handler):
        def emit(self, record):
            seen.append((record.levelno, record.getMessage()))

    h = Grab()
    logger.addHandler(h)
    try:
        for _ in range(3):
            logger.info("Loading controller configuration from: default_panda.json")
            logger.warning("a test warning seen once")
    finally:
        logger.removeHandler(h)
    assert seen == [(logging.WARNING, "a test warning seen once")]
    assert not logger.propagate, "the root handler would print robosuite's lines a second time"
