import os

import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.modules import R3MEncoder, ResNet18Encoder, load_r3m_state_dict, make_encoder_module
from torchrl_skills.modules.visual import R3M_PREFIX


def _r3m_file(tmp_path, net, extra=True, name="model.pt"):
    sd = {R3M_PREFIX + k: v.clone() for k, v in net.state_dict().items()}
    if extra:  # R3M's language heads, which must be ignored
        sd["module.lang_enc.weight"] = torch.zeros(3)
        sd["module.lang_rew.0.weight"] = torch.zeros(2, 2)
    path = os.path.join(tmp_path, name)
    torch.save({"r3m": sd, "global_step": 7}, path)
    return path


def test_resnet18_shapes_and_normalisation():
    torch.manual_seed(0)
    enc = ResNet18Encoder(latent_dim=32).eval()
    x = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    out = enc(x)
    assert out.shape == (2, 3, 32)
    torch.testing.assert_close(out, enc(x.float() / 255))
    assert enc(x[0, 0]).shape == (32,)
    raw = ResNet18Encoder(latent_dim=None, imagenet_norm=False).eval()
    assert raw(torch.rand(2, 3, 84, 84)).shape == (2, 512)


def test_r3m_loads_self_saved_checkpoint(tmp_path):
    torch.manual_seed(0)
    source = R3MEncoder(resize=None).eval()
    path = _r3m_file(tmp_path, source.convnet)
    torch.manual_seed(1)
    target = R3MEncoder(resize=None).eval()
    x = torch.rand(2, 3, 64, 64)
    assert not torch.allclose(source(x), target(x))
    target.load_checkpoint(path)
    torch.testing.assert_close(source(x), target(x))
    again = R3MEncoder(checkpoint=path, resize=None).eval()
    torch.testing.assert_close(source(x), again(x))
    assert R3MEncoder(checkpoint=path, resize=96, latent_dim=8)(x).shape == (2, 8)


def test_r3m_bare_torchvision_state_dict(tmp_path):
    torch.manual_seed(0)
    net = R3MEncoder(resize=None).convnet
    path = os.path.join(tmp_path, "bare.pt")
    torch.save(net.state_dict(), path)
    sd = load_r3m_state_dict(path)
    assert set(sd) == set(net.state_dict())


def test_r3m_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_r3m_state_dict(os.path.join(tmp_path, "missing.pt"))
    garbage = os.path.join(tmp_path, "garbage.pt")
    with open(garbage, "wb") as f:
        f.write(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not be read"):
        load_r3m_state_dict(garbage)
    # resnet18 weights read as resnet50: key/shape mismatch
    path = _r3m_file(tmp_path, R3MEncoder(resize=None).convnet)
    with pytest.raises(ValueError, match="keys do not match an R3M resnet50"):
        load_r3m_state_dict(path, arch="resnet50")
    # a file missing some convnet keys
    sd = {R3M_PREFIX + k: v for k, v in R3MEncoder(resize=None).convnet.state_dict().items() if not k.startswith("layer4")}
    partial = os.path.join(tmp_path, "partial.pt")
    torch.save({"r3m": sd}, partial)
    with pytest.raises(ValueError, match="missing"):
        load_r3m_state_dict(partial)
    lst = os.path.join(tmp_path, "list.pt")
    torch.save([1, 2], lst)
    with pytest.raises(ValueError, match="expected a dict"):
        load_r3m_state_dict(lst)
    with pytest.raises(ValueError, match="unknown ResNet"):
        R3MEncoder(arch="resnet101")


def test_encoder_module_keys():
    torch.manual_seed(0)
    module = make_encoder_module(ResNet18Encoder(latent_dim=8), in_key=("cam", "rgb"), out_key=("z", "x"))
    td = TensorDict({("cam", "rgb"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8)}, [2])
    assert module(td)["z", "x"].shape == (2, 8)
    default = make_encoder_module(ResNet18Encoder(latent_dim=8))
    assert default.in_keys == [keys.IMAGE] and default.out_keys == [keys.LATENT]
    with pytest.raises(TypeError, match="nn.Module"):
        make_encoder_module(lambda x: x)


def test_make_visual_encoder_kinds(tmp_path):
    from torchrl_skills.modules import FitVidEncoder, make_visual_encoder

    torch.manual_seed(0)
    fit = make_visual_encoder("fitvid", preset="smoke", image_size=84, variational=True)
    assert isinstance(fit, FitVidEncoder) and fit.variational and fit.image_size == 84
    assert make_visual_encoder("resnet18", preset="smoke", latent_dim=12).latent_dim == 12
    path = _r3m_file(tmp_path, R3MEncoder(resize=None).convnet)
    r3m = make_visual_encoder("r3m", checkpoint=path, r3m_resize=None)
    assert r3m.latent_dim == 512
    with pytest.raises(ValueError, match="needs checkpoint"):
        make_visual_encoder("r3m")
    with pytest.raises(ValueError, match="kind="):
        make_visual_encoder("vit")
    with pytest.raises(ValueError, match="only available for kind='fitvid'"):
        make_visual_encoder("resnet18", variational=True)
    with pytest.raises(ValueError, match="preset="):
        make_visual_encoder(preset="huge")


def test_precompute_latents_matches_eval_forward():
    from torchrl_skills.modules import make_visual_encoder, precompute_latents

    torch.manual_seed(0)
    enc = make_visual_encoder("fitvid", preset="smoke")
    images = torch.randint(0, 256, (3, 5, 3, 64, 64), dtype=torch.uint8)
    z = precompute_latents(enc, images, batch_size=4)
    assert enc.training  # mode restored
    enc.eval()
    torch.testing.assert_close(z, enc(images))


def test_r3m_untrusted_pickle_is_refused_unless_trusted(tmp_path):
    import argparse

    net = R3MEncoder(resize=None).convnet
    sd = {R3M_PREFIX + k: v for k, v in net.state_dict().items()}
    path = os.path.join(tmp_path, "pickled.pt")
    # an arbitrary (non-allow-listed) Python object next to the weights
    torch.save({"r3m": sd, "config": argparse.Namespace(lr=1e-4)}, path)
    with pytest.raises(ValueError, match="trusted=True"):
        load_r3m_state_dict(path)
    assert set(load_r3m_state_dict(path, trusted=True)) == set(net.state_dict())
