"""LIBERO envs in the LIBERO profile (``scripts/with_libero.sh .venv/bin/python -m pytest tests/libero``).

Skipped where LIBERO is not importable (the project's own venv). Costs on a 2-core CPU: an env builds in 12-25 s, a
(hard) reset takes 8-20 s, a step with two 128² cameras about 150-250 ms; the module runs in about 3 minutes.
"""
import gc
import json

import numpy as np
import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.envs.libero import (
    INIT_STATE_INDEX_KEY,
    PROTOCOL,
    libero_available,
    libero_protocol_episodes,
    libero_task_names,
)

if not libero_available():
    pytest.skip("LIBERO is not importable: install the LIBERO profile (scripts/install_libero.sh) and run "
                "`scripts/with_libero.sh .venv/bin/python -m pytest tests/libero`", allow_module_level=True)

from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_skills.data import import_libero  # noqa: E402
from torchrl_skills.envs import make_env  # noqa: E402
from torchrl_skills.evaluation import rollout_episodes  # noqa: E402

LIBERO_90_TASK = libero_task_names("libero_90")[0]
LIBERO_10_TASK = libero_task_names("libero_10")[0]


def _check_specs_and_keys(env, suite, task):
    check_env_specs(env)
    td = env.reset()
    assert td[keys.IMAGE].shape == td[keys.WRIST_IMAGE].shape == (3, 128, 128)
    assert td[keys.IMAGE].dtype == torch.uint8
    assert td[keys.STATE].shape == (9,) and td[keys.STATE].dtype == torch.float32
    assert td[keys.SUCCESS].shape == (1,) and td[keys.SUCCESS].dtype == torch.bool
    from torchrl_skills.envs import get_task

    assert td[keys.LANGUAGE] == get_task(f"libero/{suite}/{task}").language_instruction
    assert env.action_spec.shape == (7,)


# first, before the shared libero_90 env exists: an env that is garbage-collected while another lives frees the
# survivor's GL objects
def test_check_env_specs_libero_10_offline():
    env = make_env(f"libero/libero_10/{LIBERO_10_TASK}")
    try:
        _check_specs_and_keys(env, "libero_10", LIBERO_10_TASK)
        assert len(env.init_states) == 50
    finally:
        env.close()
        del env
        gc.collect()


@pytest.fixture(scope="module")
def env():
    env = make_env(f"libero/libero_90/{LIBERO_90_TASK}")
    yield env
    env.close()


def test_check_env_specs_libero_90_offline(env):
    _check_specs_and_keys(env, "libero_90", LIBERO_90_TASK)
    assert len(env.init_states) == PROTOCOL.init_states


def test_protocol_init_states_settle_steps_and_step_limit(env, monkeypatch):
    assert env.max_episode_steps == PROTOCOL.max_steps == 600  # the real default; shortened below
    assert env.settle_steps == 5
    calls = []
    inner = env._env
    step, set_init_state = inner.step, inner.set_init_state

    def recording_step(action):
        calls.append(("step", np.array(action, copy=True)))
        return step(action)

    def recording_set_init_state(state):
        calls.append(("init", np.array(state, copy=True)))
        return set_init_state(state)

    monkeypatch.setattr(inner, "step", recording_step)
    monkeypatch.setattr(inner, "set_init_state", recording_set_init_state)
    monkeypatch.setattr(env, "max_episode_steps", 3)
    kw = libero_protocol_episodes(2, first=49)  # rollout 49 starts from init state 49, rollout 50 from init state 0
    res = rollout_episodes(env, None, keep_data=True, **kw)

    assert res.length.tolist() == [3, 3] and not res.success.any()
    assert [int(d[INIT_STATE_INDEX_KEY][0]) for d in res.data] == [49, 0]
    assert bool(res.data[0]["next", "truncated"][-1]) and not bool(res.data[0]["next", "truncated"][:-1].any())
    inits = [i for i, (kind, _) in enumerate(calls) if kind == "init"]
    assert len(inits) == 2
    for start, state in zip(inits, (env.init_states[49], env.init_states[0])):
        np.testing.assert_array_equal(calls[start][1], state)
        settle = calls[start + 1:start + 6]
        assert [kind for kind, _ in settle] == ["step"] * 5
        assert all(np.array_equal(a, np.zeros(7)) for _, a in settle)  # LIBERO's / Paper A's np.zeros(7)
    assert [kind for kind, _ in calls] == (["init"] + ["step"] * 8) * 2  # 5 settle + 3 policy steps per rollout


