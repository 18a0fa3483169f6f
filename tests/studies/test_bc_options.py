"""The three BC options the study adds to Paper B (which describes none of them), each shown to do its job.

* ``standardize``: the head's inputs are standardised with the training demos' statistics;
* ``batchnorm_eval``: the encoder's batch norms keep their pretraining statistics while it is finetuned;
* ``warmup_fraction``: the finetuning phase's rates rise linearly, so the first steps move the encoder less.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_skills import keys
from torchrl_skills.studies import StandardizedHead, train_bc_policy


class BNEncoder(nn.Module):
    latent_dim = 4

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3)
        self.bn = nn.BatchNorm2d(4)
        self.pool = nn.AdaptiveAvgPool2d(1)

    def forward(self, image):
        return self.pool(self.bn(self.conv(image.float()))).flatten(-3)


def _steps(n, seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.IMAGE: torch.randn(n, 3, 8, 8, generator=g) * 3 + 2,
                       keys.STATE: torch.randn(n, 2, generator=g) * 10 + 5,
                       keys.ACTION: torch.rand(n, 2, generator=g) * 2 - 1}, [n])


def _encoder():
    torch.manual_seed(0)
    enc = BNEncoder()
    with torch.no_grad():  # "pretraining" statistics, far from those of the demo batches
        enc.bn.running_mean.fill_(-3.0)
        enc.bn.running_var.fill_(9.0)
    return enc


def test_standardize_uses_the_training_inputs_statistics():
    train, val = _steps(64, 0), _steps(16, 1)
    enc = _encoder()
    out = train_bc_policy("frozen", train, val, encoder=enc, hidden=(8,), steps=2, batch_size=8, seed=0)
    head = out["head"]
    assert isinstance(head, StandardizedHead)
    enc.eval()
    with torch.no_grad():
        x = torch.cat([enc(train[keys.IMAGE]), train[keys.STATE]], -1)
    torch.testing.assert_close(head.mean, x.mean(0))
    torch.testing.assert_close(head.std, x.std(0))
    plain = train_bc_policy("frozen", train, val, encoder=enc, hidden=(8,), steps=2, batch_size=8, seed=0,
                            standardize=False)["head"]
    assert not isinstance(plain, StandardizedHead)


@pytest.mark.parametrize("batchnorm_eval", [True, False])
def test_batchnorm_eval_keeps_pretraining_statistics(batchnorm_eval):
    enc = _encoder()
    ft = train_bc_policy("finetune", _steps(64, 0), _steps(16, 1), encoder=enc, hidden=(8,), steps=2, batch_size=8,
                         num_checkpoints=1, seed=0, batchnorm_eval=batchnorm_eval)["encoder"]
    kept = torch.equal(ft.bn.running_mean, enc.bn.running_mean) and torch.equal(ft.bn.running_var, enc.bn.running_var)
    assert kept == batchnorm_eval
    assert not torch.equal(ft.conv.weight, enc.conv.weight), "the encoder is finetuned either way"


def test_warmup_moves_the_encoder_less_at_first():
    enc = _encoder()
    moved = {}
    for frac in (0.0, 1.0):
        ft = train_bc_policy("finetune", _steps(64, 0), _steps(16, 1), encoder=enc, hidden=(8,), steps=4,
                             batch_size=8, num_checkpoints=1, seed=0, warmup_fraction=frac)["encoder"]
        moved[frac] = float((ft.conv.weight - enc.conv.weight).detach().abs().max())
    lr = 1e-4
    # Adam moves a weight by at most about lr per step: 4 full steps without warm-up, 1/4 + 2/4 + 3/4 + 1 with it
    assert moved[1.0] <= 2.5 * lr * 1.05
    assert moved[1.0] < 0.8 * moved[0.0]


def test_a_feature_constant_in_training_is_only_centred():
    """robosuite Lift: an object-state dimension constant in the 10 training demos but 1e-3 off at test time was
    divided by the clamped std 1e-6, so the head saw ~1e3 and the state reference's held-out MSE reached 600-5000.
    A constant feature now gets std 1 (it is centred only); the others keep their std."""
    from torchrl_skills.modules import GaussianMLP

    mean, std = torch.tensor([0.0, 2.0]), torch.tensor([0.0, 0.5])
    head = StandardizedHead(GaussianMLP(2, 1, num_cells=(4,)), mean, std)
    torch.testing.assert_close(head.std, torch.tensor([1.0, 0.5]))
    seen = {}
    head.head.register_forward_pre_hook(lambda m, args: seen.update(x=args[0]))
    head(torch.tensor([[1e-3, 3.0]]))
    torch.testing.assert_close(seen["x"], torch.tensor([[1e-3, 2.0]]))  # not [[1e3, 2.0]]
