import pytest
import torch
from tensordict import TensorDict
from torch.distributions import Normal

from torchrl_skills import keys
from torchrl_skills.modules import FITVID_PRESETS, FitVidEncoder, GaussianMLP, make_gaussian_policy
from torchrl_skills.objectives import GaussianBCLoss


def _data(B=3, T=4, A=4):
    torch.manual_seed(0)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 2:] = False
    return TensorDict({keys.STATE: torch.randn(B, T, 9), keys.ACTION: torch.rand(B, T, A) * 2 - 1,
                       keys.MASK: mask.unsqueeze(-1)}, [B, T])


def test_nll_and_mse_equal_direct_computation():
    torch.manual_seed(0)
    head = GaussianMLP(9, 4, num_cells=(16,))
    actor = make_gaussian_policy(head, obs_keys=[keys.STATE])
    td = _data()
    out = GaussianBCLoss(actor)(td)
    loc, scale = head(td[keys.STATE])
    mask = td[keys.MASK].squeeze(-1)
    nll = -Normal(loc, scale).log_prob(td[keys.ACTION]).sum(-1)
    torch.testing.assert_close(out["loss_bc"], nll[mask].mean())
    torch.testing.assert_close(out["action_mse"], (loc - td[keys.ACTION]).pow(2).mean(-1)[mask].mean())
    out_mse = GaussianBCLoss(actor, loss_function="mse")(td)
    torch.testing.assert_close(out_mse["loss_bc"], (loc - td[keys.ACTION]).pow(2).sum(-1)[mask].mean())
    assert not out["action_mse"].requires_grad


def test_padded_steps_do_not_matter():
    torch.manual_seed(0)
    actor = make_gaussian_policy(GaussianMLP(9, 4, num_cells=(16,)), obs_keys=[keys.STATE])
    td = _data()
    loss = GaussianBCLoss(actor)
    a = loss(td)["loss_bc"]
    td2 = td.clone()
    td2[keys.ACTION][1, 2:] = 1e6
    assert torch.isclose(a, loss(td2)["loss_bc"])


def test_tanh_normal_finite_at_bounds_and_set_keys():
    torch.manual_seed(0)
    actor = make_gaussian_policy(GaussianMLP(9, 2, num_cells=(8,)), obs_keys=[keys.STATE], distribution="tanh_normal",
                                 action_key=("agent", "action"))
    loss = GaussianBCLoss(actor).set_keys(action=("expert", "action"), mask=("c", "valid"))
    td = TensorDict({keys.STATE: torch.randn(5, 9), ("expert", "action"): torch.tensor([[1.0, -1.0]] * 5)}, [5])
    out = loss(td)
    assert torch.isfinite(out["loss_bc"])


def test_gradient_reaches_encoder_through_actor():
    torch.manual_seed(0)
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"])
    actor = make_gaussian_policy(GaussianMLP(16 + 9, 4, num_cells=(16,)), encoder=enc)
    td = TensorDict({keys.IMAGE: torch.rand(4, 3, 64, 64), keys.STATE: torch.randn(4, 9),
                     keys.ACTION: torch.rand(4, 4)}, [4])
    GaussianBCLoss(actor)(td)["loss_bc"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.fc_loc.parameters())


def test_errors():
    actor = make_gaussian_policy(GaussianMLP(9, 4, num_cells=(8,)), obs_keys=[keys.STATE])
    with pytest.raises(ValueError, match="loss_function="):
        GaussianBCLoss(actor, loss_function="l1")
    with pytest.raises(TypeError, match="get_dist"):
        GaussianBCLoss(torch.nn.Linear(2, 2))
    with pytest.raises(KeyError, match="expert action"):
        GaussianBCLoss(actor)(TensorDict({keys.STATE: torch.randn(2, 9)}, [2]))
    with pytest.raises(ValueError, match="do not match"):
        GaussianBCLoss(actor)(TensorDict({keys.STATE: torch.randn(2, 9), keys.ACTION: torch.randn(2, 3)}, [2]))
