"""LP-FT's finetuning phase can beat its own probe when the frozen features miss what the action needs.

The case: the action is a function of the image's first channel only, and the encoder's initial weights on that
channel are zero, so its frozen features carry no information about the action. A probe (and frozen BC) on them
can only predict the mean action. Finetuning the encoder from the probe can recover the channel, but only with a
finetuning budget comparable to the probe's, which is what Kumar et al.'s LP-FT and Paper B A.1 prescribe.

The schedule the study shipped before (a finetuning phase of 10 % of the probe's steps at 1/8 of its batch) is run
as a control: on the same case it never gets past its probe, so this test fails on that schedule.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_skills import keys
from torchrl_skills.studies import train_bc_policy

STEPS, BATCH = 300, 64
KW = dict(hidden=(64, 64), steps=STEPS, batch_size=BATCH, lr_finetune=1e-3, num_checkpoints=4, seed=0)


class BlindEncoder(nn.Module):
    """A linear encoder of 3×8×8 images whose weights on channel 0 start at zero."""

    latent_dim = 8

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3 * 8 * 8, self.latent_dim)
        with torch.no_grad():
            self.lin.weight.view(self.latent_dim, 3, 64)[:, 0].zero_()

    def forward(self, image):
        return self.lin(image.flatten(-3))


def _steps(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(n, 3, 8, 8, generator=g)
    m = image[:, 0].mean((-1, -2)) * 8  # unit variance; invisible to the initial encoder
    return TensorDict({keys.IMAGE: image, keys.STATE: torch.randn(n, 2, generator=g),
                       keys.ACTION: torch.stack([m, -m], -1).tanh()}, [n])


@pytest.fixture(scope="module")
def case():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    encoder, train, val = BlindEncoder(), _steps(1024, 0), _steps(256, 1)
    action_var = float(val[keys.ACTION].var(0).sum())
    runs = {
        "frozen": train_bc_policy("frozen", train, val, encoder=encoder, **KW),
        "lpft": train_bc_policy("lpft", train, val, encoder=encoder, **KW),
        # the shipped schedule before issue 9: finetuning 10 % of the probe's steps at 1/8 of its batch
        "lpft_short": train_bc_policy("lpft", train, val, encoder=encoder, finetune_steps=STEPS // 10,
                                      finetune_batch_size=BATCH // 8, **KW),
    }
    torch.set_num_threads(prev)
    return runs, action_var


def test_frozen_features_are_not_enough(case):
    runs, action_var = case
    assert runs["frozen"]["best_phase"] == "head"
    assert runs["frozen"]["val_mse"] > 0.7 * action_var, "the frozen features must carry no action information"


def test_lpft_finetuning_beats_its_probe(case):
    runs, _ = case
    lpft = runs["lpft"]
    assert lpft["best_phase"] == "finetune", lpft["val_curve"]
    assert lpft["val_mse"] < 0.25 * lpft["probe_val_mse"], lpft["val_curve"]
    assert lpft["val_mse"] < 0.25 * runs["frozen"]["val_mse"]


def test_short_finetuning_never_leaves_its_probe(case):
    """The control: the old schedule ends where its probe ends (this is why the test above matters)."""
    runs, _ = case
    short = runs["lpft_short"]
    assert short["best_phase"] == "head", short["val_curve"]
    assert min(c[2] for c in short["val_curve"] if c[1] == "finetune") > 0.9 * short["probe_val_mse"]
