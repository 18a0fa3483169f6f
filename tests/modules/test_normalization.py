"""Input normalisation is part of the model: statistics from the training demos, in the checkpoint, applied to
every network input in training, acting and finetuning alike."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.modules.bc import BCModelConfig, make_bc_model
from torchrl_skills.modules.normalization import MIN_STD, InputNormalizer, fit_input_normalization, input_statistics
from torchrl_skills.modules.skills import ACTION_LOC, PRIOR_LOC, POSTERIOR_LOC, make_skill_model
from torchrl_skills.testing import write_multitask_demos
from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config


def _offset_demos(root):
    from torchrl_skills.data import DemoDataset

    write_multitask_demos(root, per_task=2)
    return DemoDataset.open(root)


def test_statistics_are_the_demos_per_dimension_mean_and_std(tmp_path):
    ds = _offset_demos(tmp_path / "demos")
    x = np.concatenate([ds.episode(e)[keys.STATE].numpy() for e in ds.episode_ids]).astype(np.float64)
    mean, std = input_statistics(ds, keys.STATE)
    np.testing.assert_allclose(mean.numpy(), x.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(std.numpy(), x.std(0), rtol=1e-5, atol=1e-6)


def test_normalizer_formula_constant_dims_and_bad_statistics():
    norm = InputNormalizer(3, key="x")
    x = torch.tensor([[2.0, -1.0, 7.0]])
    assert torch.equal(norm(x), x)  # identity before fitting
    norm.set_statistics(torch.tensor([1.0, 1.0, 5.0]), torch.tensor([0.5, MIN_STD / 10, 2.0]))
    expected = torch.tensor([[(2.0 - 1.0) / 0.5, -1.0 - 1.0, (7.0 - 5.0) / 2.0]])  # the constant dim is only centred
    assert torch.allclose(norm(x), expected)
    assert bool(norm.fitted)
    with pytest.raises(ValueError, match="non-finite"):
        norm.set_statistics(torch.tensor([float("nan"), 0.0, 0.0]), torch.ones(3))
    with pytest.raises(ValueError, match="expected \\(3,\\)"):
        norm.set_statistics(torch.zeros(2), torch.ones(2))
    with pytest.raises(ValueError, match="input has 2 dims"):
        norm(torch.zeros(1, 2))


def test_every_skill_network_input_is_standardised():
    """q, π^K, π^Z and π^A of a model with fitted normalizers give exactly what the same weights give without
    normalisation on inputs standardised by hand."""
    cfg = tiny_skill_config(image_keys=(), object_state_dim=5)
    torch.manual_seed(0)
    normed = make_skill_model(cfg)
    torch.manual_seed(0)
    plain = make_skill_model(tiny_skill_config(image_keys=(), object_state_dim=5, normalize_inputs=False))
    missing, unexpected = plain.load_state_dict(normed.state_dict(), strict=False)
    assert not missing and unexpected and all("state_norm" in m for m in unexpected)
    g = torch.Generator().manual_seed(1)
    s_mean, s_std = torch.randn(9, generator=g) * 2, torch.rand(9, generator=g) + 0.1
    o_mean, o_std = torch.randn(5, generator=g), torch.rand(5, generator=g) + 0.1
    normed.encoder.state_norm.set_statistics(s_mean, s_std)
    normed.encoder.object_state_norm.set_statistics(o_mean, o_std)
    normed.pi_a.net.state_norm.set_statistics(s_mean, s_std)
    td = tiny_skill_batch(2, 6, config=cfg)
    td[keys.SKILL_PARAM] = torch.randn(2, 6, 2)
    by_hand = td.clone()
    by_hand[keys.STATE] = (td[keys.STATE] - s_mean) / s_std
    by_hand[keys.OBJECT_STATE] = (td[keys.OBJECT_STATE] - o_mean) / o_std
    outs = []
    for model, batch in ((normed, td.clone()), (plain, by_hand)):
        with torch.no_grad(), set_recurrent_mode(True):
            model.encoder(batch)
            model.q(batch)
            model.pi_k(batch)
            model.pi_z(batch)
            model.pi_a(batch)
        outs.append(batch)
    for key in (keys.FEATURE, POSTERIOR_LOC, PRIOR_LOC, ACTION_LOC):
        assert torch.allclose(outs[0][key], outs[1][key], atol=1e-5), key
    # π^A really reads the standardised state: shifting the raw state by its std moves its input by exactly 1
    c0 = normed.pi_a.net.compress(td[keys.STATE], td[keys.SKILL_PARAM])
    c1 = plain.pi_a.net.compress(by_hand[keys.STATE], by_hand[keys.SKILL_PARAM])
    assert torch.allclose(c0, c1, atol=1e-6)


def test_fit_sets_every_normalizer_once_and_finetuning_keeps_them(tmp_path):
    ds = _offset_demos(tmp_path / "demos")
    model = make_skill_model(tiny_skill_config(image_keys=(), object_state_dim=23, num_tasks=4))
    norms = [m for m in model.modules() if isinstance(m, InputNormalizer)]
    assert {str(m.key) for m in norms} == {str(keys.STATE), str(keys.OBJECT_STATE)} and len(norms) == 3
    fitted = fit_input_normalization(model, ds)
    mean, std = input_statistics(ds, keys.STATE)
    assert torch.allclose(model.pi_a.net.state_norm.mean, mean) and fitted[str(keys.STATE)]["std"][0] == round(
        float(std[0]), 5)
    # a second dataset (finetuning demos) changes nothing: the pretraining statistics stay
    other = ds.filter(tasks=["Lift"])
    before = {k: v.clone() for k, v in model.state_dict().items() if "norm" in k}
    assert fit_input_normalization(model, other) == {}
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items() if "norm" in k)
    assert set(before) <= set(model.state_dict())  # the statistics are in the state dict, hence the checkpoint


def test_bc_and_prise_encoders_are_normalised(tmp_path):
    from torchrl_skills.modules.prise import PriseModelConfig, make_prise_model

    ds = _offset_demos(tmp_path / "demos")
    bc = make_bc_model(BCModelConfig(image_keys=(), object_state_dim=23, num_tasks=4, lstm_hidden=8, head_hidden=(8,)))
    prise = make_prise_model(PriseModelConfig(camera="conv", image_keys=(), object_state_dim=23, num_tasks=4,
                                              latent_dim=8, history=2, transformer_layers=1, transformer_heads=2,
                                              transformer_ff=8, hidden_dim=8, num_codes=4, decoder_hidden=(8,),
                                              token_hidden=(8,)))
    for model in (bc, prise):
        assert set(fit_input_normalization(model, ds)) == {str(keys.STATE), str(keys.OBJECT_STATE)}
        assert any(k.endswith("state_norm.mean") for k in model.state_dict())


@pytest.mark.parametrize("subpolicy", ["markov", "lstm"])
def test_pretrained_checkpoint_acts_as_it_trained_after_load(tmp_path, subpolicy):
    """pretrain-skills (normalisation on by default) → checkpoint → load: the loaded model holds the demos'
    statistics, and its step-by-step acting chain gives the sequence-mode π^K / π^Z / π^A outputs of the model
    that was trained, on a demo's raw observations."""
    from torchrl_skills.modules.skills import make_skill_actor
    from torchrl_skills.recipes import finetune_skills, pretrain_skills
    from torchrl_skills.data import DemoDataset

    root = write_multitask_demos(tmp_path / "demos", per_task=2)
    cfg = pretrain_skills.smoke()
    cfg.data.root, cfg.log.run_dir, cfg.segmentation_demos = str(root), str(tmp_path / "run"), 0
    cfg.model.subpolicy = subpolicy
    pretrain_skills.main(cfg)
    model, _ = finetune_skills.load_skill_model(tmp_path / "run")
    ds = DemoDataset.open(root)
    mean, std = input_statistics(ds, keys.STATE)
    assert torch.allclose(model.encoder.state_norm.mean, mean) and torch.allclose(model.pi_a.net.state_norm.std, std)
    model.eval()
    ep = ds.episode(ds.episode_ids[0])
    T = ep.shape[0]
    seq = TensorDict({k: ep.get(k)[None] for k in (keys.STATE, keys.OBJECT_STATE, keys.TASK_ID)}, [1, T])
    with torch.no_grad(), set_recurrent_mode(True):
        model.encoder(seq)
        model.pi_k(seq)
        model.pi_z(seq)
    actor = make_skill_actor(model, deterministic=True)
    cur = None
    with torch.no_grad():
        for t in range(T):
            step = TensorDict({k: ep.get(k)[t:t + 1] for k in (keys.STATE, keys.OBJECT_STATE, keys.TASK_ID)}, [1])
            step[keys.IS_INIT] = torch.tensor([[t == 0]])
            if cur is not None:
                step[keys.RECURRENT_STATE] = cur["next", keys.RECURRENT_STATE]
            cur = actor(step)
            assert torch.allclose(cur[PRIOR_LOC], seq[PRIOR_LOC][:, t], atol=1e-5), t
            k = cur[keys.SKILL_INDEX]
            assert torch.allclose(cur[keys.SKILL_PARAM], seq[PRIOR_LOC][0, t, k], atol=1e-5), t
    if subpolicy != "markov":
        return
    # and the chain's π^A input is the normalised proprio: the same action as π^A on (s - mean) / std by hand
    z = cur[keys.SKILL_PARAM]
    s = ep.get(keys.STATE)[T - 1:T]
    net = model.pi_a.net
    w = net.w(z).unflatten(-1, (net.markov_dim, net.state_dim + 1))
    s1 = torch.cat([(s - mean) / std, torch.ones(1, 1)], -1)
    c = torch.tanh((w * s1.unsqueeze(-2)).sum(-1))
    assert torch.allclose(net.compress(s, z), c, atol=1e-6)


def test_checkpoints_from_before_normalisation_still_load(tmp_path):
    """A checkpoint whose stored model config has no normalize_inputs field (written before it existed) loads as
    a raw-input model."""
    from torchrl_skills.recipes import finetune_skills, pretrain_skills

    root = write_multitask_demos(tmp_path / "demos", per_task=1)
    cfg = pretrain_skills.smoke()
    cfg.model.normalize_inputs = False
    cfg.data.root, cfg.log.run_dir, cfg.segmentation_demos, cfg.optim.epochs = str(root), str(tmp_path / "run"), 0, 1
    out = pretrain_skills.main(cfg)
    payload = torch.load(out["checkpoint"], weights_only=False)
    del payload["model_config"]["normalize_inputs"]
    torch.save(payload, out["checkpoint"])  # as written before normalisation (and before checkpoint digests)
    from torchrl_skills.utils.checkpoint import digest_path

    digest_path(out["checkpoint"]).unlink()
    model, loaded = finetune_skills.load_skill_model(tmp_path / "run")
    assert model.pi_a.net.state_norm is None and model.encoder.state_norm is None
    assert model.config.normalize_inputs is False
