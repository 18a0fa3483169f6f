"""MetaWorldEnv / MetaWorldWrapper: specs, layout, orientation, seeding, variations, shifts, lifetime, errors."""
from __future__ import annotations

import gc
import os
import pickle
import subprocess
import sys
import textwrap
from functools import partial

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_skills import keys  # noqa: E402
from torchrl_skills.envs.metaworld import (  # noqa: E402
    METAWORLD_SPLITS,
    MetaWorldEnv,
    MetaWorldWrapper,
    metaworld_env_names,
    metaworld_task_specs,
)
from torchrl_skills.envs.shifts import CameraOrbit, ColorRandomizer  # noqa: E402

TASK = "pick-place-v3"


@pytest.fixture(scope="module")
def env():
    e = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), seed=0)
    yield e
    e.close()


def _resets(e, n=3):
    return [e.reset()[keys.OBJECT_STATE].clone() for _ in range(n)]


# ------------------------------------------------------------------------------------------ specs
def test_check_env_specs_pixels(env):
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.IMAGE].shape == (3, 64, 64) and td[keys.IMAGE].dtype == torch.uint8
    assert td[keys.WRIST_IMAGE].shape == (3, 64, 64)  # gripperPOV is the wrist camera, as robosuite's eye_in_hand
    assert td[keys.IMAGE].float().std() > 10  # a real frame, not a blank one
    assert env.action_spec.shape == (4,)
    assert torch.equal(env.action_spec.space.low, -torch.ones(4))
    assert torch.equal(env.action_spec.space.high, torch.ones(4))


def test_check_env_specs_state_only_previous_frame_task_id():
    e = MetaWorldEnv(TASK, cameras=(), include_previous_frame=True, task_id=3, seed=0)
    check_env_specs(e, seed=0)
    td = e.rollout(2)
    assert td[keys.STATE].shape == (2, 8) and td[keys.OBJECT_STATE].shape == (2, 31)
    assert td[keys.TASK_ID].tolist() == [[3], [3]] and td[keys.TASK_ID].dtype == torch.int64
    assert keys.IMAGE not in td.keys(True)
    # the two halves together are exactly MetaWorld's 39 numbers
    raw = e.raw_obs
    last = td[-1]["next"]
    np.testing.assert_allclose(last[keys.STATE].numpy(), np.r_[raw[0:4], raw[18:22]], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(last[keys.OBJECT_STATE].numpy(), np.r_[raw[4:18], raw[22:36], raw[36:39]], rtol=1e-6, atol=1e-7)
    e.close()


def test_check_env_specs_with_transforms():
    transforms = pytest.importorskip("torchrl_skills.envs.transforms")
    from torchrl.envs import TransformedEnv

    e = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), seed=0)
    proprio = (keys.OBSERVATION, "proprio")
    t = TransformedEnv(
        e,
        transforms.make_transforms(
            image_keys=[keys.IMAGE, keys.WRIST_IMAGE],
            image_size=64,
            random_shift=4,
            state_keys=[keys.STATE, keys.OBJECT_STATE],
            out_key=proprio,
            seed=0,
        ),
    )
    check_env_specs(t, seed=0)
    td = t.reset()
    assert td[keys.IMAGE].dtype == torch.float32 and td[keys.IMAGE].shape == (3, 64, 64)
    assert td[proprio].shape == (21,)
    assert t.raw_obs.shape == (39,)  # expert attributes reach through the TransformedEnv
    t.close()


