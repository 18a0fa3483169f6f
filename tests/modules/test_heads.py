import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, set_interaction_type

from torchrl_skills.modules.heads import GMMGripperDistribution, GMMGripperHead


def _params(batch=(3,), M=4, A=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(*batch, M, generator=g)
    loc = torch.randn(*batch, M, A, generator=g)
    scale = torch.rand(*batch, M, A, generator=g) + 0.2
    grip = torch.randn(*batch, 2, generator=g)
    return logits, loc, scale, grip


def test_log_prob_matches_direct_formula():
    logits, loc, scale, grip = _params()
    d = GMMGripperDistribution(logits, loc, scale, grip)
    action = torch.cat([torch.randn(3, 6), torch.tensor([[1.0], [-1.0], [1.0]])], -1)
    got = d.log_prob(action)
    for b in range(3):
        w = torch.softmax(logits[b], -1)
        dens = 0.0
        for m in range(4):
            p = 1.0
            for j in range(6):
                s, mu, x = scale[b, m, j].item(), loc[b, m, j].item(), action[b, j].item()
                p *= math.exp(-0.5 * ((x - mu) / s) ** 2) / (s * math.sqrt(2 * math.pi))
            dens += w[m].item() * p
        cls = 1 if action[b, 6] > 0 else 0
        expected = math.log(dens) + torch.log_softmax(grip[b], -1)[cls].item()
        assert got[b].item() == pytest.approx(expected, rel=1e-4, abs=1e-4)


def test_log_prob_broadcasts_over_a_skill_dim():
    logits, loc, scale, grip = _params(batch=(2, 5))
    d = GMMGripperDistribution(logits, loc, scale, grip)
    action = torch.randn(2, 1, 7)
    lp = d.log_prob(action)
    assert lp.shape == (2, 5)
    assert torch.allclose(lp[:, 3], GMMGripperDistribution(logits[:, 3], loc[:, 3], scale[:, 3], grip[:, 3]).log_prob(action[:, 0]))


def test_deterministic_sample_is_mean_of_best_component_and_gripper_argmax():
    logits, loc, scale, grip = _params()
    d = GMMGripperDistribution(logits, loc, scale, grip)
    det = d.deterministic_sample
    best = logits.argmax(-1)
    for b in range(3):
        assert torch.equal(det[b, :6], loc[b, best[b]])
        assert det[b, 6].item() == (1.0 if grip[b, 1] > grip[b, 0] else -1.0)
    assert torch.equal(d.mode, det)


def test_sample_gripper_in_plus_minus_one_and_shapes():
    d = GMMGripperDistribution(*_params())
    s = d.sample((5,))
    assert s.shape == (5, 3, 7)
    assert set(s[..., 6].unique().tolist()) <= {-1.0, 1.0}
    no_grip = GMMGripperDistribution(*_params()[:3])
    assert no_grip.sample().shape == (3, 6) and no_grip.event_shape == (6,)


def test_shape_errors():
    logits, loc, scale, grip = _params()
    with pytest.raises(ValueError, match="loc and scale"):
        GMMGripperDistribution(logits, loc, scale[..., :3], grip)
    with pytest.raises(ValueError, match="gripper_logits"):
        GMMGripperDistribution(logits, loc, scale, grip[..., :1])
    with pytest.raises(ValueError, match="n_components"):
        GMMGripperHead(4, n_components=0)


def test_head_with_probabilistic_module_modes():
    torch.manual_seed(0)
    head = GMMGripperHead(5, arm_dim=6, n_components=3, hidden=(8,), min_scale=1e-3)
    logits, loc, scale, grip = head(torch.randn(4, 5))
    assert (scale > 1e-3).all()
    td = TensorDict({"logits": logits, "loc": loc, "scale": scale, "gripper_logits": grip}, [4])
    mod = ProbabilisticTensorDictModule(
        in_keys=["logits", "loc", "scale", "gripper_logits"], out_keys=["action"],
        distribution_class=GMMGripperDistribution, default_interaction_type=InteractionType.DETERMINISTIC,
    )
    det = mod(td.clone())["action"]
    assert torch.equal(det, GMMGripperDistribution(logits, loc, scale, grip).deterministic_sample)
    with set_interaction_type(InteractionType.RANDOM):
        rnd = mod(td.clone())["action"]
    assert rnd.shape == (4, 7) and not torch.equal(rnd[:, :6], det[:, :6])
