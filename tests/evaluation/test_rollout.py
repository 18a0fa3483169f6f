import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import ToyVLAEnv

from torchrl_skills.evaluation.rollout import frames_to_uint8_hwc, rollout_episodes, write_gif, write_png_strip


def _oracle(td):
    td["action"] = td["observation", "state"][..., 2:4]
    return td


def _still(td):
    td["action"] = torch.full(td["observation", "state"][..., 2:4].shape, 0.9)
    return td


def test_oracle_succeeds_and_still_policy_fails():
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=3)
    good = rollout_episodes(env, _oracle, 4, max_steps=12, seed=0)
    assert good.success.tolist() == [True] * 4
    assert good.length.tolist() == [3] * 4
    # targets lie in [-0.5, 0.5] and the tolerance is 0.25, so 0.9 never hits: full-length failures
    bad = rollout_episodes(env, _still, 2, max_steps=7, seed=0)
    assert bad.success.tolist() == [False, False]
    assert bad.length.tolist() == [7, 7]
    assert bad.success_rate == 0.0 and bad.as_dict()["num_episodes"] == 2


def test_batched_env_and_frames(tmp_path):
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2, batch_size=[2], from_pixels=True, render_size=16)
    res = rollout_episodes(env, _oracle, 3, max_steps=10, seed=1, record_key="pixels", keep_data=True)
    assert res.success.shape == (3,) and res.success.all()
    assert len(res.frames) == 3 and res.frames[0].shape == (2, 16, 16, 3) and res.frames[0].dtype == np.uint8
    assert res.data[0].shape == (2,)
    gif = write_gif(res.frames[0], tmp_path / "a.gif")
    png = write_png_strip(res.frames[0], tmp_path / "a.png", num=2)
    import imageio.v2 as imageio

    assert imageio.imread(png).shape == (16, 32, 3)
    assert gif.stat().st_size > 0


def test_tensordict_module_policy_is_restored_to_train():
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2)
    net = torch.nn.Linear(4, 2)
    policy = TensorDictModule(net, in_keys=[("observation", "state")], out_keys=["action"])
    policy.train()
    res = rollout_episodes(env, policy, 1, max_steps=3, seed=0)
    assert policy.training
    assert res.length.item() <= 3


def test_frames_conversion_and_errors():
    f = frames_to_uint8_hwc(torch.full((2, 1, 4, 4), 0.5))
    assert f.shape == (2, 4, 4, 3) and int(f[0, 0, 0, 0]) == 128
    with pytest.raises(ValueError, match="frames must be"):
        frames_to_uint8_hwc(torch.zeros(4, 4, 3))
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2)
    with pytest.raises(ValueError, match="num_episodes"):
        rollout_episodes(env, _oracle, 0)
    with pytest.raises(ValueError, match="max_steps"):
        rollout_episodes(env, _oracle, 1, max_steps=0)


@pytest.mark.parametrize("suite", ["robosuite", "metaworld"])
def test_step_loop_runs_the_same_episodes_as_env_rollout(suite):
    """loop="step" (the cheaper hand loop) and loop="rollout" (env.rollout): episode for episode the same data."""
    from torchrl_skills.envs import make_env, make_expert
    from torchrl_skills.envs.shifts import NoisyPolicy

    task = "robosuite/Lift" if suite == "robosuite" else "metaworld/reach-v3"
    out = {}
    for loop in ("step", "rollout"):
        env = make_env(task, cameras=(), seed=0, horizon=30, terminate_on_success=True)
        try:
            policy = NoisyPolicy(make_expert(env, seed=0), 0.3, seed=1)
            policy.reset(1)
            out[loop] = rollout_episodes(env, policy, 3, max_steps=30, seed=5, keep_data=True, loop=loop)
        finally:
            env.close()
    a, b = out["step"], out["rollout"]
    assert a.success.tolist() == b.success.tolist() and a.length.tolist() == b.length.tolist()
    for x, y in zip(a.data, b.data):
        assert set(x.keys(True, True)) == set(y.keys(True, True))
        for key in x.keys(True, True):
            if isinstance(x.get(key), torch.Tensor):
                torch.testing.assert_close(x.get(key), y.get(key), msg=f"{suite} {key}")


def test_step_loop_equals_env_rollout_for_a_recurrent_policy_with_transforms():
    """The hand loop's step_mdp (which shares the instruction string instead of cloning it) moves the same entries as
    env.rollout's for a TransformedEnv with InitTracker + an LSTM primer: the recurrent state is carried step to step."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.envs import InitTracker, TransformedEnv
    from torchrl.modules import LSTMModule

    from torchrl_skills.envs import make_env

    torch.manual_seed(0)
    lstm = LSTMModule(input_size=9, hidden_size=8, in_key=("observation", "state"), out_key="features")
    head = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(8, 7), torch.nn.Tanh()), ["features"], ["action"])
    policy = TensorDictSequential(lstm, head)
    out = {}
    for loop in ("step", "rollout"):
        env = TransformedEnv(make_env("robosuite/Lift", cameras=(), seed=0, horizon=15), InitTracker())
        env.append_transform(lstm.make_tensordict_primer())
        try:
            out[loop] = rollout_episodes(env, policy, 2, max_steps=15, seed=3, keep_data=True, loop=loop)
        finally:
            env.close()
    a, b = out["step"], out["rollout"]
    assert a.length.tolist() == b.length.tolist() == [15, 15]
    for x, y in zip(a.data, b.data):
        assert set(x.keys(True, True)) == set(y.keys(True, True))
        for key in x.keys(True, True):
            if isinstance(x.get(key), torch.Tensor):
                torch.testing.assert_close(x.get(key), y.get(key), msg=str(key))
        assert x.get(("next", "recurrent_state_h")).abs().sum() > 0


@pytest.mark.parametrize("suite", ["robosuite", "metaworld"])
def test_step_loop_steps_our_wrappers_directly_with_the_same_results(suite, monkeypatch):
    """Our wrappers are stepped through ``env._step`` (no ``EnvBase.step``); a TransformedEnv and run_type_checks keep
    ``env.step``. The kept entries (rewards -> returns, done, success) equal env.rollout's, episode for episode."""
    from torchrl.envs import TransformedEnv

    from torchrl_skills.envs import make_env, make_expert
    from torchrl_skills.evaluation import rollout as rollout_mod
    from torchrl_skills.envs.shifts import NoisyPolicy

    task = "robosuite/Lift" if suite == "robosuite" else "metaworld/reach-v3"
    dense = {"env_kwargs": {"reward_shaping": True}} if suite == "robosuite" else {}  # returns that can differ
    out = {}
    for loop in ("step", "rollout"):
        env = make_env(task, cameras=(), seed=0, horizon=25, terminate_on_success=True, **dense)
        try:
            assert rollout_mod._direct_step(env) == env._step
            assert rollout_mod._direct_step(TransformedEnv(env)) is None
            calls = []
            step = env.step
            monkeypatch.setattr(env, "step", lambda td: calls.append(1) or step(td), raising=False)
            policy = NoisyPolicy(make_expert(env, seed=0), 0.3, seed=1)
            policy.reset(1)
            out[loop] = rollout_episodes(env, policy, 3, max_steps=25, seed=5, loop=loop)
            if loop == "step":
                assert not calls  # stepped through env._step
                env.run_type_checks = True
                assert rollout_mod._direct_step(env) is None
        finally:
            env.close()
    a, b = out["step"], out["rollout"]
    assert a.success.tolist() == b.success.tolist() and a.length.tolist() == b.length.tolist()
    torch.testing.assert_close(a.returns, b.returns)
    assert a.returns.abs().sum() > 0