def test_layout_and_schema(env):
    td = env.reset()
    raw = env.raw_obs
    assert raw.shape == (39,)
    np.testing.assert_allclose(td[keys.STATE].numpy(), raw[0:4], rtol=1e-6)
    np.testing.assert_allclose(td[keys.OBJECT_STATE][:14].numpy(), raw[4:18], rtol=1e-6)
    np.testing.assert_allclose(td[keys.OBJECT_STATE][14:].numpy(), env.base_env._get_pos_goal(), rtol=1e-6)
    np.testing.assert_allclose(raw[0:3], env.base_env.get_endeff_pos(), rtol=1e-6)
    assert 0.0 <= float(td[keys.STATE][3]) <= 1.0
    assert td[keys.LANGUAGE] == env.language_instruction == "pick the puck and place it at the goal"
    assert td[keys.SUCCESS].dtype == torch.bool and not td[keys.SUCCESS].item()
    out = env.rand_step(td)
    assert out["next", keys.REWARD].dtype == torch.float32 and out["next", keys.REWARD].shape == (1,)
    assert env.task is not None and env.task.env_name == TASK


def test_image_keys_mapping():
    e = MetaWorldEnv(TASK, cameras=("gripperPOV", "corner2", "topview"), image_keys={"topview": "pixels"})
    td = e.reset()
    assert td[keys.IMAGE].shape == (3, 64, 64) and td[keys.WRIST_IMAGE].shape == (3, 64, 64)
    assert td["pixels"].shape == (3, 64, 64)
    assert not torch.equal(td[keys.IMAGE], td[keys.WRIST_IMAGE])
    e.close()
    e = MetaWorldEnv(TASK, cameras=("corner",), image_size=(48, 80))
    assert e.reset()[keys.IMAGE].shape == (3, 48, 80)
    e.close()


# ------------------------------------------------------------------------------------ orientation
@pytest.mark.parametrize("camera", ["corner", "corner4", "behindGripper"])
def test_frames_are_upright(camera):
    """Lift the puck: it must move *up* in the frame; move it to the camera's right: it must move right.

    A vertically flipped or 180-degree rotated frame reverses the first, a mirrored one the second.
    """
    import mujoco

    e = MetaWorldEnv(TASK, cameras=(camera,), image_size=96, seed=0)
    e.reset()
    mw = e.base_env
    model, data = mw.model, mw.data
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
    model.geom_matid[gid] = -1
    p0 = mw._get_pos_objects()[:3].copy()

    def centroid(pos):
        mw._set_obj_xyz(pos)
        frames = []
        for rgba in ((1, 0, 1, 1), (0, 1, 0, 1)):  # the puck's pixels are the ones that change colour
            model.geom_rgba[gid] = rgba
            frames.append(e.render_camera(camera).astype(int))
        rows, cols = np.nonzero(np.abs(frames[0] - frames[1]).sum(-1) > 60)
        assert rows.size >= 3, f"puck not visible from {camera}"
        return rows.mean(), cols.mean()

    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    forward = -data.cam_xmat[cid].reshape(3, 3)[:, 2]
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    r0, c0 = centroid(p0)
    r_up, _ = centroid(p0 + np.array([0.0, 0.0, 0.15]))
    _, c_right = centroid(p0 + 0.08 * right)
    assert r_up < r0 - 3, (camera, r0, r_up)
    assert c_right > c0 + 2, (camera, c0, c_right)
    e.close()


# ---------------------------------------------------------------------------- seeding / variation
def test_seeding_reproduces_resets():
    a = MetaWorldEnv(TASK, cameras=(), seed=3)
    b = MetaWorldEnv(TASK, cameras=(), seed=3)
    c = MetaWorldEnv(TASK, cameras=(), seed=4)
    ra, rb, rc = _resets(a, 4), _resets(b, 4), _resets(c, 4)
    assert all(torch.equal(x, y) for x, y in zip(ra, rb))
    assert not all(torch.equal(x, y) for x, y in zip(ra, rc))
    a.set_seed(3)
    assert all(torch.equal(x, y) for x, y in zip(_resets(a, 4), ra))
    # the same actions then give the same trajectory
    a.set_seed(5)
    b.set_seed(5)
    torch.manual_seed(0)
    ta = a.rollout(5, break_when_any_done=False)
    torch.manual_seed(0)
    tb = b.rollout(5, break_when_any_done=False)
    assert torch.equal(ta["next", keys.OBJECT_STATE], tb["next", keys.OBJECT_STATE])
    for e in (a, b, c):
        e.close()


