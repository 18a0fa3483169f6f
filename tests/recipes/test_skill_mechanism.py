"""Paper A's mechanism, on real robosuite demos: the skills are used, and they match the expert's phases.

A short pretraining (the cpu preset's model, a few hundred steps) on scripted demos of three tasks.

* DEPS's Markov compressed subpolicy (Z = 2): q commits to skills, π^A needs z (zeroing it or giving it another
  skill's z costs > 0.5 nats per step), and the segmentation agrees with the expert phases far better than a random
  segmentation with the same segment lengths.
* The default (the paper's LSTM π^A on standardised proprio, Z = 8, q's std fixed at DEPS's 1/100): q commits,
  another skill's z hurts and the phases match. Zeroing z is not asserted: the LSTM recovers part of the phase from
  the history, so a zero z (which is no skill's z) can cost less than 0.5 nats.
* The broken version (the pre-issue default: LSTM, Z = 2, a learned q std): π^A reads the phase from the proprio
  history and ignores z, the z ablations change nothing (degenerate mode (ii) of §3.5).

Both directions are asserted, so the checks can be seen to fail on the broken model.
"""
import pytest
import torch

from torchrl_skills.recipes import pretrain_skills
from torchrl_skills.utils.training import DataConfig, LogConfig, OptimConfig

TASKS = ["robosuite/Lift", "robosuite/Stack", "robosuite/PickPlaceCan"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from torchrl_skills.envs.collect import collect_dataset

    root = tmp_path_factory.mktemp("mechanism") / "demos"
    collect_dataset(root, TASKS, 4, cameras=(), seed=0, horizon=300, progress=False)
    return root


def _pretrain(root, run_dir, **model_overrides):
    cfg = pretrain_skills.cpu()
    cfg.data = DataConfig(root=str(root), batch_size=4, tasks=TASKS)
    cfg.optim = OptimConfig(epochs=80, lr=2e-3, checkpoint_every=80, grad_clip=1.0, num_threads=1, seed=0)
    cfg.log = LogConfig(run_dir=str(run_dir), backend="none")
    cfg.segmentation_demos = 0
    for name, value in model_overrides.items():
        setattr(cfg.model, name, value)
    cfg.model.__post_init__()
    return pretrain_skills.main(cfg)["segments"]


def _checks(seg, log_k):
    mech, vp = seg["mechanism"], seg["vs_phases"]
    return {
        "posterior under log K": mech["posterior_entropy"] < 0.85 * log_k,
        "zeroing z hurts": mech["delta_zero_z"] > 0.5,
        "another skill's z hurts": mech["delta_swap_skill"] > 0.5,
        "NMI beats random": vp["nmi"] > vp["random_nmi_mean"] + 3 * max(vp["random_nmi_std"], 0.01),
    }


def test_markov_subpolicy_uses_skills_that_match_the_phases(demos, tmp_path):
    torch.manual_seed(0)
    seg = _pretrain(demos, tmp_path / "markov", subpolicy="markov", param_dim=2)
    checks = _checks(seg, seg["mechanism"]["log_k"])
    assert all(checks.values()), (checks, seg["mechanism"], seg["vs_phases"])


def test_default_lstm_subpolicy_uses_skills_that_match_the_phases(demos, tmp_path):
    torch.manual_seed(0)
    seg = _pretrain(demos, tmp_path / "default")
    model = pretrain_skills.cpu().model
    assert (model.subpolicy, model.param_dim, model.q_scale) == ("lstm", 8, "fixed")  # the default is what is tested
    checks = _checks(seg, seg["mechanism"]["log_k"])
    checks.pop("zeroing z hurts")
    assert all(checks.values()), (checks, seg["mechanism"], seg["vs_phases"])


def test_lstm_subpolicy_fails_the_mechanism_checks(demos, tmp_path):
    """The broken version: the paper's LSTM π^A (the pre-issue cpu default) with the old learned q std. z does
    not matter to it (zeroing or swapping z changes its NLL by well under 0.5 nats, against > 5 nats for the Markov
    head on the same data). On these 12 demos its q is not uniform either (entropy between 0.7 and 0.85 log K; it was 0.996
    log K on the 48 demos of the old cpu preset) and its argmax segmentation beats a random one on NMI, so at this
    size only the z ablations tell the degenerate model apart; the test asserts exactly that."""
    torch.manual_seed(0)
    seg = _pretrain(demos, tmp_path / "lstm", subpolicy="lstm", subpolicy_mlp=(128,), q_scale="learned", param_dim=2)
    checks = _checks(seg, seg["mechanism"]["log_k"])
    assert not checks["zeroing z hurts"] and not checks["another skill's z hurts"], (checks, seg["mechanism"])
