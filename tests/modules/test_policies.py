import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import IndependentNormal, TanhNormal

from torchrl_skills import keys
from torchrl_skills.modules import FITVID_PRESETS, POLICY_PRESETS, FitVidEncoder, GaussianMLP, make_gaussian_policy


def _td(n=4):
    return TensorDict(
        {keys.IMAGE: torch.randint(0, 256, (n, 3, 64, 64), dtype=torch.uint8), keys.STATE: torch.randn(n, 9),
         keys.OBJECT_STATE: torch.randn(n, 10)},
        [n],
    )


def test_gaussian_mlp_layers_and_concat():
    torch.manual_seed(0)
    head = GaussianMLP(25, 7, num_cells=POLICY_PRESETS["paper"])
    linears = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [2048] * 4 + [14]
    small = GaussianMLP(5, 2, num_cells=(8,))
    a, b = torch.randn(3, 2), torch.randn(3, 3)
    loc, scale = small(a, b)
    loc2, _ = small(torch.cat([a, b], -1))
    torch.testing.assert_close(loc, loc2)
    with pytest.raises(ValueError, match="in_features=5"):
        small(torch.randn(3, 4))


def test_policy_with_encoder_deterministic_is_mean():
    torch.manual_seed(0)
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"]).eval()
    actor = make_gaussian_policy(GaussianMLP(16 + 9, 7, num_cells=(32,)), encoder=enc)
    td = _td()
    with set_interaction_type(InteractionType.DETERMINISTIC):
        out = actor(td.clone())
    torch.testing.assert_close(out[keys.ACTION], out["loc"])
    assert out[keys.LATENT].shape == (4, 16)
    dist = actor.get_dist(td.clone())
    assert isinstance(dist, IndependentNormal)
    assert dist.log_prob(out[keys.ACTION]).shape == (4,)
    with set_interaction_type(InteractionType.RANDOM):
        sampled = actor(td.clone())[keys.ACTION]
    assert not torch.allclose(sampled, out["loc"])


def test_state_policy_and_tanh_and_nested_keys():
    torch.manual_seed(0)
    actor = make_gaussian_policy(
        GaussianMLP(19, 4, num_cells=(16,)), obs_keys=[keys.OBJECT_STATE, keys.STATE], distribution="tanh_normal",
        action_key=("agent", "act"), loc_key=("agent", "loc"), scale_key=("agent", "scale"),
    )
    out = actor(_td())
    assert out["agent", "act"].shape == (4, 4)
    assert out["agent", "act"].abs().max() <= 1
    assert isinstance(actor.get_dist(_td()), TanhNormal)
    assert keys.IMAGE not in actor.in_keys


def test_policy_errors():
    head = GaussianMLP(25, 7, num_cells=(8,))
    with pytest.raises(ValueError, match="distribution="):
        make_gaussian_policy(head, distribution="beta")
    with pytest.raises(ValueError, match="not among obs_keys"):
        make_gaussian_policy(head, encoder=FitVidEncoder(**FITVID_PRESETS["smoke"]), obs_keys=[keys.STATE])
    with pytest.raises(ValueError, match="must be positive"):
        GaussianMLP(0, 3)