def test_new_variation_per_episode():
    e = MetaWorldEnv(TASK, cameras=(), seed=0)
    goals, objs, tasks = set(), set(), set()
    for _ in range(5):
        td = e.reset()
        goals.add(tuple(np.round(td[keys.OBJECT_STATE][14:].tolist(), 5)))
        objs.add(tuple(np.round(td[keys.OBJECT_STATE][:3].tolist(), 5)))
        tasks.add(e.task.data)
    assert len(goals) >= 3 and len(objs) >= 3 and len(tasks) >= 3
    assert len(e.tasks) == 50 and all(t.env_name == TASK for t in e.tasks)
    e.close()


def test_variations_are_metaworlds_own():
    """The per-episode variations are exactly MetaWorld's MT1 tasks (and the ML ones the same, goal hidden)."""
    import metaworld

    from torchrl_skills.envs.metaworld import _make_variations

    mt1 = metaworld.MT1(TASK, seed=0).train_tasks
    assert [t.data for t in _make_variations(TASK, False, 0)] == [t.data for t in mt1]
    hidden = [pickle.loads(t.data) for t in _make_variations(TASK, True, 0)]
    assert all(h["partially_observable"] for h in hidden)
    assert all(np.array_equal(h["rand_vec"], pickle.loads(t.data)["rand_vec"]) for h, t in zip(hidden, mt1))


def test_goal_observable_on_off():
    hidden = MetaWorldEnv("drawer-open-v3", split="ML10-test", cameras=(), goal_observable=False, seed=0)
    shown = MetaWorldEnv("drawer-open-v3", split="ML10-test", cameras=(), goal_observable=True, seed=0)
    th, ts = hidden.reset(), shown.reset()
    goal = hidden.base_env._get_pos_goal()
    assert np.abs(goal).sum() > 0
    assert torch.count_nonzero(th[keys.OBJECT_STATE][-3:]) == 0
    np.testing.assert_allclose(ts[keys.OBJECT_STATE][-3:].numpy(), goal, rtol=1e-6)
    # raw_obs is privileged: the true goal whatever goal_observable says; MetaWorld itself hides it (ML split)
    np.testing.assert_allclose(hidden.raw_obs[-3:], goal)
    assert hidden.base_env._partially_observable
    step = hidden.rand_step(th)
    assert torch.count_nonzero(step["next", keys.OBJECT_STATE][-3:]) == 0
    np.testing.assert_allclose(hidden.raw_obs[-3:], hidden.base_env._get_pos_goal())
    hidden.close()
    shown.close()


# ------------------------------------------------------------------------------- done semantics
def test_horizon_truncates():
    e = MetaWorldEnv(TASK, cameras=(), horizon=5, seed=0)
    td = e.rollout(10)
    assert td.shape == (5,)
    assert td["next", keys.TRUNCATED][:, 0].tolist() == [False] * 4 + [True]
    assert td["next", keys.DONE][-1].item() and not td["next", keys.TERMINATED].any()
    e.close()


@pytest.mark.filterwarnings("ignore:Constant")  # MetaWorld's policies warn about their own gains
@pytest.mark.parametrize("task,split", [(TASK, "MT50"), ("drawer-open-v3", "ML10-test")])
def test_scripted_policy_succeeds_and_terminates(task, split):
    from metaworld.policies import ENV_POLICY_MAP

    e = MetaWorldEnv(task, split=split, cameras=(), goal_observable=False, terminate_on_success=True, seed=0)
    policy = ENV_POLICY_MAP[task]()
    for _ in range(2):
        td = e.reset()
        for _ in range(e.horizon):
            td[keys.ACTION] = torch.as_tensor(policy.get_action(e.raw_obs), dtype=torch.float32)
            td = e.step(td)
            if td["next", keys.DONE].item():
                break
            td = td["next"]
        assert td["next", keys.SUCCESS].item() and td["next", keys.TERMINATED].item()
        assert not td["next", keys.TRUNCATED].item()
    e.close()


