import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import step_mdp
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.modules.bc import BC_DIST, bc_primers, make_bc_actor
from torchrl_skills.modules.encoders import ObservationEncoder, SmallConvEncoder


def _actor(**kw):
    torch.manual_seed(0)
    enc = ObservationEncoder(state_dim=5, object_state_dim=3, num_tasks=4, task_embed_dim=2)
    return make_bc_actor(enc, hidden_size=8, n_components=2, head_hidden=(8,), **kw)


def _episodes(B=2, T=6, action_dim=7):
    g = torch.Generator().manual_seed(1)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict(
        {
            keys.STATE: torch.randn(B, T, 5, generator=g),
            keys.OBJECT_STATE: torch.randn(B, T, 3, generator=g),
            keys.TASK_ID: torch.tensor([1, 3]).view(B, 1, 1).expand(B, T, 1).clone(),
            keys.IS_INIT: is_init,
            keys.ACTION: torch.cat([torch.rand(B, T, action_dim - 1, generator=g) * 2 - 1, torch.ones(B, T, 1)], -1),
        },
        batch_size=[B, T],
    )


def test_sequence_and_step_modes_agree():
    """Acting step by step (carrying the LSTM state) gives the same distribution as the whole-sequence pass."""
    actor = _actor()
    td = _episodes()
    with set_recurrent_mode(True):
        seq = actor.get_dist(td.clone()).log_prob(td[keys.ACTION])
    step_lp = []
    cur = td[:, 0].clone()
    for t in range(td.shape[1]):
        cur.update(td[:, t].exclude(keys.ACTION))
        dist = actor.get_dist(cur)
        step_lp.append(dist.log_prob(td[:, t][keys.ACTION]))
        cur = actor(cur)
        cur = step_mdp(cur, keep_other=True)
    assert torch.allclose(seq, torch.stack(step_lp, 1), atol=1e-5)


def test_output_keys_shapes_and_deterministic_action():
    actor = _actor()
    td = actor(_episodes()[:, 0])
    assert td[keys.ACTION].shape == (2, 7)
    assert set(td[keys.ACTION][:, -1].tolist()) <= {-1.0, 1.0}
    assert td[BC_DIST["loc"]].shape == (2, 2, 6)
    assert ("next", "recurrent_state", "bc_h") in td.keys(True)


def test_no_gripper_and_camera_encoder():
    torch.manual_seed(0)
    enc = ObservationEncoder([SmallConvEncoder(out_dim=4, channels=(4, 4))], image_keys=[keys.IMAGE], state_dim=5)
    actor = make_bc_actor(enc, action_dim=2, gripper=False, hidden_size=8, n_components=1, head_hidden=())
    td = TensorDict({keys.IMAGE: torch.zeros(2, 3, 3, 16, 16, dtype=torch.uint8), keys.STATE: torch.zeros(2, 3, 5),
                     keys.IS_INIT: torch.zeros(2, 3, 1, dtype=torch.bool)}, [2, 3])
    with set_recurrent_mode(True):
        assert actor.get_dist(td).log_prob(torch.zeros(2, 3, 2)).shape == (2, 3)


def test_errors_and_primers():
    with pytest.raises(ValueError, match="no feature_dim"):
        make_bc_actor(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="leaves no continuous dims"):
        make_bc_actor(ObservationEncoder(state_dim=2), action_dim=1)
    names = [type(t).__name__ for t in bc_primers(_actor())]
    assert names == ["InitTracker", "TensorDictPrimer"]


def test_config_like_skill_model_and_min_scale():
    from torchrl_skills.modules.bc import BCModelConfig, make_bc_model
    from torchrl_skills.testing.nets import tiny_skill_config

    cfg = BCModelConfig.like(tiny_skill_config(action_min_scale=0.05), head_hidden=(8,))
    assert cfg.image_keys == (keys.IMAGE,) and cfg.num_tasks == 3 and cfg.min_scale == 0.05 and cfg.lstm_hidden == 16
    actor = make_bc_model(BCModelConfig(image_keys=(), state_dim=5, lstm_hidden=8, head_hidden=(), min_scale=0.5))
    td = TensorDict({keys.STATE: torch.zeros(2, 5), keys.IS_INIT: torch.ones(2, 1, dtype=torch.bool)}, [2])
    assert (actor(td)[BC_DIST["scale"]] >= 0.5).all()
    with pytest.raises(ValueError, match="min_scale must be > 0"):
        BCModelConfig(min_scale=0.0)
    with pytest.raises(ValueError, match="camera must be"):
        BCModelConfig(camera="vit")
