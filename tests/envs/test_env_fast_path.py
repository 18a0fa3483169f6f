"""The optimised reset / step outputs of RobosuiteEnv and MetaWorldEnv against references built independently.

Each env's simulator calls are recorded (``base_env.step`` / ``reset`` wrapped on the instance), and every output
entry is rebuilt from the recorded raw observation with the documented layout, written out here with literal
slices (not the wrappers' helpers): for a few steps, across a reset (horizon reached), with ``task_id`` set.
Also: ``check_env_specs`` (robosuite state-only and with one small camera, MetaWorld), torchrl's own type
checks (``run_type_checks=True`` takes torchrl's full post-processing path), outputs on the env's device and
no tensor shared between two steps' outputs.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_skills import keys
from torchrl_skills.envs.metaworld import MetaWorldEnv
from torchrl_skills.envs.robosuite import RobosuiteEnv

HORIZON = 4


class _Recorder:
    """Wraps ``env.step`` / ``env.reset`` of a simulator instance and keeps what they returned."""

    def __init__(self, sim):
        self.calls: list[tuple[str, object]] = []
        step, reset = sim.step, sim.reset

        def rec_step(action):
            out = step(action)
            self.calls.append(("step", out))
            return out

        def rec_reset(*args, **kwargs):
            out = reset(*args, **kwargs)
            self.calls.append(("reset", out))
            return out

        sim.step, sim.reset = rec_step, rec_reset

    def last(self, kind: str):
        assert self.calls and self.calls[-1][0] == kind, [c[0] for c in self.calls[-3:]]
        return self.calls[-1][1]


def _actions(n: int, dim: int) -> torch.Tensor:
    return torch.rand(n, dim, generator=torch.Generator().manual_seed(0)) * 2 - 1


def _assert_entry(td, key, expected, dtype):
    value = td.get(key)
    assert value.dtype == dtype, (key, value.dtype)
    expected = torch.as_tensor(np.asarray(expected)).to(dtype)
    assert value.shape == expected.shape, (key, value.shape, expected.shape)
    assert torch.equal(value, expected), (key, value, expected)


def _assert_flags(td, *, reward, success, terminated, truncated):
    _assert_entry(td, keys.SUCCESS, [success], torch.bool)
    _assert_entry(td, keys.TERMINATED, [terminated], torch.bool)
    _assert_entry(td, keys.TRUNCATED, [truncated], torch.bool)
    _assert_entry(td, keys.DONE, [terminated or truncated], torch.bool)
    if reward is not None:
        _assert_entry(td, keys.REWARD, np.array([reward], dtype=np.float32), torch.float32)


def _assert_spec_and_device(env, td, *, step: bool):
    spec = env.full_observation_spec.clone()
    if step:
        spec.update(env.full_reward_spec)
    spec.update(env.full_done_spec)
    assert td.device == env.device
    for key in spec.keys(True, True):
        if key == keys.LANGUAGE:
            assert td[key] == env.language_instruction
            continue
        assert spec[key].is_in(td.get(key)), key
    leaves = lambda d: {str(k) for k in d.keys(True, True)} - {keys.LANGUAGE}  # noqa: E731
    assert leaves(td) == leaves(spec) and keys.LANGUAGE in td.keys()


# ---------------------------------------------------------------------------------------------- robosuite
def _robosuite_reference(env, raw):
    """(state, object_state) from a raw robosuite obs: the module doc's layout, written out independently."""
    state = np.concatenate([np.atleast_1d(raw[k]) for k in env.proprio_keys]).astype(np.float32)
    plan = env.task_plan
    pos = np.asarray(raw[f"{plan.obj}_pos"], dtype=np.float64)
    target = np.asarray(plan.place_target(env.base_env, raw), dtype=np.float64)
    obj = np.zeros(23)
    obj[0:3], obj[3:7] = pos, raw[f"{plan.obj}_quat"]
    obj[7:10] = pos - np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
    obj[10:13], obj[13:16] = target, target - pos
    if plan.second_obj is not None:
        obj[16:19], obj[19:23] = raw[f"{plan.second_obj}_pos"], raw[f"{plan.second_obj}_quat"]
    return state, obj.astype(np.float32)


