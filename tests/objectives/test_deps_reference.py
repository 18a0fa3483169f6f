"""ParameterizedSkillLoss against the loss as the reference code (guptbot/DEPS, ``deps.py``) computes it.

Written from ``Deps.update_policies`` / ``update_policies_downstream`` and the defaults of ``config.py``, not
from our implementation: per-episode loops, ``softmax`` then ``log(p + 1e-20)``, sums divided by the total valid
length (and by Z for the z MSE), the centre loss on q's *mean* z of the argmax skill, the NLL with q's mean z plus
N(0, 1)/100 noise (one draw per episode and skill), and the detached-weight "corrected" NLL (whose residual
network DEPS does not use, so it is the same distribution with sg[q(k)] weights).
"""
import math

import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.modules.skills import make_skill_model
from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss
from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config

LENGTHS = [6, 4]
T = 6


def _log_prob(pan, state, z, a):
    """log π^A(a_t | s_t, z) for one step, through the subpolicy network alone, written out for 1 component."""
    (logits, loc, scale, grip), _ = pan(state.view(1, 1, -1), z.view(1, 1, -1))
    loc, scale, grip = loc[0, 0, 0], scale[0, 0, 0], grip[0, 0]
    lp = sum(-0.5 * ((a[d] - loc[d]) / scale[d]) ** 2 - torch.log(scale[d]) - 0.5 * math.log(2 * math.pi)
             for d in range(loc.numel()))
    return lp + torch.log_softmax(grip, -1)[1 if a[-1] > 0 else 0]


def _deps_pretrain_loss(model, td, noise, corrected: bool):
    """Deps.update_policies' total loss terms (discriminator weight 0), as floats."""
    enc, qn, pkn, pzn, pan = model.encoder, model.q.net, model.pi_k.net, model.pi_z.net, model.pi_a.net
    K, Z = model.config.num_skills, model.config.param_dim
    total_len = sum(LENGTHS)
    nll = nll_corr = center = kl = zmse = 0.0
    for b, L in enumerate(LENGTHS):
        ep = td[b : b + 1, :L].clone()
        feat = enc(ep)[keys.FEATURE]
        q_logits, q_loc, _, _ = qn(torch.cat([feat, ep[keys.ACTION]], -1))
        variational_k = torch.softmax(q_logits[0], -1)  # [L, K]
        variational_z = q_loc[0, 0]  # [K, Z], the same at every step (per-episode average)
        z_noisy = variational_z + noise[b, 0] / 100  # DEPS: randn_like(z) / variance_factor (100)
        latent_k = torch.softmax(pkn(feat)[0][0], -1)
        latent_z = pzn(feat)[0][0]  # [L, K, Z] (π^Z's mean)
        for t in range(L):
            a, s = ep[keys.ACTION][0, t], ep[keys.STATE][0, t]
            for k in range(K):
                lp = _log_prob(pan, s, z_noisy[k], a)
                nll = nll - variational_k[t, k] * lp
                nll_corr = nll_corr - variational_k[t, k].detach() * lp
                kl = kl + variational_k[t, k] * (torch.log(variational_k[t, k] + 1e-20) - torch.log(latent_k[t, k] + 1e-20))
                zmse = zmse + ((latent_z[t, k] - variational_z[k]) ** 2).sum() * variational_k[t, k].detach()
            center = center + (variational_z[int(variational_k[t].argmax())] ** 2).sum()
    nll = nll / total_len + (nll_corr / total_len if corrected else 0.0)
    return {"loss_nll": nll, "loss_norm": 0.1 * center / total_len, "loss_kl_k": 0.1 * kl / total_len,
            "loss_kl_z": 0.01 * zmse / (total_len * Z)}


