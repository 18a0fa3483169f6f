import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.modules.bc import make_bc_actor
from torchrl_skills.modules.encoders import ObservationEncoder
from torchrl_skills.objectives.bc import SequenceBCLoss


def _actor():
    torch.manual_seed(0)
    enc = ObservationEncoder(state_dim=5, num_tasks=3, task_embed_dim=2)
    return make_bc_actor(enc, hidden_size=8, n_components=2, head_hidden=(8,))


def _batch(lengths=(6, 3), T=6):
    g = torch.Generator().manual_seed(2)
    B = len(lengths)
    mask = torch.zeros(B, T, dtype=torch.bool)
    for b, n in enumerate(lengths):
        mask[b, :n] = True
    return TensorDict(
        {
            keys.STATE: torch.randn(B, T, 5, generator=g),
            keys.TASK_ID: torch.arange(B).view(B, 1, 1).expand(B, T, 1).clone(),
            keys.ACTION: torch.cat([torch.rand(B, T, 6, generator=g) * 2 - 1, torch.ones(B, T, 1)], -1),
            keys.MASK: mask,
        },
        batch_size=[B, T],
    )


def test_masked_nll_matches_per_episode_direct_computation():
    actor = _actor()
    loss = SequenceBCLoss(actor)
    td = _batch()
    out = loss(td)
    # direct: run each episode alone, only its valid steps, and average the NLL over all valid steps
    total, count = 0.0, 0
    for b, n in enumerate((6, 3)):
        ep = td[b : b + 1, :n].exclude(keys.MASK).clone()
        is_init = torch.zeros(1, n, 1, dtype=torch.bool)
        is_init[:, 0] = True
        ep.set(keys.IS_INIT, is_init)
        with set_recurrent_mode(True):
            lp = actor.get_dist(ep).log_prob(ep[keys.ACTION])
        total += -lp.sum()
        count += n
    assert torch.allclose(out["loss_bc"], total / count, atol=1e-5)
    assert out["num_steps"].item() == 9


def test_padding_does_not_change_loss_and_grads_reach_every_parameter():
    actor = _actor()
    loss = SequenceBCLoss(actor)
    td = _batch()
    a = loss(td)["loss_bc"]
    td2 = td.clone()
    td2[keys.ACTION][1, 3:] = 100.0
    td2[keys.STATE][1, 3:] = -50.0
    assert torch.allclose(loss(td2)["loss_bc"], a)
    a.backward()
    grads = {n: p.grad for n, p in actor.named_parameters()}
    assert grads and all(g is not None and g.abs().sum() > 0 for g in grads.values()), [n for n, g in grads.items() if g is None]
    # the unused task row (index 2) gets no gradient
    emb = dict(actor.named_parameters())
    name = [n for n in emb if "task_embedding" in n][0]
    assert grads[name][2].abs().sum() == 0 and grads[name][0].abs().sum() > 0


def test_training_lowers_the_loss():
    actor = _actor()
    loss = SequenceBCLoss(actor)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    td = _batch()
    first = loss(td)["loss_bc"].item()
    for _ in range(60):
        out = loss(td)
        opt.zero_grad()
        out["loss_bc"].backward()
        opt.step()
    out = loss(td)
    assert out["loss_bc"].item() < first - 1.0
    assert out["gripper_accuracy"].item() == 1.0


def test_set_keys_and_errors():
    actor = _actor()
    loss = SequenceBCLoss(actor).set_keys(action=("demo", "action"), mask="valid")
    td = _batch().rename_key_(keys.ACTION, ("demo", "action")).rename_key_(keys.MASK, "valid")
    assert loss(td)["num_steps"].item() == 9
    assert ("demo", "action") in loss.in_keys
    with pytest.raises(ValueError, match=r"padded \[B, T\] episodes"):
        loss(td[:, 0])
    with pytest.raises(KeyError, match="no action entry"):
        loss(td.exclude(("demo", "action")))
    with pytest.raises(TypeError, match="get_dist"):
        SequenceBCLoss(torch.nn.Linear(2, 2))
