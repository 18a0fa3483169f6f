"""The skill networks' own GRU paths (CPU): q's bidirectional GRU without packing, and the training GRU layer with
a hand-written backward. Both must give nn.GRU's outputs and gradients (float64), since the ELBO tests and the
pipelines train through them."""
import torch


def test_unpacked_q_gru_equals_the_packed_gru():
    """The speed-up of q's GRU (no packing) keeps the packed call's outputs and gradients."""
    from torch import nn
    from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

    from torchrl_skills.modules.skill_networks import _masked_bigru

    torch.manual_seed(0)
    for layers in (1, 2):
        gru = nn.GRU(5, 7, layers, batch_first=True, bidirectional=True).double()
        x = torch.randn(4, 9, 5, dtype=torch.double, requires_grad=True)
        lengths = torch.tensor([9, 6, 1, 3])
        mask = torch.arange(9) < lengths[:, None]
        out, _ = gru(pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False))
        want, _ = pad_packed_sequence(out, batch_first=True, total_length=9)
        x_nan = x.detach().clone()
        x_nan[~mask] = float("nan")  # padding never reaches the outputs or the gradients
        x_nan.requires_grad_(True)
        got = _masked_bigru(gru, x_nan, mask, lengths)
        w = torch.randn_like(want)
        g_want = torch.autograd.grad((want * w).sum(), [x, *gru.parameters()])
        g_got = torch.autograd.grad((got * w).sum(), [x_nan, *gru.parameters()])
        torch.testing.assert_close(got, want)
        torch.testing.assert_close(g_got[0][mask], g_want[0][mask])
        assert (g_got[0][~mask] == 0).all()
        for a, b in zip(g_got[1:], g_want[1:]):
            torch.testing.assert_close(a, b)


def test_cpu_training_gru_equals_nn_gru():
    """The CPU training GRU of the skill networks (hand-written backward) keeps nn.GRU's outputs and gradients."""
    from torch import nn

    from torchrl_skills.modules.skill_networks import _run_gru

    torch.manual_seed(0)
    for layers, bias in ((1, True), (2, True), (2, False)):
        gru = nn.GRU(5, 7, layers, batch_first=True, bias=bias).double()
        x = torch.randn(3, 6, 5, dtype=torch.double, requires_grad=True)
        h0 = torch.randn(layers, 3, 7, dtype=torch.double, requires_grad=True)
        want, want_hn = gru(x, h0)
        got, got_hn = _run_gru(gru, x, h0)
        torch.testing.assert_close(got, want)
        torch.testing.assert_close(got_hn, want_hn)
        w, wh = torch.randn_like(want), torch.randn_like(want_hn)
        params = [x, h0, *gru.parameters()]
        g_want = torch.autograd.grad((want * w).sum() + (want_hn * wh).sum(), params)
        g_got = torch.autograd.grad((got * w).sum() + (got_hn * wh).sum(), params)
        for a, b in zip(g_got, g_want):
            torch.testing.assert_close(a, b)
