"""Acting diagnostics: teacher-forced scores and π^A's use of the state, checked against step-by-step loops."""
import math

import pytest
import torch
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.evaluation.acting import (
    bc_acting_diagnostics, segment_pooled_std, skill_acting_diagnostics, state_use_checks,
)
from torchrl_skills.modules.bc import BCModelConfig, make_bc_model
from torchrl_skills.modules.heads import GMMGripperDistribution
from torchrl_skills.modules.skills import make_skill_model
from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config


def _slow_pooled_std(x, seg, mask):
    """Per episode, walk the steps, cut at every label change, and pool the squared deviations by hand."""
    ss, n = 0.0, 0
    for b in range(x.shape[0]):
        runs, cur = [], []
        for t in range(x.shape[1]):
            if not mask[b, t]:
                continue
            if cur and seg[b, t] != seg[b, t - 1]:
                runs.append(cur)
                cur = []
            cur.append(x[b, t].double())
        if cur:
            runs.append(cur)
        for run in runs:
            v = torch.stack(run)
            ss += float(((v - v.mean(0)) ** 2).sum(0).mean())
            n += len(run)
    return math.sqrt(ss / n)


def test_segment_pooled_std_matches_a_loop_over_segments():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 11, 4, generator=g)
    seg = torch.randint(0, 3, (3, 11), generator=g)
    mask = torch.arange(11) < torch.tensor([[11], [7], [3]])
    assert segment_pooled_std(x, seg, mask) == pytest.approx(_slow_pooled_std(x, seg, mask), rel=1e-9)
    # a constant inside every segment has no spread
    assert segment_pooled_std(seg.unsqueeze(-1).float(), seg, mask) == 0.0


def _mode(pia_net, state, z):
    (logits, loc, scale, grip), _ = pia_net(state, z)
    return GMMGripperDistribution(logits, loc, scale, grip).deterministic_sample


def test_teacher_forced_scores_match_a_step_by_step_computation():
    torch.manual_seed(0)
    model = make_skill_model(tiny_skill_config(image_keys=(), n_components=1))
    td = tiny_skill_batch(3, 8, config=model.config, lengths=[8, 5, 7])
    out = skill_acting_diagnostics(model, [td.clone()])
    # the q path and the prior path, one step at a time, from the networks' own outputs
    seq = td.clone()
    with torch.no_grad(), set_recurrent_mode(True):
        model.encoder(seq)
        model.q(seq)
        model.pi_k(seq)
        model.pi_z(seq)
    qk, pk, pz = model.q.tensor_keys, model.pi_k.tensor_keys, model.pi_z.tensor_keys
    err = {"q": [], "prior": []}
    grip = {"q": [], "prior": []}
    sat, agree = [], []
    net = model.pi_a.net
    for b in range(3):
        for t in range(int(td[keys.MASK][b].sum())):
            s, a = td[keys.STATE][b, t], td[keys.ACTION][b, t]
            kq, kp = int(seq[qk.logits][b, t].argmax()), int(seq[pk.logits][b, t].argmax())
            agree.append(kq == kp)
            for name, z in (("q", seq[qk.loc][b, t, kq]), ("prior", seq[pz.loc][b, t, kp])):
                with torch.no_grad():
                    m = _mode(net, s, z)
                err[name].append(float(((m[:6] - a[:6]) ** 2).mean()))
                grip[name].append(bool((m[6] > 0) == (a[6] > 0)))
            with torch.no_grad():
                c = net.compress(s, seq[qk.loc][b, t, kq])
            sat.append(float((c.abs() > 0.99).float().mean()))
    assert out["steps"] == 20
    for name in ("q", "prior"):
        assert out[f"{name}_arm_mse"] == pytest.approx(sum(err[name]) / 20, rel=1e-5)
        assert out[f"{name}_gripper_agreement"] == pytest.approx(sum(grip[name]) / 20)
    assert out["prior_skill_agreement"] == pytest.approx(sum(agree) / 20)
    assert out["c_saturated"] == pytest.approx(sum(sat) / 20)
    assert out["gripper_open_fraction"] == pytest.approx(float((td[keys.ACTION][..., 6] <= 0)[td[keys.MASK]].float().mean()))