def _check_robosuite_obs(env, td, raw, task_id):
    state, obj = _robosuite_reference(env, raw)
    _assert_entry(td, keys.STATE, state, torch.float32)
    _assert_entry(td, keys.OBJECT_STATE, obj, torch.float32)
    assert td[keys.LANGUAGE] == env.language_instruction
    if task_id is None:
        assert keys.TASK_ID not in td.keys()
    else:
        _assert_entry(td, keys.TASK_ID, [task_id], torch.int64)


@pytest.mark.parametrize("task, task_id", [("Lift", None), ("Stack", 5)])
def test_robosuite_outputs_match_raw_observations(task, task_id):
    env = RobosuiteEnv(task, cameras=(), horizon=HORIZON, seed=0, task_id=task_id)
    try:
        rec = _Recorder(env.base_env)
        td = env.reset()
        raw = rec.last("reset")
        assert env.raw_obs is raw
        _check_robosuite_obs(env, td, raw, task_id)
        _assert_flags(td, reward=None, success=env.task_plan.check_success(env.base_env, raw), terminated=False,
                      truncated=False)
        _assert_spec_and_device(env, td, step=False)
        previous = None
        for t, action in enumerate(_actions(2 * HORIZON + 1, 7)):
            stepped = env.step(td.set(keys.ACTION, action))
            obs, reward, _, _ = rec.last("step")
            assert env.raw_obs is obs
            nxt = stepped["next"]
            _check_robosuite_obs(env, nxt, obs, task_id)
            truncated = (t + 1) % HORIZON == 0
            _assert_flags(nxt, reward=reward, success=env.task_plan.check_success(env.base_env, obs),
                          terminated=False, truncated=truncated)
            _assert_spec_and_device(env, nxt, step=True)
            td = env.maybe_reset(step_mdp(stepped))
            if truncated:  # maybe_reset reset the env: td holds the reset output
                raw = rec.last("reset")
                _check_robosuite_obs(env, td, raw, task_id)
                _assert_flags(td, reward=None, success=env.task_plan.check_success(env.base_env, raw),
                              terminated=False, truncated=False)
            if previous is not None:  # no tensor shared between two steps' outputs
                ptrs = {v.data_ptr() for v in previous.values(True, True) if isinstance(v, torch.Tensor)}
                assert not ptrs & {v.data_ptr() for v in nxt.values(True, True) if isinstance(v, torch.Tensor)}
            previous = nxt
        assert sum(kind == "reset" for kind, _ in rec.calls) == 3  # the first reset + 2 at the horizon
    finally:
        env.close()


def test_robosuite_terminate_on_success_flags():
    # LiftHigh's own success check is exercised by the expert tests; here the flags follow a success
    env = RobosuiteEnv("Lift", cameras=(), horizon=50, seed=0, terminate_on_success=True)
    try:
        td = env.reset()
        env.task_plan.success = lambda base_env, raw: True  # force the plan's success
        nxt = env.step(td.set(keys.ACTION, torch.zeros(7)))["next"]
        _assert_flags(nxt, reward=None, success=True, terminated=True, truncated=False)
    finally:
        env.close()


def test_robosuite_run_type_checks_path():
    env = RobosuiteEnv("Lift", cameras=(), horizon=HORIZON, seed=0)
    try:
        env.run_type_checks = True  # torchrl's full _step_proc_data (reshapes, done completion, type checks)
        data = env.rollout(HORIZON + 2, break_when_any_done=False)
        assert data["next", keys.DONE].sum() == 1 and data["next", keys.REWARD].shape == (HORIZON + 2, 1)
        env.run_type_checks = False
        td = env.reset()
        fast = env.step(td.set(keys.ACTION, torch.zeros(7)))["next"]
        assert sorted(map(str, fast.keys(True, True))) == sorted(map(str, data["next"][0].keys(True, True)))
    finally:
        env.close()


