import pytest
import torch
from torch import nn

from torchrl_skills.modules import FITVID_PRESETS, FitVidBlock, FitVidEncoder, SqueezeExcite, to_float_image
from torchrl_skills.modules.fitvid import fitvid_stage_sizes

SMOKE = FITVID_PRESETS["smoke"]


def test_block_structure_and_residual():
    torch.manual_seed(0)
    block = FitVidBlock(16)
    kinds = [type(m) for m in block.children()]
    assert kinds == [nn.BatchNorm2d, nn.Conv2d, nn.BatchNorm2d, nn.Conv2d, SqueezeExcite]
    assert block.se.fc1.out_features == 1  # 16 // 16
    # zero the last conv: SE(0) = 0 so the block is the identity (residual inside the block)
    nn.init.zeros_(block.conv2.weight)
    nn.init.zeros_(block.conv2.bias)
    x = torch.randn(2, 16, 8, 8)
    torch.testing.assert_close(block(x), x)


def test_squeeze_excite_direct():
    torch.manual_seed(0)
    se = SqueezeExcite(32, reduction=16)
    x = torch.randn(2, 32, 4, 4)
    w = torch.sigmoid(se.fc2(torch.nn.functional.silu(se.fc1(x.mean((2, 3))))))
    torch.testing.assert_close(se(x), x * w[:, :, None, None])


@pytest.mark.parametrize("size", [64, 84])
def test_encoder_shapes_and_stride(size):
    torch.manual_seed(0)
    enc = FitVidEncoder(image_size=size, widths=(8, 16, 16, 32), blocks_per_stage=1, latent_dim=24)
    strides = [m.stride for m in enc.modules() if isinstance(m, nn.Conv2d) and m.stride != (1, 1)]
    assert strides == [(2, 2)] * 4
    assert enc.stage_sizes == fitvid_stage_sizes(size, 4)
    out = enc(torch.rand(2, 3, 3, size, size))
    assert out.shape == (2, 3, 24)
    with pytest.raises(ValueError, match="has no posterior scale head"):
        enc.posterior(torch.rand(1, 3, size, size))


def test_uint8_and_float_give_same_latent():
    torch.manual_seed(0)
    enc = FitVidEncoder(**SMOKE).eval()
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    torch.testing.assert_close(enc(x), enc(x.float() / 255))
    assert to_float_image(x).max() <= 1.0


def test_posterior_mean_is_forward_and_grads():
    torch.manual_seed(0)
    enc = FitVidEncoder(**SMOKE, variational=True).eval()
    x = torch.rand(3, 3, 64, 64)
    loc, scale = enc.posterior(x)
    torch.testing.assert_close(loc, enc(x))
    assert (scale > 0).all()
    (loc.sum() + scale.sum()).backward()
    assert all(p.grad is not None for p in enc.parameters())


def test_encoder_errors():
    with pytest.raises(ValueError, match="too small"):
        FitVidEncoder(image_size=8, widths=(4, 4, 4, 4))
    with pytest.raises(ValueError, match="widths must be"):
        FitVidEncoder(widths=())
    enc = FitVidEncoder(**SMOKE)
    with pytest.raises(ValueError, match="built for images"):
        enc(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match="one image"):
        enc(torch.rand(64, 64))
    with pytest.raises(TypeError, match="dtype"):
        enc(torch.zeros(2, 3, 64, 64, dtype=torch.int32))


def test_unbatched_image_gives_unbatched_latent():
    torch.manual_seed(0)
    enc = FitVidEncoder(**SMOKE).eval()
    x = torch.rand(2, 3, 64, 64)
    z = enc(x[0])
    assert z.shape == (16,)
    torch.testing.assert_close(z, enc(x)[0])