def _write_libero_hdf5(path, frames, states, language):
    """A LIBERO-layout HDF5 (as LIBERO's scripts/create_dataset.py writes it) of one demo, from raw env frames."""
    import h5py

    T = len(states)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps({"language_instruction": language})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["num_demos"] = 1
        data.attrs["total"] = T
        demo = data.create_group("demo_0")
        demo.attrs["num_samples"] = T
        demo["actions"] = np.zeros((T, 7))
        demo["states"] = np.stack(states)
        demo["robot_states"] = np.concatenate([frames["gripper_states"], frames["joint_states"]], -1)
        demo["rewards"] = np.zeros(T, dtype=np.uint8)
        dones = np.zeros(T, dtype=np.uint8)
        dones[-1] = 1
        demo["dones"] = dones
        for name, value in frames.items():
            demo[f"obs/{name}"] = value


def test_env_frames_and_imported_libero_frames_agree(env, tmp_path, monkeypatch):
    """A frame rendered by the env and the same state's frame read from a LIBERO HDF5 file are the same way up."""
    from robosuite import macros

    assert macros.IMAGE_CONVENTION == "opengl"  # what LIBERO's datasets were written with
    inner = env._env
    frames = {n: [] for n in ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states")}
    states = []
    td = env.reset()
    for t in range(2):
        raw = inner.env._get_observations(force_update=True)  # what LIBERO's create_dataset.py stores, raw
        frames["agentview_rgb"].append(raw["agentview_image"])
        frames["eye_in_hand_rgb"].append(raw["robot0_eye_in_hand_image"])
        frames["joint_states"].append(raw["robot0_joint_pos"])
        frames["gripper_states"].append(raw["robot0_gripper_qpos"])
        states.append(inner.get_sim_state())
        td = env.step(td.set("action", torch.tensor([0.5, 0.0, 0.3, 0.0, 0.0, 0.2, 1.0])))["next"]
    path = tmp_path / f"{LIBERO_90_TASK}_demo.hdf5"
    _write_libero_hdf5(path, {k: np.stack(v) for k, v in frames.items()}, states, env.instruction)
    ds = import_libero(path, tmp_path / "ds", extra_keys=())  # default orientation (flip_images=True)

    # the env at the same simulator states (no settle steps: the frame of exactly that state)
    monkeypatch.setattr(env, "init_states", np.stack(states))
    monkeypatch.setattr(env, "settle_steps", 0)
    for t in range(2):
        env.set_seed(t)
        out = env.reset()
        assert int(out[INIT_STATE_INDEX_KEY][0]) == t
        torch.testing.assert_close(out[keys.STATE], ds.td[keys.STATE][t])
        for key in (keys.IMAGE, keys.WRIST_IMAGE):
            live, stored = out[key].float(), ds.td[key][t].float()
            same = (live - stored).abs().mean().item()
            upside_down = (live - stored.flip(-2)).abs().mean().item()
            rotated = (live - stored.flip(-2, -1)).abs().mean().item()  # torchrl's LiberoEnv convention
            # the same state re-rendered after a hard reset (a new render context) differs by 1.5-4.5 / 255 on
            # average; the wrong way up differs by 60-120 / 255 (agentview and wrist camera, measured)
            assert same < 10.0, (key, t, same)
            assert min(upside_down, rotated) > max(40.0, 4 * same), (key, t, same, upside_down, rotated)
    # and the env's frame is upright: LIBERO's raw frame with its rows flipped
    raw = inner.env._get_observations(force_update=True)["agentview_image"]
    live = out[keys.IMAGE].permute(1, 2, 0).numpy().astype(float)
    assert np.abs(live - raw[::-1].astype(float)).mean() < 4.0


def test_robosuite_15_envs_refuse_to_build_in_the_libero_profile():
    from torchrl_skills.envs.robosuite import RobosuiteEnv

    with pytest.raises(ImportError, match=r"needs robosuite 1\.5\.x, but robosuite 1\.4\.0 is imported"):
        RobosuiteEnv("Lift", cameras=())


def test_libero_path_variable_without_the_script():
    """TORCHRL_SKILLS_LIBERO_PATH alone (no PYTHONPATH) makes LIBERO importable, unless robosuite 1.5 came first."""
    import importlib.util
    import os
    import subprocess
    import sys

    path = os.path.dirname(os.path.dirname(importlib.util.find_spec("libero").origin))  # the profile's folder
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(OMP_NUM_THREADS="1", TORCHRL_SKILLS_LIBERO_PATH=path)
    code = ("from torchrl_skills.envs.libero import _require_libero; b = _require_libero(); import robosuite; "
            "print(robosuite.__version__, len(b.get_benchmark_dict()['libero_90']().get_task_names()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "1.4.0 90"
    code = "import robosuite; from torchrl_skills.envs.libero import _require_libero; _require_libero()"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode != 0 and "robosuite 1.5.2 is already imported" in out.stderr, out.stderr[-2000:]
