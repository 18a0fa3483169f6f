import math

import pytest
import torch
import torch.nn.functional as F

from torchrl_skills import keys
from torchrl_skills.modules.skills import make_skill_model
from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss, skill_diagnostics
from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config

LENGTHS = [5, 3]


def _setup(seed=0, **cfg_kw):
    torch.manual_seed(seed)
    model = make_skill_model(tiny_skill_config(**cfg_kw))
    td = tiny_skill_batch(2, 5, config=model.config, lengths=LENGTHS, seed=seed)
    return model, td


def _log_gmm(logits, loc, scale, grip, a):
    """log π^A(a) written out: log Σ_m w_m Π_d N(a_d; μ_md, σ_md) + log softmax(gripper)[class]."""
    w = torch.softmax(logits, -1)
    terms = []
    for m in range(logits.shape[-1]):
        lp = 0.0
        for d in range(loc.shape[-1]):
            s, mu = scale[m, d], loc[m, d]
            lp = lp - 0.5 * ((a[d] - mu) / s) ** 2 - torch.log(s) - 0.5 * math.log(2 * math.pi)
        terms.append(torch.log(w[m]) + lp)
    cls = 1 if a[-1] > 0 else 0
    return torch.logsumexp(torch.stack(terms), 0) + torch.log_softmax(grip, -1)[cls]


def _slow_eq4(model, td, noise, *, finetune=False, z_term="mse", norm_on="argmax", z_stat="mean", finetune_z="mean",
              w_k=0.1, w_z=0.01, w_n=0.1):
    """Eq. 4 one episode, step and skill at a time, on the unpadded episodes."""
    enc, qn, pkn, pzn, pan = model.encoder, model.q.net, model.pi_k.net, model.pi_z.net, model.pi_a.net
    K, Z = model.config.num_skills, model.config.param_dim
    tot = {"nll": 0.0, "kl_k": 0.0, "kl_z": 0.0, "norm": 0.0}
    n_steps = 0
    for b, L in enumerate(LENGTHS):
        ep = td[b : b + 1, :L].clone()
        feat = enc(ep)[keys.FEATURE]
        q_logits, q_loc, q_scale, set_idx = qn(torch.cat([feat, ep[keys.ACTION]], -1))
        p_logits, _ = pkn(feat)
        p_loc, p_scale, _ = pzn(feat)
        for t in range(L):
            n_steps += 1
            qp = torch.softmax(q_logits[0, t], -1)
            pp = torch.softmax(p_logits[0, t], -1)
            if finetune:
                z = [p_loc[0, t, k] + (p_scale[0, t, k] * noise[b, t, k] if finetune_z == "sample" else 0)
                     for k in range(K)]
                z_bar = z
                w = pp
            else:
                z = [q_loc[0, t, k] + q_scale[0, t, k] * noise[b, set_idx[0, t], k] for k in range(K)]
                z_bar = [q_loc[0, t, k] for k in range(K)] if z_stat == "mean" else z
                w = qp
            a = ep[keys.ACTION][0, t]
            for k in range(K):
                (lg, lc, sc, gr), _ = pan(ep[keys.STATE][:, : t + 1], z[k].expand(1, t + 1, Z))
                tot["nll"] = tot["nll"] - w[k] * _log_gmm(lg[0, t], lc[0, t], sc[0, t], gr[0, t], a)
                tot["kl_k"] = tot["kl_k"] + qp[k] * (torch.log(qp[k]) - torch.log(pp[k]))
                if z_term == "kl":
                    for d in range(Z):
                        s1, m1, s2, m2 = q_scale[0, t, k, d], q_loc[0, t, k, d], p_scale[0, t, k, d], p_loc[0, t, k, d]
                        kl = torch.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5
                        tot["kl_z"] = tot["kl_z"] + qp[k] * kl
                else:
                    target = q_loc[0, t, k] if finetune else z_bar[k]
                    tot["kl_z"] = tot["kl_z"] + qp[k].detach() * ((p_loc[0, t, k] - target) ** 2).mean()
            if norm_on == "argmax":
                tot["norm"] = tot["norm"] + (z_bar[int(w.argmax())] ** 2).sum()
            else:
                tot["norm"] = tot["norm"] + sum(w[k] * (z_bar[k] ** 2).sum() for k in range(K))
    mean = {k: v / n_steps for k, v in tot.items()}
    return {"loss_nll": mean["nll"], "loss_kl_k": w_k * mean["kl_k"], "loss_kl_z": w_z * mean["kl_z"],
            "loss_norm": w_n * mean["norm"]}


