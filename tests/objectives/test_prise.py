"""PRISE losses (torchrl_skills.objectives.prise) against direct computations."""
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.modules.prise import (
    CodeTokenizer, PriseModelConfig, _example_batch, longest_prefix_tokens, make_prise_model,
)
from torchrl_skills.objectives.prise import PriseLoss, PriseTokenLoss


def tiny_model(seed=0, **kw):
    """A tiny PRISE model; the gradient-trained codebook of PRISE's reference code unless kw sets the EMA one."""
    torch.manual_seed(seed)
    base = dict(image_keys=(), latent_dim=8, history=3, transformer_layers=1, transformer_heads=2, transformer_ff=16,
                hidden_dim=16, decoder_hidden=(16,), token_hidden=(16,), n_components=2, num_codes=4,
                vq_ema_decay=0.0, vq_restart_dead=0.0)
    return make_prise_model(PriseModelConfig(**(base | kw)))


def random_batch(B=3, T=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = _example_batch(B, T)
    td[keys.STATE] = torch.randn(B, T, 9, generator=g)
    a = torch.rand(B, T, 7, generator=g) * 2 - 1
    a[..., -1] = torch.sign(a[..., -1])
    td[keys.ACTION] = a
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 5:] = False
    mask[2, 3:] = False
    td[keys.MASK] = mask
    return td


def _groups(model):
    return {
        "encoder": list(model.encoder.parameters()) + list(model.history.parameters()),
        "action_encoder": list(model.action_encoder.parameters()),
        "codebook": list(model.quantizer.parameters()),
        "decoder": list(model.decoder.parameters()),
        "forward": list(model.transition.parameters()) + list(model.projector.parameters())
        + list(model.predictor.parameters()),
    }


def _reached(model, loss_value):
    model.zero_grad(set_to_none=True)
    loss_value.backward(retain_graph=True)
    return {name: any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps) for name, ps in _groups(model).items()}


def test_stage_one_terms_against_a_direct_computation():
    model = tiny_model()
    td = random_batch()
    loss = PriseLoss(model, horizon=3, beta=0.25, decoder_weight=0.5, dynamics_weight=2.0, vq_weight=1.5)
    out = loss(td.copy())
    z = model.latents(td.copy()).detach()
    a, mask = td[keys.ACTION], td[keys.MASK]
    w = model.quantizer.codebook.weight.detach()
    B, T, _ = z.shape
    vq, nll, dyn = [], [], {1: [], 2: [], 3: []}
    with torch.no_grad():
        for b in range(B):
            n = int(mask[b].sum())
            codes = []
            for t in range(n):
                u = model.action_encoder(z[b, t], a[b, t])
                c = int(((u - w) ** 2).sum(-1).argmin())
                codes.append(c)
                vq.append(((u - w[c]) ** 2).mean() * 1.25)
                nll.append(-model.decoder.dist(z[b, t], w[c]).log_prob(a[b, t]))
            for t in range(n):
                zh = z[b, t]
                for k in (1, 2, 3):
                    if t + k >= n:
                        break
                    zh = model.transition(zh + w[codes[t + k - 1]])
                    target = model.projector(z[b, t + k])
                    pred = model.predictor(model.projector(zh))
                    dyn[k].append(2 - 2 * F.cosine_similarity(pred, target, dim=0))
    torch.testing.assert_close(out["loss_vq"], 1.5 * torch.stack(vq).mean())
    torch.testing.assert_close(out["loss_decoder"], 0.5 * torch.stack(nll).mean())
    torch.testing.assert_close(out["loss_dynamics"], 2.0 * sum(torch.stack(v).mean() for v in dyn.values()))
    torch.testing.assert_close(out["decoder_nll"], torch.stack(nll).mean())


def test_stage_one_gradients_reach_exactly_their_networks():
    model = tiny_model()
    out = PriseLoss(model)(random_batch())
    assert _reached(model, out["loss_vq"]) == {
        "encoder": False, "action_encoder": True, "codebook": True, "decoder": False, "forward": False}
    assert _reached(model, out["loss_decoder"]) == {
        "encoder": True, "action_encoder": True, "codebook": False, "decoder": True, "forward": False}
    assert _reached(model, out["loss_dynamics"]) == {
        "encoder": True, "action_encoder": True, "codebook": False, "decoder": False, "forward": True}
    assert not any(v.requires_grad for k, v in out.items() if not k.startswith("loss_"))


def test_padding_does_not_change_the_loss():
    model = tiny_model()
    td = random_batch()
    out = PriseLoss(model)(td.copy())
    td2 = td.clone()
    pad = ~td2[keys.MASK]
    td2[keys.ACTION][pad] = 5.0
    td2[keys.STATE][pad] = -3.0
    out2 = PriseLoss(model)(td2)
    for k in ("loss_vq", "loss_decoder", "loss_dynamics"):
        torch.testing.assert_close(out[k], out2[k])


def test_tiny_pretraining_reduces_reconstruction_loss(tmp_path):
    from torchrl_skills.data import DemoDataset
    from torchrl_skills.testing import write_multitask_demos

    ds = DemoDataset.open(write_multitask_demos(tmp_path / "demos", per_task=1))
    model = tiny_model(object_state_dim=23)
    loss = PriseLoss(model, decoder_weight=1.0)
    batch = next(iter(ds.episode_loader(4, shuffle=False)))
    with torch.no_grad():
        before = loss(batch.copy())
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(60):
        out = loss(batch.copy())
        total = out["loss_vq"] + out["loss_decoder"] + out["loss_dynamics"]
        opt.zero_grad()
        total.backward()
        opt.step()
    with torch.no_grad():
        after = loss(batch.copy())
    assert after["decoder_nll"] < before["decoder_nll"] - 1.0
    assert after["action_mse"] < before["action_mse"]
    assert after["loss_dynamics"] < before["loss_dynamics"]