def _deps_finetune_loss(model, td):
    """Deps.update_policies_downstream's training NLL: π^K weights, π^Z's mean z, no KL, no centre loss."""
    enc, pkn, pzn, pan = model.encoder, model.pi_k.net, model.pi_z.net, model.pi_a.net
    K = model.config.num_skills
    nll = 0.0
    for b, L in enumerate(LENGTHS):
        ep = td[b : b + 1, :L].clone()
        feat = enc(ep)[keys.FEATURE]
        latent_k = torch.softmax(pkn(feat)[0][0], -1)
        latent_z = pzn(feat)[0][0]
        for t in range(L):
            for k in range(K):
                nll = nll - latent_k[t, k] * _log_prob(pan, ep[keys.STATE][0, t], latent_z[t, k], ep[keys.ACTION][0, t])
    return nll / sum(LENGTHS)


def _setup(seed=0):
    torch.manual_seed(seed)
    cfg = tiny_skill_config(n_components=1, num_tasks=3, prior_task_after_rnn=True)
    assert (cfg.subpolicy, cfg.q_scale, cfg.q_fixed_scale) == ("markov", "fixed", 0.01)  # the faithful defaults
    model = make_skill_model(cfg)
    return model, tiny_skill_batch(2, T, config=cfg, lengths=LENGTHS, seed=seed)


@pytest.mark.parametrize("corrected", [False, True])
def test_pretraining_loss_is_the_reference_codes(corrected):
    model, td = _setup()
    K, Z = model.config.num_skills, model.config.param_dim
    noise = torch.randn(2, 1, K, Z)
    loss = ParameterizedSkillLoss.from_model(model, detached_nll_weight=1.0 if corrected else 0.0)
    assert (loss.z_term, loss.z_stat, loss.norm_on, loss.finetune_z) == ("mse", "mean", "argmax", "mean")
    out = loss(td, noise=noise)
    ref = _deps_pretrain_loss(model, td, noise, corrected)
    for key, value in ref.items():
        assert out[key].item() == pytest.approx(value.item(), rel=1e-4, abs=1e-6), key
    # the gradient of the whole loss w.r.t. q's logits agrees too (the corrected term gives q no gradient)
    mine = torch.autograd.grad(sum(v for k, v in out.items() if k.startswith("loss_")),
                               list(model.q.net.logits_head.parameters()), allow_unused=True)
    theirs = torch.autograd.grad(sum(ref.values()), list(model.q.net.logits_head.parameters()), allow_unused=True)
    for g1, g2 in zip(mine, theirs):
        torch.testing.assert_close(g1, g2, rtol=1e-3, atol=1e-6)


def test_finetuning_loss_is_the_reference_codes():
    from torchrl_skills.adaptation import make_skill_finetune_loss

    model, td = _setup(1)
    out = make_skill_finetune_loss(model)(td)
    assert out["loss_norm"].item() == 0.0 and out["loss_kl_k"].item() == 0.0 and out["loss_kl_z"].item() == 0.0
    assert out["loss_nll"].item() == pytest.approx(_deps_finetune_loss(model, td).item(), rel=1e-4, abs=1e-6)


def test_the_old_choices_differ_from_the_reference():
    """The reference test can fail: the pre-issue defaults (a learned q std, the sampled z in the norm / MSE
    terms, the norm penalty and a sampled z when finetuning) give other values on the same networks."""
    torch.manual_seed(0)
    cfg = tiny_skill_config(n_components=1, num_tasks=3, q_scale="learned")
    model = make_skill_model(cfg)
    td = tiny_skill_batch(2, T, config=cfg, lengths=LENGTHS, seed=0)
    K, Z = cfg.num_skills, cfg.param_dim
    noise = torch.randn(2, 1, K, Z)
    ref = _deps_pretrain_loss(model, td, noise, corrected=False)
    old = ParameterizedSkillLoss.from_model(model, z_stat="sample")(td, noise=noise)
    for key in ("loss_norm", "loss_kl_z"):
        assert abs(old[key].item() - ref[key].item()) > 1e-3 * abs(ref[key].item()), key
    ft_old = ParameterizedSkillLoss.from_model(model, finetune=True, finetune_z="sample", kl_k_weight=0, kl_z_weight=0)
    ft = ft_old(td, noise=torch.randn(2, T, K, Z))
    assert ft["loss_norm"].item() > 0
    assert abs(ft["loss_nll"].item() - _deps_finetune_loss(model, td).item()) > 1e-3
