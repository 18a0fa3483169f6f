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