def test_robosuite_check_env_specs_state_only():
    env = RobosuiteEnv("Lift", cameras=(), seed=0, task_id=1)
    try:
        check_env_specs(env)
        hand = env.reset()
        for _ in range(3):  # the hand loop the benchmarks time: env.step + step_mdp
            hand = step_mdp(env.step(env.rand_action(hand)))
        assert hand[keys.STATE].shape == (9,) and hand.device == env.device
    finally:
        env.close()


def test_robosuite_check_env_specs_one_camera():
    env = RobosuiteEnv("Lift", cameras=("agentview",), image_size=16, seed=0)
    try:
        check_env_specs(env)
        td = env.rand_step(env.reset())["next"]
        assert td[keys.IMAGE].shape == (3, 16, 16) and td[keys.IMAGE].dtype == torch.uint8
        # the frame is the raw robosuite one, flipped upright and made CHW
        raw = env.raw_obs["agentview_image"]
        assert torch.equal(td[keys.IMAGE], torch.from_numpy(np.ascontiguousarray(raw[::-1].transpose(2, 0, 1))))
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------- MetaWorld
def _metaworld_reference(env, obs, *, previous: bool, goal_observable: bool):
    goal = np.asarray(env.base_env._get_pos_goal(), dtype=np.float64) if goal_observable else np.zeros(3)
    obs = np.asarray(obs, dtype=np.float64)
    if previous:
        state = np.concatenate([obs[0:4], obs[18:22]])
        obj = np.concatenate([obs[4:18], obs[22:36], goal])
    else:
        state, obj = obs[0:4], np.concatenate([obs[4:18], goal])
    return state.astype(np.float32), obj.astype(np.float32)


@pytest.mark.parametrize(
    "previous, goal_observable, task_id", [(False, True, None), (True, False, 2)], ids=["default", "prev-nogoal-tid"]
)
def test_metaworld_outputs_match_raw_observations(previous, goal_observable, task_id):
    env = MetaWorldEnv("reach-v3", cameras=(), horizon=HORIZON, seed=0, task_id=task_id,
                       include_previous_frame=previous, goal_observable=goal_observable)
    try:
        rec = _Recorder(env.base_env)
        ref = lambda obs: _metaworld_reference(env, obs, previous=previous, goal_observable=goal_observable)  # noqa: E731

        def check_obs(td, obs):
            state, obj = ref(obs)
            _assert_entry(td, keys.STATE, state, torch.float32)
            _assert_entry(td, keys.OBJECT_STATE, obj, torch.float32)
            assert td[keys.LANGUAGE] == env.language_instruction
            if task_id is None:
                assert keys.TASK_ID not in td.keys()
            else:
                _assert_entry(td, keys.TASK_ID, [task_id], torch.int64)

        td = env.reset()
        check_obs(td, rec.last("reset")[0])
        _assert_flags(td, reward=None, success=False, terminated=False, truncated=False)
        _assert_spec_and_device(env, td, step=False)
        for t, action in enumerate(_actions(2 * HORIZON + 1, 4)):
            stepped = env.step(td.set(keys.ACTION, action))
            obs, reward, _, _, info = rec.last("step")
            np.testing.assert_array_equal(env.raw_obs[:36], obs[:36])
            truncated = (t + 1) % HORIZON == 0
            nxt = stepped["next"]
            check_obs(nxt, obs)
            _assert_flags(nxt, reward=reward, success=bool(info["success"]), terminated=False, truncated=truncated)
            _assert_spec_and_device(env, nxt, step=True)
            td = env.maybe_reset(step_mdp(stepped))
            if truncated:  # maybe_reset reset the env (a new variation): td holds the reset output
                check_obs(td, rec.last("reset")[0])
                _assert_flags(td, reward=None, success=False, terminated=False, truncated=False)
        assert sum(kind == "reset" for kind, _ in rec.calls) == 3

    finally:
        env.close()


def test_metaworld_check_env_specs():
    env = MetaWorldEnv("pick-place-v3", cameras=(), seed=0, task_id=0)
    try:
        check_env_specs(env)
        env.run_type_checks = True
        env.rollout(3)
    finally:
        env.close()