@pytest.mark.parametrize(
    "cfg_kw,loss_kw",
    [
        ({}, {}),
        ({"q_scale": "learned"}, {"z_term": "kl", "z_stat": "sample"}),
        ({"n_param_sets": 2, "q_scale": "learned"}, {"z_term": "mse", "norm_on": "expected"}),
        ({"subpolicy": "lstm", "n_components": 2}, {"z_term": "kl"}),
        ({}, {"finetune": True, "kl_k_weight": 0.3, "kl_z_weight": 0.2, "z_term": "kl"}),
        ({}, {"finetune": True, "finetune_z": "sample"}),
        ({}, {"finetune": True}),
    ],
)
def test_loss_matches_slow_per_step_per_skill_loop(cfg_kw, loss_kw):
    model, td = _setup(**cfg_kw)
    cfg = model.config
    loss = ParameterizedSkillLoss.from_model(model, **loss_kw)
    if loss_kw.get("finetune"):
        noise = torch.randn(2, 5, cfg.num_skills, cfg.param_dim)
    else:
        noise = torch.randn(2, cfg.n_param_sets, cfg.num_skills, cfg.param_dim)
    out = loss(td, noise=noise)
    kw = {k: v for k, v in loss_kw.items() if k in ("finetune", "z_term", "norm_on", "z_stat", "finetune_z")}
    kw["w_k"], kw["w_z"] = loss_kw.get("kl_k_weight", 0.1), loss_kw.get("kl_z_weight", 0.01)
    ref = _slow_eq4(model, td, noise, **kw)
    for key, value in ref.items():
        assert out[key].item() == pytest.approx(value.item(), rel=1e-4, abs=1e-5), key


def test_padded_steps_contribute_nothing():
    model, td = _setup()
    loss = ParameterizedSkillLoss.from_model(model)
    noise = torch.randn(2, 1, model.config.num_skills, model.config.param_dim)
    a = loss(td, noise=noise)
    td2 = td.clone()
    td2[keys.IMAGE][1, 3:] = 0
    td2[keys.STATE][1, 3:] = 50.0
    td2[keys.ACTION][1, 3:] = 0.3
    b = loss(td2, noise=noise)
    for key in ("loss_nll", "loss_kl_k", "loss_kl_z", "loss_norm", "segment_length"):
        assert torch.allclose(a[key], b[key], atol=1e-6), key
    # ...while a valid step does matter
    td2[keys.ACTION][1, 2, 0] += 0.5
    assert not torch.allclose(loss(td2, noise=noise)["loss_nll"], a["loss_nll"])


def _grads(model, out):
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    return {name: sum(p.grad.abs().sum().item() for p in net.parameters() if p.grad is not None)
            for name, net in model.networks.items()}


def test_pretraining_gradients_reach_every_network():
    model, td = _setup()
    g = _grads(model, ParameterizedSkillLoss.from_model(model)(td))
    assert all(v > 0 for v in g.values()), g


@pytest.mark.parametrize("kl", [0.0, 0.1])
def test_finetune_q_gets_no_gradient(kl):
    model, td = _setup()
    loss = ParameterizedSkillLoss.from_model(model, finetune=True, kl_k_weight=kl, kl_z_weight=kl)
    g = _grads(model, loss(td))
    assert g["q"] == 0.0
    assert g["pi_k"] > 0 and g["pi_z"] > 0 and g["pi_a"] > 0 and g["encoder"] > 0
    if kl == 0.0:
        assert loss(td)["loss_kl_k"].item() == 0.0


def test_gumbel_sampling_runs_and_trains_q():
    model, td = _setup()
    loss = ParameterizedSkillLoss.from_model(model, skill_sampling="gumbel", gumbel_tau=0.5)
    g = _grads(model, loss(td))
    assert g["q"] > 0 and g["pi_a"] > 0


def test_z_noise_only_in_training_mode():
    model, td = _setup()
    loss = ParameterizedSkillLoss.from_model(model, z_noise_std=0.5)
    noise = torch.zeros(2, 1, model.config.num_skills, model.config.param_dim)
    loss.eval()
    a, b = loss(td, noise=noise), loss(td, noise=noise)
    assert torch.equal(a["loss_nll"], b["loss_nll"])
    loss.train()
    torch.manual_seed(3)
    assert not torch.equal(loss(td, noise=noise)["loss_nll"], a["loss_nll"])


def test_set_keys_nested_action_and_mask():
    model, td = _setup()
    noise = torch.randn(2, 1, model.config.num_skills, model.config.param_dim)
    ref = ParameterizedSkillLoss.from_model(model)(td, noise=noise)
    loss = ParameterizedSkillLoss.from_model(model).set_keys(action=("demo", "act"), mask=("demo", "valid"))
    assert model.q.tensor_keys.action == ("demo", "act")
    td2 = td.clone()
    td2["demo", "act"] = td2.pop(keys.ACTION)
    td2["demo", "valid"] = td2.pop(keys.MASK)
    out = loss(td2, noise=noise)
    assert torch.allclose(out["loss_nll"], ref["loss_nll"])
    with pytest.raises(KeyError, match="action"):
        loss(td)
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(actions="x")


def test_errors():
    model, td = _setup()
    with pytest.raises(ValueError, match="z_term"):
        ParameterizedSkillLoss.from_model(model, z_term="wasserstein")
    with pytest.raises(ValueError, match="kl_k_weight"):
        ParameterizedSkillLoss.from_model(model, kl_k_weight=-1)
    loss = ParameterizedSkillLoss.from_model(model)
    with pytest.raises(ValueError, match="noise must have shape"):
        loss(td, noise=torch.zeros(2, 5, 4, 2))
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        loss(td[:, 0])


