import pytest
import torch
from tensordict import TensorDict
from torch.distributions import Normal, kl_divergence

from torchrl_skills import keys
from torchrl_skills.modules import FITVID_PRESETS, FitVidDecoder, FitVidEncoder
from torchrl_skills.objectives import BetaVAELoss
from torchrl_skills.objectives.beta_vae import gaussian_kl_standard_normal

P = FITVID_PRESETS["smoke"]


def _nets(seed=0):
    torch.manual_seed(seed)
    return FitVidEncoder(**P, variational=True), FitVidDecoder(**P)


def test_kl_closed_form():
    torch.manual_seed(0)
    loc, scale = torch.randn(5, 7), torch.rand(5, 7) + 0.1
    expected = kl_divergence(Normal(loc, scale), Normal(0.0, 1.0)).sum(-1)
    torch.testing.assert_close(gaussian_kl_standard_normal(loc, scale), expected)


@pytest.mark.parametrize("reconstruction", ["mean", "sum"])
def test_loss_equals_direct_computation_with_mask(reconstruction):
    enc, dec = _nets()
    images = torch.randint(0, 256, (2, 4, 3, 64, 64), dtype=torch.uint8)
    mask = torch.tensor([[True, True, True, False], [True, False, False, False]])
    td = TensorDict({keys.IMAGE: images, keys.MASK: mask.unsqueeze(-1)}, [2, 4])
    loss = BetaVAELoss(enc, dec, beta=0.5, reconstruction=reconstruction)
    torch.manual_seed(3)
    out = loss(td)
    # direct: only the 4 valid frames, in row-major order
    frames = torch.stack([images[b, t] for b in range(2) for t in range(4) if mask[b, t]]).float() / 255
    torch.manual_seed(3)
    loc, scale = enc.posterior(frames)
    z = loc + scale * torch.randn_like(scale)
    err = (dec(z) - frames).pow(2).flatten(1)
    recon = err.mean(1) if reconstruction == "mean" else err.sum(1)
    kl = kl_divergence(Normal(loc, scale), Normal(0.0, 1.0)).sum(-1)
    torch.testing.assert_close(out["loss_reconstruction"], recon.mean())
    torch.testing.assert_close(out["loss_kl"], 0.5 * kl.mean())
    torch.testing.assert_close(out["kl"], kl.mean())
    assert not out["kl"].requires_grad and not out["mse"].requires_grad


def test_gradients_reach_encoder_and_decoder_and_set_keys():
    enc, dec = _nets()
    loss = BetaVAELoss(enc, dec).set_keys(image=("pix", "cam0"), mask=("m", "valid"))
    td = TensorDict({("pix", "cam0"): torch.rand(6, 3, 64, 64), ("m", "valid"): torch.ones(6, dtype=torch.bool)}, [6])
    out = loss(td)
    (out["loss_reconstruction"] + out["loss_kl"]).backward()
    assert all(p.grad is not None for p in enc.parameters())
    assert all(p.grad is not None for p in dec.parameters())
    assert loss.in_keys == [("pix", "cam0"), ("m", "valid")]


def test_training_reduces_reconstruction_error():
    torch.manual_seed(0)
    enc, dec = FitVidEncoder(**P, image_size=16, variational=True), FitVidDecoder(**P, image_size=16)
    colours = torch.rand(8, 3, 1, 1).expand(8, 3, 16, 16)
    td = TensorDict({keys.IMAGE: colours.contiguous()}, [8])
    loss = BetaVAELoss(enc, dec)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    mses = []
    for _ in range(25):
        out = loss(td)
        mses.append(out["mse"].item())
        opt.zero_grad()
        (out["loss_reconstruction"] + out["loss_kl"]).backward()
        opt.step()
    assert sum(mses[-3:]) / 3 < 0.6 * mses[0]


def test_errors():
    enc, dec = _nets()
    with pytest.raises(TypeError, match="variational=True"):
        BetaVAELoss(FitVidEncoder(**P), dec)
    with pytest.raises(ValueError, match="beta must be"):
        BetaVAELoss(enc, dec, beta=-1)
    with pytest.raises(ValueError, match="reconstruction="):
        BetaVAELoss(enc, dec, reconstruction="l1")
    loss = BetaVAELoss(enc, dec)
    with pytest.raises(KeyError, match="set_keys"):
        loss(TensorDict({"x": torch.zeros(2)}, [2]))
    td = TensorDict({keys.IMAGE: torch.rand(2, 3, 64, 64), keys.MASK: torch.zeros(2, dtype=torch.bool)}, [2])
    with pytest.raises(ValueError, match="no valid frame"):
        loss(td)