def test_unchecked_tensordict_is_what_new_unsafe_builds():
    from tensordict import NonTensorData, TensorDict

    from torchrl_skills.envs._common import UNCHECKED_TD_DIRECT, _unchecked_td, step_output

    # this tensordict version's layout is the one the direct path writes (else it falls back to _new_unsafe)
    assert UNCHECKED_TD_DIRECT
    cpu = torch.device("cpu")
    data = {"a": torch.zeros(3), "b": NonTensorData("text", batch_size=[])}
    ours, ref = _unchecked_td(dict(data), cpu), TensorDict._new_unsafe(dict(data), batch_size=torch.Size([]), device=cpu)
    assert type(ours) is TensorDict and ours.__dict__.keys() == ref.__dict__.keys()
    assert list(ours.keys()) == list(ref.keys()) and ours.batch_size == ref.batch_size and ours.device == ref.device
    assert all(ours._tensordict[k] is ref._tensordict[k] for k in data)
    ours.set("c", torch.ones(2))  # an ordinary, writable TensorDict
    ours.lock_()
    with pytest.raises(RuntimeError):
        ours.set("d", torch.ones(1))
    out = step_output({"state": torch.zeros(2)}, {"success": torch.zeros(1, dtype=torch.bool)}, [], "cpu")
    assert out.device == cpu and out["observation"].device == cpu and out["observation", "state"].shape == (2,)


def test_action_array_detaches_and_raises_as_numpy_does():
    from torchrl_skills.envs._common import action_array

    t = torch.arange(4, dtype=torch.float32)
    assert np.shares_memory(action_array(t), t.numpy())
    g = t.clone().requires_grad_(True)
    np.testing.assert_array_equal(action_array(g), t.numpy())
    with pytest.raises(TypeError):
        action_array(torch.zeros(2, dtype=torch.bfloat16))


def _check_lean_step_mdp(env, steps: int, flat: bool, before_step=None) -> None:
    """Step ``env`` and compare the evaluation loop's lean step_mdp with ``env._step_mdp`` after every step: same keys
    in the same order, same values; ``flat``: whether its dict-level path is the one that runs."""
    from torchrl_skills.evaluation.rollout import _lean_step_mdp

    try:
        lean = _lean_step_mdp(env)
        td = env.reset()
        for action in _actions(steps, env.action_spec.shape[-1]):
            td.set(keys.ACTION, action)
            if before_step is not None:
                before_step(td)
            td = env.step(td)
            ours, ref = lean(td), env._step_mdp(td)
            assert (lean.flat_step(td, td["next"]) is not None) == flat
            assert list(ours.keys(True, True)) == list(ref.keys(True, True))
            assert list(ours["observation"].keys()) == list(ref["observation"].keys())
            assert (ours == ref).all()
            assert ours[keys.LANGUAGE] == ref[keys.LANGUAGE] == env.language_instruction
            assert ours["observation"] is not td["observation"]  # a new sub-tensordict, as torchrl's
            td = ours
    finally:
        env.close()


@pytest.mark.parametrize("suite", ["metaworld", "robosuite"])
def test_evaluation_step_mdp_equals_torchrl(suite):
    """The evaluation loop's lean step_mdp (its dict-level path) gives what env._step_mdp gives: same keys in the same
    order, same values, for a few steps (the instruction shared with the step's output instead of cloned)."""
    if suite == "metaworld":
        env = MetaWorldEnv("pick-place-v3", cameras=(), seed=0, task_id=1)
    else:
        env = RobosuiteEnv("Lift", cameras=(), seed=0)
    _check_lean_step_mdp(env, 3, flat=True)


def test_evaluation_step_mdp_general_path_for_a_nested_entry():
    """A root entry the dict-level path does not take (a sub-tensordict nested in "observation", e.g. written by a
    policy) goes through torchrl's own path: the result is still what env._step_mdp gives."""
    from tensordict import TensorDict

    def nested(td):
        td.set(("observation", "policy_cache"), TensorDict({"h": torch.ones(2)}, []))

    _check_lean_step_mdp(MetaWorldEnv("reach-v3", cameras=(), seed=0), 2, flat=False, before_step=nested)
