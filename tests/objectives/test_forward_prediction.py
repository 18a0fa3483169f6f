import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.modules import FITVID_PRESETS, FitVidDecoder, FitVidEncoder
from torchrl_skills.objectives import ForwardPredictionLoss
from torchrl_skills.objectives.forward_prediction import action_chunks

P = FITVID_PRESETS["smoke"]


def test_action_chunks_against_loop():
    a = torch.randn(2, 9, 3)
    n = 4
    chunks = action_chunks(a, n)
    assert chunks.shape == (2, 5, 12)
    for b in range(2):
        for t in range(5):
            torch.testing.assert_close(chunks[b, t], torch.cat([a[b, t + s] for s in range(n)]))


@pytest.mark.parametrize("with_actions", [False, True])
def test_target_indexing_against_loop(with_actions):
    n, B, T, A = 2, 2, 5, 3
    torch.manual_seed(0)
    enc = FitVidEncoder(**P, variational=True)
    dec = FitVidDecoder(**P, cond_dim=n * A if with_actions else 0)
    images = torch.rand(B, T, 3, 64, 64)
    actions = torch.randn(B, T, A)
    mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    td = TensorDict({keys.IMAGE: images, keys.MASK: mask}, [B, T])
    if with_actions:
        td[keys.ACTION] = actions
    loss = ForwardPredictionLoss(enc, dec, horizon=n, condition_on_actions=with_actions, beta=0.1)
    torch.manual_seed(1)
    out = loss(td)
    src, tgt, cond = [], [], []
    for b in range(B):
        for t in range(T - n):
            if mask[b, t] and mask[b, t + n]:
                src.append(images[b, t])
                tgt.append(images[b, t + n])
                cond.append(actions[b, t:t + n].reshape(-1))
    assert len(src) == 3 + 1
    src, tgt, cond = torch.stack(src), torch.stack(tgt), torch.stack(cond)
    torch.manual_seed(1)
    loc, scale = enc.posterior(src)
    z = loc + scale * torch.randn_like(scale)
    pred = dec(z, cond) if with_actions else dec(z)
    torch.testing.assert_close(out["loss_reconstruction"], (pred - tgt).pow(2).flatten(1).mean(1).mean())
    kl = 0.5 * (scale**2 + loc**2 - 1 - 2 * scale.log()).sum(-1).mean()
    torch.testing.assert_close(out["loss_kl"], 0.1 * kl)


def test_default_horizon_and_action_free_video_and_set_keys():
    torch.manual_seed(0)
    loss = ForwardPredictionLoss(FitVidEncoder(**P, variational=True), FitVidDecoder(**P))
    assert loss.horizon == 5
    loss.set_keys(image=("video", "frames"))
    td = TensorDict({("video", "frames"): torch.randint(0, 256, (2, 7, 3, 64, 64), dtype=torch.uint8)}, [2, 7])
    out = loss(td)
    out["loss_reconstruction"].backward()
    assert keys.ACTION not in loss.in_keys


def test_errors():
    torch.manual_seed(0)
    enc = FitVidEncoder(**P, variational=True)
    with pytest.raises(ValueError, match="cond_dim = horizon"):
        ForwardPredictionLoss(enc, FitVidDecoder(**P, cond_dim=7), condition_on_actions=True)
    with pytest.raises(ValueError, match="condition_on_actions=False"):
        ForwardPredictionLoss(enc, FitVidDecoder(**P, cond_dim=10))
    with pytest.raises(ValueError, match="horizon must be"):
        ForwardPredictionLoss(enc, FitVidDecoder(**P), horizon=0)
    loss = ForwardPredictionLoss(enc, FitVidDecoder(**P, cond_dim=10), condition_on_actions=True, horizon=5)
    video = TensorDict({keys.IMAGE: torch.rand(2, 7, 3, 64, 64)}, [2, 7])
    with pytest.raises(KeyError, match="action-free videos"):
        loss(video)
    with pytest.raises(ValueError, match="too short"):
        loss(TensorDict({keys.IMAGE: torch.rand(2, 5, 3, 64, 64)}, [2, 5]))
    with pytest.raises(ValueError, match="batch_time"):
        loss(TensorDict({keys.IMAGE: torch.rand(2, 3, 64, 64)}, [2]))
    short = TensorDict({keys.IMAGE: torch.rand(1, 7, 3, 64, 64), keys.MASK: torch.tensor([[True] * 5 + [False] * 2]),
                        keys.ACTION: torch.randn(1, 7, 2)}, [1, 7])
    with pytest.raises(ValueError, match="no valid"):
        loss(short)