# ------------------------------------------------------------------------------------------ shifts
def test_camera_shift_moves_the_image_deterministically():
    orbit = CameraOrbit(camera="corner", yaw=(10.0, 20.0), pitch=(-5.0, 5.0))
    plain = MetaWorldEnv(TASK, cameras=("corner",), seed=0)
    a = MetaWorldEnv(TASK, cameras=("corner",), camera_shift=orbit, seed=0)
    b = MetaWorldEnv(TASK, cameras=("corner",), camera_shift=CameraOrbit("corner", (10.0, 20.0), (-5.0, 5.0)), seed=0)
    p, ia, ib = plain.reset()[keys.IMAGE], a.reset()[keys.IMAGE], b.reset()[keys.IMAGE]
    assert torch.equal(ia, ib)
    assert (ia.float() - p.float()).abs().mean() > 5
    ia2 = a.reset()[keys.IMAGE]
    assert not torch.equal(ia, ia2)  # a new pose each episode
    for e in (plain, a, b):
        e.close()


def test_color_shift_recolours_deterministically():
    plain = MetaWorldEnv(TASK, cameras=("corner",), seed=0)
    a = MetaWorldEnv(TASK, cameras=("corner",), color_shift=ColorRandomizer(bodies=["obj", "tablelink"]), seed=0)
    b = MetaWorldEnv(TASK, cameras=("corner",), color_shift=ColorRandomizer(bodies=["obj", "tablelink"]), seed=0)
    p, ia, ib = plain.reset()[keys.IMAGE], a.reset()[keys.IMAGE], b.reset()[keys.IMAGE]
    assert torch.equal(ia, ib)
    assert (ia.float() - p.float()).abs().mean() > 2
    # state is untouched by a visual shift
    assert torch.equal(plain.reset()[keys.OBJECT_STATE], a.reset()[keys.OBJECT_STATE])
    for e in (plain, a, b):
        e.close()


# ---------------------------------------------------------------------------------------- lifetime
def test_two_envs_render_independently_and_survive_close():
    def frame(e):
        return torch.from_numpy(e.render_camera("corner")).permute(2, 0, 1)

    first = MetaWorldEnv(TASK, cameras=("corner",), seed=0)
    ref = first.reset()[keys.IMAGE].clone()
    second = MetaWorldEnv(TASK, cameras=("corner",), seed=1)
    other = second.reset()[keys.IMAGE].clone()
    assert not torch.equal(ref, other)  # a different variation: the frames can tell the envs apart
    assert torch.equal(frame(first), ref)
    assert torch.equal(frame(second), other)
    second.close()
    del second
    gc.collect()
    assert torch.equal(frame(first), ref)
    third = MetaWorldEnv(TASK, cameras=("corner",), seed=2)
    third.reset()
    del third  # garbage-collected without close()
    gc.collect()
    assert torch.equal(frame(first), ref)
    first.close()


