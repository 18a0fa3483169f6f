import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.adaptation import ADAPTATION_MODES, is_frozen, make_optimizer
from torchrl_skills.modules import FITVID_PRESETS, FitVidEncoder, GaussianMLP, make_gaussian_policy
from torchrl_skills.objectives import GaussianBCLoss


def _setup(seed=0):
    torch.manual_seed(seed)
    enc = FitVidEncoder(**FITVID_PRESETS["smoke"], image_size=32)
    head = GaussianMLP(16 + 9, 4, num_cells=(16,))
    actor = make_gaussian_policy(head, encoder=enc)
    loss = GaussianBCLoss(actor)
    td = TensorDict({keys.IMAGE: torch.rand(6, 3, 32, 32), keys.STATE: torch.randn(6, 9),
                     keys.ACTION: torch.rand(6, 4)}, [6])
    return enc, head, actor, loss, td


def _step(sched, actor, loss, td):
    actor.train()
    sched.optimizer.zero_grad()
    loss(td)["loss_bc"].backward()
    sched.optimizer.step()


def test_lpft_freezes_then_unfreezes():
    enc, head, actor, loss, td = _setup()
    sched = make_optimizer("lpft", enc, head, lp_epochs=2)
    assert [g["lr"] for g in sched.optimizer.param_groups] == [1e-3, 0.0]
    enc_before = {k: v.clone() for k, v in enc.state_dict().items()}
    head_before = [p.clone() for p in head.parameters()]
    for epoch in range(2):
        _step(sched, actor, loss, td)
        assert all(p.grad is None for p in enc.parameters())
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
        assert not enc.training and is_frozen(enc)
        switched = sched.step_epoch()
        assert switched == (epoch == 1)
    # LP changed the head only; encoder weights and BN statistics are untouched
    for k, v in enc.state_dict().items():
        torch.testing.assert_close(v, enc_before[k])
    assert any(not torch.equal(a, b) for a, b in zip(head_before, head.parameters()))
    # FT: everything trains at 1e-4
    assert sched.phase == "all" and sched.encoder_trainable
    assert [g["lr"] for g in sched.optimizer.param_groups] == [1e-4, 1e-4]
    _step(sched, actor, loss, td)
    assert enc.training
    assert all(p.grad is not None for p in enc.parameters())
    assert sum(p.grad.abs().sum() for p in enc.parameters()) > 0
    assert any(not torch.equal(v, enc.state_dict()[k]) for k, v in enc_before.items())
    assert not sched.step_epoch()


@pytest.mark.parametrize(
    "mode,lrs,encoder_trains",
    [("frozen", [1e-3], False), ("finetune", [1e-4, 1e-4], True), ("random", [1e-4, 1e-4], True)],
)
def test_modes_learning_rates(mode, lrs, encoder_trains):
    enc, head, actor, loss, td = _setup()
    sched = make_optimizer(mode, enc, head)
    assert [g["lr"] for g in sched.optimizer.param_groups] == lrs
    _step(sched, actor, loss, td)
    assert all((p.grad is not None) == encoder_trains for p in enc.parameters())
    assert sched.encoder_trainable == encoder_trains


def test_state_mode():
    torch.manual_seed(0)
    head = GaussianMLP(19, 4, num_cells=(8,))
    sched = make_optimizer("state", None, head)
    assert [g["lr"] for g in sched.optimizer.param_groups] == [1e-3]
    assert set(ADAPTATION_MODES) == {"frozen", "finetune", "lpft", "state", "random"}


def test_state_dict_roundtrip_restores_phase():
    enc, head, actor, loss, td = _setup()
    sched = make_optimizer("lpft", enc, head, lp_epochs=1)
    _step(sched, actor, loss, td)
    sched.step_epoch()
    _step(sched, actor, loss, td)
    state = sched.state_dict()
    enc2, head2, actor2, loss2, _ = _setup(seed=1)
    sched2 = make_optimizer("lpft", enc2, head2, lp_epochs=1)
    assert is_frozen(enc2)
    sched2.load_state_dict(state)
    assert sched2.phase == "all" and sched2.epoch == 1 and not is_frozen(enc2)
    assert [g["lr"] for g in sched2.optimizer.param_groups] == [1e-4, 1e-4]
    with pytest.raises(ValueError, match="mode='frozen'"):
        make_optimizer("frozen", enc2, head2).load_state_dict(state)


def test_errors():
    enc, head, actor, *_ = _setup()
    with pytest.raises(ValueError, match="expected one of"):
        make_optimizer("linear", enc, head)
    with pytest.raises(ValueError, match="lp_epochs >= 1"):
        make_optimizer("lpft", enc, head)
    with pytest.raises(ValueError, match="only used by mode='lpft'"):
        make_optimizer("frozen", enc, head, lp_epochs=3)
    with pytest.raises(ValueError, match="encoder=None"):
        make_optimizer("state", enc, head)
    with pytest.raises(ValueError, match="needs an encoder"):
        make_optimizer("finetune", None, head)
    with pytest.raises(ValueError, match="share"):
        make_optimizer("finetune", enc, actor)
