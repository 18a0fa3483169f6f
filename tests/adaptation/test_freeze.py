import pytest
import torch
from torch import nn

from torchrl_skills.adaptation import freeze, is_frozen, unfreeze


def test_freeze_pins_eval_and_keeps_bn_stats():
    torch.manual_seed(0)
    enc = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.Dropout(0.5))
    policy = nn.ModuleDict({"enc": enc, "head": nn.Linear(4, 2)})
    freeze(enc)
    policy.train()
    assert policy["head"].training and not enc.training and not enc[1].training and not enc[2].training
    stats = enc[1].running_mean.clone()
    x = torch.randn(2, 3, 8, 8, requires_grad=True)
    y = enc(x)
    torch.testing.assert_close(enc[1].running_mean, stats)
    y.sum().backward()
    assert x.grad is not None  # gradients still flow through to the input
    assert all(p.grad is None for p in enc.parameters())
    assert is_frozen(enc) and not is_frozen(policy["head"])


def test_unfreeze_restores_training():
    enc = nn.Sequential(nn.Linear(3, 3), nn.BatchNorm1d(3))
    freeze(enc)
    unfreeze(enc)
    assert enc.training and enc[1].training and not is_frozen(enc)
    assert all(p.requires_grad for p in enc.parameters())
    enc.eval()
    assert not enc[1].training
    enc.train()
    stats = enc[1].running_mean.clone()
    enc(torch.randn(4, 3) + 5)
    assert not torch.allclose(enc[1].running_mean, stats)


def test_errors():
    with pytest.raises(TypeError, match="nn.Module"):
        freeze("encoder")
    with pytest.raises(TypeError, match="nn.Module"):
        unfreeze(3)


def test_frozen_module_pickles_and_deep_copies():
    import copy
    import pickle

    enc = nn.Sequential(nn.Linear(3, 3), nn.BatchNorm1d(3))
    freeze(enc)
    for clone in (copy.deepcopy(enc), pickle.loads(pickle.dumps(enc))):
        nn.Sequential(clone).train()
        assert not clone.training and not clone[1].training and is_frozen(clone)
        # the clone's pinned train() acts on the clone, not on the original
        unfreeze(clone)
        assert clone.training and is_frozen(enc)