def _state_blind(model):
    """π^A's compression with W(z) ≡ 0 on the state columns: c = tanh(bias(z)), constant while z is."""
    net = model.pi_a.net
    last = net.w[-1]
    S = net.state_dim
    with torch.no_grad():
        w = last.weight.view(net.markov_dim, S + 1, -1)
        b = last.bias.view(net.markov_dim, S + 1)
        w[:, :S] = 0
        b[:, :S] = 0
    return model


def _fitted_model(td, steps=300):
    """A tiny skill model fitted by the ELBO to demos whose action is a function of the proprio."""
    from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss

    torch.manual_seed(0)
    model = make_skill_model(tiny_skill_config(image_keys=(), n_components=1, markov_dim=3, compression_hidden=(32,),
                                               subpolicy_mlp=(32,)))
    loss = ParameterizedSkillLoss.from_model(model)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(steps):
        out = loss(td.clone())
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    return model


def _state_driven_batch():
    td = tiny_skill_batch(4, 12, config=tiny_skill_config(image_keys=()))
    s = td[keys.STATE]
    td[keys.ACTION] = torch.cat([torch.tanh(s[..., :6] - s[..., 1:7]), torch.sign(s[..., 8:9] + 1e-3)], -1)
    return td


def test_state_use_check_fails_on_a_state_blind_subpolicy():
    """The check passes a π^A fitted to demos whose action follows the proprio, and fails the same π^A made
    state-blind (constant c): its action is then constant inside every skill segment of q."""
    td = _state_driven_batch()
    model = _fitted_model(td)
    healthy = skill_acting_diagnostics(model, [td.clone()])
    assert all(state_use_checks(healthy).values()), healthy
    blind = skill_acting_diagnostics(_state_blind(model), [td.clone()])
    assert blind["c_segment_std"] == pytest.approx(0.0, abs=1e-6)
    assert blind["action_segment_std"] == pytest.approx(0.0, abs=1e-6) and blind["demo_action_segment_std"] > 0.3
    assert not state_use_checks(blind)["action varies within skills"]


def test_saturated_compression_fails_the_check():
    torch.manual_seed(0)
    model = make_skill_model(tiny_skill_config(image_keys=(), n_components=1, normalize_inputs=False))
    td = tiny_skill_batch(4, 12, config=model.config)
    td[keys.STATE] = td[keys.STATE] * 0.01 + 50.0  # raw proprio far from 0 with a tiny spread
    diag = skill_acting_diagnostics(model, [td])
    assert diag["c_saturated"] > 0.5 and not state_use_checks(diag)["c not saturated"]


def test_bc_diagnostics_match_the_actors_mode():
    torch.manual_seed(0)
    cfg = BCModelConfig(image_keys=(), num_tasks=3, task_embed_dim=4, lstm_hidden=8, head_hidden=(8,), n_components=2)
    actor = make_bc_model(cfg)
    td = tiny_skill_batch(2, 6, config=tiny_skill_config(image_keys=()), lengths=[6, 4])
    out = bc_acting_diagnostics(actor, [td.clone()])
    with torch.no_grad(), set_recurrent_mode(True):
        mode = actor.get_dist(td.clone()).deterministic_sample
    m = td[keys.MASK]
    a = td[keys.ACTION]
    assert out["steps"] == 10
    assert out["arm_mse"] == pytest.approx(float(((mode[..., :6] - a[..., :6]) ** 2).mean(-1)[m].mean()), rel=1e-5)
    assert out["gripper_agreement"] == pytest.approx(float(((mode[..., 6] > 0) == (a[..., 6] > 0))[m].float().mean()))