def test_no_warnings_on_construction(recwarn):
    model, _ = _setup()
    ParameterizedSkillLoss.from_model(model)
    assert not [w for w in recwarn if "annotations" in str(w.message)]


def test_diagnostics_on_known_sequences():
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    k = torch.tensor([[0, 0, 0, 1, 1, 1], [2, 2, 2, 2, 3, 3]])  # padded steps of row 1 switch, must not count
    z = torch.zeros(2, 6, 2)
    z[0, 3:] = 1.0
    d = skill_diagnostics(k, z, mask, 4)
    assert d["segment_length"].item() == pytest.approx(10 / 3)  # 10 valid steps in 3 runs
    assert torch.allclose(d["skill_usage"], torch.tensor([3, 3, 4, 0]) / 10.0)
    assert d["skills_used"].item() == 3
    assert d["z_step_std"].item() == pytest.approx(0.25)  # row 0: std 0.5 in each dim, row 1: 0
    assert d["degenerate_switching"].item() == 0.0 and d["degenerate_constant"].item() == 0.0
    switching = skill_diagnostics(torch.tensor([[0, 1, 0, 1, 0, 1]]), torch.zeros(1, 6, 2), torch.ones(1, 6, dtype=torch.bool), 2)
    assert switching["degenerate_switching"].item() == 1.0 and switching["segment_length"].item() == 1.0
    const = skill_diagnostics(torch.zeros(1, 6, dtype=torch.long), torch.zeros(1, 6, 2), torch.ones(1, 6, dtype=torch.bool), 2)
    assert const["degenerate_constant"].item() == 1.0
    assert const["skill_usage_entropy"].item() == pytest.approx(0.0, abs=1e-6)


def test_loss_metrics_are_detached_and_loss_is_finite():
    model, td = _setup()
    out = ParameterizedSkillLoss.from_model(model)(td)
    for key, v in out.items():
        if key.startswith("loss_"):
            assert torch.isfinite(v)
        else:
            assert not v.requires_grad, key


@pytest.mark.slow
def test_pretraining_discovers_the_phase_boundary_of_two_phase_demos():
    """π^A sees only random proprio, so it must read the phase from (k, z): q should switch skill at t = 10."""
    torch.manual_seed(0)
    cfg = tiny_skill_config(image_keys=(), q_hidden=32, prior_hidden=32, lstm_hidden=32, subpolicy_mlp=(32,),
                            q_head_hidden=(32,), prior_head_hidden=(32,))
    model = make_skill_model(cfg)
    B, T = 12, 20
    td = tiny_skill_batch(B, T, config=cfg, lengths=[T] * B)
    c = torch.tensor([0.8, -0.5, 0.3])[td[keys.TASK_ID][:, 0, 0]]
    arm = torch.zeros(B, T, 6)
    arm[:, :10, 0] = c[:, None]
    arm[:, 10:, 1] = -c[:, None]
    grip = torch.ones(B, T, 1)
    grip[:, :10] = -1
    td[keys.ACTION] = torch.cat([arm + 0.05 * torch.randn_like(arm), grip], -1)
    loss = ParameterizedSkillLoss.from_model(model)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    first = None
    for _ in range(300):
        out = loss(td)
        first = out["nll"] if first is None else first
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    assert out["nll"] < first - 10
    with torch.no_grad():
        k = model.infer_skills(td.clone())["posterior", "skill", "index"]
    switched = (k[:, 11:] != k[:, :1]).all(-1) & (k[:, :1] == k[:, 1:3]).all(-1)
    assert switched.float().mean() >= 0.75, k
    assert out["degenerate_switching"] == 0 and out["degenerate_constant"] == 0


def test_prev_action_conditioning_trains_all_networks():
    model, td = _setup(prior_prev_action=True)
    g = _grads(model, ParameterizedSkillLoss.from_model(model)(td))
    assert all(v > 0 for v in g.values()), g


def test_switch_prior_is_the_probability_of_a_skill_change_between_steps():
    """loss_switch = w · mean over consecutive valid step pairs of 1 − Σ_k q(k_t) q(k_{t−1}), computed pair by pair
    from q's own logits; it is absent by default and in finetuning."""
    model, td = _setup()
    noise = torch.randn(2, 1, model.config.num_skills, model.config.param_dim)
    out = ParameterizedSkillLoss.from_model(model, switch_weight=0.3)(td.clone(), noise=noise)
    seq = td.clone()
    model.encoder(seq)
    model.q(seq)
    q = torch.softmax(seq[model.q.tensor_keys.logits], -1)
    terms = []
    for b, n in enumerate(LENGTHS):
        for t in range(1, n):
            terms.append(1 - sum(float(q[b, t, k] * q[b, t - 1, k]) for k in range(model.config.num_skills)))
    assert float(out["loss_switch"]) == pytest.approx(0.3 * sum(terms) / len(terms), rel=1e-5)
    assert "loss_switch" not in ParameterizedSkillLoss.from_model(model)(td.clone(), noise=noise).keys()
    assert "loss_switch" not in ParameterizedSkillLoss.from_model(model, switch_weight=0.3, finetune=True)(td.clone()).keys()
