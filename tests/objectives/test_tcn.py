import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.modules import FITVID_PRESETS, FitVidEncoder
from torchrl_skills.objectives import TCNLoss, sample_tcn_triplets


def test_sampler_respects_order_masks_and_other_video():
    mask = torch.zeros(4, 12, dtype=torch.bool)
    mask[0, :12] = True
    mask[1, [1, 4, 6, 9]] = True  # not a prefix
    mask[2, :2] = True  # too short to be an anchor video, can be "other"
    mask[3, 3:8] = True
    g = torch.Generator().manual_seed(0)
    t = sample_tcn_triplets(mask, num_per_video=50, generator=g)
    assert set(t.video.tolist()) == {0, 1, 3}
    assert t.video.shape == (150,)
    assert ((t.i < t.j) & (t.j < t.k)).all()
    for idx in (t.i, t.j, t.k):
        assert mask[t.video, idx].all()
    assert mask[t.other_video, t.other_frame].all()
    assert (t.other_video != t.video).all()
    assert 2 in set(t.other_video.tolist())
    # with exactly 3 valid frames the triplet is forced
    three = torch.tensor([[False, True, False, True, True], [True] * 5])
    t3 = sample_tcn_triplets(three, num_per_video=5, generator=g)
    sel = t3.video == 0
    assert t3.i[sel].tolist() == [1] * 5 and t3.j[sel].tolist() == [3] * 5 and t3.k[sel].tolist() == [4] * 5


def test_sampler_errors():
    with pytest.raises(ValueError, match="at least 2 videos"):
        sample_tcn_triplets(torch.ones(1, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match=">= 3 valid frames"):
        sample_tcn_triplets(torch.ones(3, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        sample_tcn_triplets(torch.ones(5, dtype=torch.bool))


def test_loss_equals_explicit_log_softmax_loop():
    torch.manual_seed(0)
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"]).eval()
    images = torch.rand(3, 6, 3, 64, 64)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[2, 4:] = False
    td = TensorDict({keys.IMAGE: images, keys.MASK: mask}, [3, 6])
    for reduction in ("mean", "sum"):
        loss = TCNLoss(enc, num_per_video=2, reduction=reduction, generator=torch.Generator().manual_seed(5))
        out = loss(td)
        t = sample_tcn_triplets(mask, num_per_video=2, generator=torch.Generator().manual_seed(5))
        with torch.no_grad():
            terms = []
            for q in range(t.video.numel()):
                za = enc(images[t.video[q], t.i[q]][None])[0]
                zp = enc(images[t.video[q], t.j[q]][None])[0]
                zn = enc(images[t.video[q], t.k[q]][None])[0]
                zo = enc(images[t.other_video[q], t.other_frame[q]][None])[0]
                s = [-float(((za - x) ** 2).sum()) for x in (zp, zn, zo)]
                terms.append(-(s[0] - math.log(sum(math.exp(v) for v in s))))
        expected = sum(terms) / len(terms) if reduction == "mean" else sum(terms)
        assert out["loss_tcn"].item() == pytest.approx(expected, rel=1e-4, abs=1e-5)


def test_gradients_metrics_and_set_keys():
    torch.manual_seed(0)
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"])
    loss = TCNLoss(enc).set_keys(image=("obs", "rgb"), mask=("c", "m"))
    td = TensorDict({("obs", "rgb"): torch.randint(0, 256, (4, 5, 3, 64, 64), dtype=torch.uint8)}, [4, 5])
    out = loss(td)
    out["loss_tcn"].backward()
    assert all(p.grad is not None for p in enc.parameters())
    assert 0 <= out["accuracy"].item() <= 1
    assert not out["distance_positive"].requires_grad
    assert loss.in_keys == [("obs", "rgb"), ("c", "m")]


def test_training_separates_positive_from_negatives():
    torch.manual_seed(0)
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"], image_size=16)
    # two videos whose brightness ramps over time: nearer frames look more alike
    ramp = torch.linspace(0, 1, 8).view(1, 8, 1, 1, 1)
    base = torch.rand(2, 1, 3, 16, 16) * 0.3
    images = (base + 0.7 * ramp).clamp(0, 1)
    td = TensorDict({keys.IMAGE: images}, [2, 8])
    loss = TCNLoss(enc, num_per_video=8, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(enc.parameters(), lr=1e-3)
    losses = []
    for _ in range(20):
        out = loss(td)
        losses.append(out["loss_tcn"].item())
        opt.zero_grad()
        out["loss_tcn"].backward()
        opt.step()
    assert sum(losses[-5:]) / 5 < sum(losses[:5]) / 5


def test_errors():
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"])
    with pytest.raises(ValueError, match="reduction="):
        TCNLoss(enc, reduction="max")
    with pytest.raises(ValueError, match="batch_time"):
        TCNLoss(enc)(TensorDict({keys.IMAGE: torch.rand(4, 3, 64, 64)}, [4]))
    with pytest.raises(KeyError, match="set_keys"):
        TCNLoss(enc)(TensorDict({}, [2, 3]))