def test_interpreter_exits_cleanly_with_live_envs():
    code = textwrap.dedent(
        """
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as GOAL_OBSERVABLE
        from torchrl_skills.envs.metaworld import MetaWorldWrapper
        a = MetaWorldWrapper(GOAL_OBSERVABLE["reach-v3-goal-observable"](seed=0), cameras=("corner",))
        b = MetaWorldWrapper(GOAL_OBSERVABLE["reach-v3-goal-observable"](seed=1), cameras=("corner2",))
        assert a.language_instruction == "reach the goal position"
        a.rollout(2); b.rollout(2)
        a.close()
        print("ok")
        """
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.pop("DISPLAY", None)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")
    for bad in ("EGL", "Exception ignored", "Traceback"):
        assert bad not in proc.stderr, proc.stderr[-2000:]


# ----------------------------------------------------------------------------- wrapper / pickling
def test_wrapper_around_live_env():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from torchrl_skills.envs.metaworld import _make_variations

    variations = _make_variations(TASK, False, 0)
    raw = ALL_V3_ENVIRONMENTS[TASK]()
    with pytest.raises(ValueError, match="no task set"):
        MetaWorldWrapper(raw, cameras=())
    e = MetaWorldWrapper(raw, tasks=variations, cameras=("corner3",), seed=0)
    check_env_specs(e, seed=0)
    assert e.base_env is raw and e.language_instruction == "pick the puck and place it at the goal"
    e.close()
    with pytest.raises(ValueError, match="variations of"):
        MetaWorldWrapper(ALL_V3_ENVIRONMENTS["reach-v3"](), tasks=variations, cameras=())
    with pytest.raises(TypeError, match="SawyerXYZEnv"):
        MetaWorldWrapper(object(), cameras=())


def test_factory_pickles():
    factory = pickle.loads(pickle.dumps(partial(MetaWorldEnv, TASK, cameras=(), camera_shift=None, seed=7)))
    a, b = factory(), MetaWorldEnv(TASK, cameras=(), seed=7)
    assert torch.equal(a.reset()[keys.OBJECT_STATE], b.reset()[keys.OBJECT_STATE])
    a.close()
    b.close()


@pytest.mark.slow
def test_parallel_env_spawn():
    from torchrl.envs import ParallelEnv

    penv = ParallelEnv(2, partial(MetaWorldEnv, TASK, cameras=("corner",), seed=0), mp_start_method="spawn")
    td = penv.rollout(3)
    assert td[keys.IMAGE].shape == (2, 3, 3, 64, 64)
    assert td[keys.IMAGE].float().std() > 10
    penv.close()


# ------------------------------------------------------------------------------------------ errors
def test_bad_inputs_list_valid_names():
    with pytest.raises(ValueError, match="valid v3 tasks:.*pick-place-v3"):
        MetaWorldEnv("pick-plaice-v3")
    with pytest.raises(ValueError, match="expected one of.*ML10-train"):
        MetaWorldEnv(TASK, split="ML11")
    with pytest.raises(ValueError, match="not in split 'ML10-test'.*drawer-open-v3"):
        MetaWorldEnv(TASK, split="ML10-test")
    with pytest.raises(ValueError, match="valid cameras:.*corner2"):
        MetaWorldEnv(TASK, cameras=("front",))
    with pytest.raises(ValueError, match="render_quality"):
        MetaWorldEnv(TASK, render_quality="ultra")
    with pytest.raises(ValueError, match="image_size"):
        MetaWorldEnv(TASK, image_size=(64,))
    with pytest.raises(ValueError, match="image_keys"):
        MetaWorldEnv(TASK, cameras=("corner",), image_keys={"topview": keys.WRIST_IMAGE})


# ----------------------------------------------------------------------------------------- registry
def test_task_specs_and_splits():
    specs = {s.env_name: s for s in metaworld_task_specs()}
    assert len(specs) == 50 and len(metaworld_env_names("MT50")) == 50
    assert len(metaworld_env_names("ML45-train")) == 45 and len(metaworld_env_names("MT10")) == 10
    s = specs["drawer-open-v3"]
    assert s.name == "metaworld/drawer-open-v3" and s.suite == "metaworld" and s.horizon == 500
    assert {"test", "ML10-test", "ML45-train", "MT10", "MT50"} == set(s.splits)
    assert "ML10-train" in specs["reach-v3"].splits and "train" in specs["reach-v3"].splits
    assert set(specs["bin-picking-v3"].splits) == {"ML45-test", "MT50"}
    assert all(set(sp.splits) - {"train", "test"} <= set(METAWORLD_SPLITS) for sp in specs.values())
    assert len({sp.language_instruction for sp in specs.values()}) == 50
    assert specs["pick-place-v3"].objects == ("obj",)
    from torchrl_skills.envs.registry import make_env

    e = make_env("metaworld/pick-place-v3", cameras=(), seed=0)
    assert e.language_instruction == specs["pick-place-v3"].language_instruction
    e.close()
