import pytest
import torch
from torch import nn

from torchrl_skills.modules import FITVID_PRESETS, FitVidDecoder, FitVidEncoder

SMOKE = FITVID_PRESETS["smoke"]


@pytest.mark.parametrize("size", [64, 84])
def test_decoder_mirrors_encoder(size):
    torch.manual_seed(0)
    enc = FitVidEncoder(**SMOKE, image_size=size)
    dec = FitVidDecoder(**SMOKE, image_size=size)
    out = dec(enc(torch.rand(2, 4, 3, size, size)))
    assert out.shape == (2, 4, 3, size, size)
    assert (out >= 0).all() and (out <= 1).all()
    # no skip connections: the decoder only ever sees the latent
    assert dec.fc.in_features == SMOKE["latent_dim"]


def test_condition_changes_output_and_gets_gradient():
    torch.manual_seed(0)
    dec = FitVidDecoder(**SMOKE, cond_dim=6).eval()
    z = torch.randn(2, 16)
    c = torch.randn(2, 6, requires_grad=True)
    a, b = dec(z, c), dec(z, c + 1)
    assert not torch.allclose(a, b)
    a.sum().backward()
    assert c.grad is not None and c.grad.abs().sum() > 0


def test_decoder_errors():
    dec = FitVidDecoder(**SMOKE)
    with pytest.raises(ValueError, match="expects latents"):
        dec(torch.randn(2, 5))
    with pytest.raises(ValueError, match="cond_dim=0 got a condition"):
        dec(torch.randn(2, 16), torch.randn(2, 3))
    with pytest.raises(ValueError, match="needs a condition"):
        FitVidDecoder(**SMOKE, cond_dim=3)(torch.randn(2, 16))
    with pytest.raises(ValueError, match="cond_dim must be"):
        FitVidDecoder(**SMOKE, cond_dim=-1)