def _token_model():
    model = tiny_model()
    seqs = [[0, 1, 2, 0, 1, 2, 3, 3, 0, 1, 2] for _ in range(4)]
    return model.add_token_policy(CodeTokenizer.train(seqs, num_codes=4, vocab_size=12, min_frequency=2))


def test_token_loss_labels_and_cross_entropy():
    model = _token_model()
    td = random_batch()
    loss = PriseTokenLoss(model)
    out = loss(td.copy())
    with torch.no_grad():
        z = model.latents(td.copy())
        codes = model.quantizer.nearest(model.action_encoder(z, td[keys.ACTION]))
        labels = longest_prefix_tokens(codes, model.token_codes, model.token_lengths, td[keys.MASK])
        logits = model.token_policy(z)
    m = td[keys.MASK]
    assert (labels[m] >= 0).all() and (labels[~m] == -1).all()
    torch.testing.assert_close(out["loss_token"], F.cross_entropy(logits[m], labels[m]))
    torch.testing.assert_close(loss.labels(codes, m), labels)
    # gradients: the token policy and the decoder only (encoder, action encoder and codebook are frozen)
    reached = _reached(model, out["loss_token"] + out["loss_decoder"])
    assert reached == {"encoder": False, "action_encoder": False, "codebook": False, "decoder": True, "forward": False}
    assert all(p.grad is not None for p in model.token_policy.parameters())
    out = PriseTokenLoss(model, finetune_decoder=False)(td.copy())
    assert not out["loss_decoder"].requires_grad


def test_token_loss_bpe_labels_and_learning():
    model = _token_model()
    td = random_batch()
    tok_model = CodeTokenizer.train([[0, 1, 2, 0, 1, 2, 3, 3, 0, 1, 2]] * 4, num_codes=4, vocab_size=12, min_frequency=2)
    loss = PriseTokenLoss(model, label="bpe", tokenizer=tok_model, finetune_decoder=False)
    opt = torch.optim.Adam(model.token_policy.parameters(), lr=1e-2)
    first = loss(td.copy())
    for _ in range(40):
        out = loss(td.copy())
        opt.zero_grad()
        out["loss_token"].backward()
        opt.step()
    last = loss(td.copy())
    assert last["loss_token"] < first["loss_token"] and last["token_accuracy"] > first["token_accuracy"]


def test_loss_errors():
    model = tiny_model()
    with pytest.raises(ValueError, match="no token policy"):
        PriseTokenLoss(model)
    with pytest.raises(TypeError, match="PriseModel"):
        PriseLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="horizon"):
        PriseLoss(model, horizon=-1)
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        PriseLoss(model)(random_batch()[:, 0])
    with pytest.raises(KeyError, match="set_keys\\(action"):
        PriseLoss(model)(random_batch().exclude(keys.ACTION))
    tm = _token_model()
    with pytest.raises(ValueError, match="needs the tokenizer"):
        PriseTokenLoss(tm, label="bpe")
    with pytest.raises(ValueError, match="label must be"):
        PriseTokenLoss(tm, label="greedy")


def test_set_keys_nested():
    model = tiny_model()
    td = random_batch()
    td = td.set(("demo", "act"), td[keys.ACTION]).exclude(keys.ACTION)
    loss = PriseLoss(model).set_keys(action=("demo", "act"))
    assert ("demo", "act") in loss.in_keys
    assert loss(td)["loss_decoder"].shape == ()


def test_ema_codebook_update_is_the_decayed_mean_of_the_assigned_vectors():
    """In training mode the EMA quantiser moves each code to (decayed count-weighted) mean of the vectors assigned
    to it, computed here code by code; the codebook then gets no gradient from the VQ term, and in eval mode the
    codebook does not move."""
    from torchrl_skills.modules.prise import VectorQuantizer

    torch.manual_seed(0)
    vq = VectorQuantizer(3, 2, ema_decay=0.9)
    count0, sum0 = vq.ema_count.clone(), vq.ema_sum.clone()
    u = torch.randn(10, 2)
    idx = vq.nearest(u)
    vq.train()
    _, index, e = vq(u)
    assert torch.equal(index, idx)
    for k in range(3):
        sel = u[idx == k]
        count = 0.9 * count0[k] + 0.1 * len(sel)
        total = 0.9 * sum0[k] + 0.1 * sel.sum(0)
        assert torch.allclose(vq.ema_count[k], count) and torch.allclose(vq.ema_sum[k], total, atol=1e-6)
    n = vq.ema_count.sum()
    smoothed = (vq.ema_count + 1e-5) / (n + 3e-5) * n
    assert torch.allclose(vq.codebook.weight, vq.ema_sum / smoothed.unsqueeze(-1), atol=1e-6)
    assert not vq.codebook.weight.requires_grad
    vq.eval()
    before = vq.codebook.weight.clone()
    vq(torch.randn(5, 2))
    assert torch.equal(vq.codebook.weight, before)


def test_dead_codes_are_restarted_on_batch_vectors():
    from torchrl_skills.modules.prise import VectorQuantizer

    torch.manual_seed(0)
    vq = VectorQuantizer(4, 2, restart_dead=0.5)
    vq.train()
    u = torch.randn(8, 2) + 100.0  # every vector is nearest to one code: the other three die
    for _ in range(30):
        vq(u)
    used = vq.nearest(u).unique().numel()
    assert used > 1  # restarted codes sit on batch vectors, so they win some of them
    d = torch.cdist(vq.codebook.weight.detach(), u).min(1).values
    assert (d < 1e-4).sum() >= 3
