"""The study's library pieces on synthetic data: pretraining objectives, BC modes, selection, tables, plots."""
from __future__ import annotations

import csv
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.testing import make_dataset
from torchrl_skills import studies as study

SMOKE = dict(widths=(8, 16), blocks_per_stage=1, latent_dim=16)


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("vid") / "ds", 4, lengths=[12, 12, 11, 12], image_size=16,
                        state_dim=4, object_dim=6, action_dim=4)


@pytest.mark.parametrize("objective", study.OBJECTIVES)
def test_pretrain_each_objective_trains_and_resumes(objective, videos, tmp_path):
    ckpt = tmp_path / "enc.pt"
    kw = dict(image_size=16, **SMOKE, steps=2, batch_frames=8, seed=0)
    enc, info = study.pretrain_encoder(objective, videos, ckpt, **kw)
    assert not info["loaded"] and math.isfinite(info["final_loss"])
    torch.manual_seed(0)
    from torchrl_skills.modules import FitVidEncoder

    fresh = FitVidEncoder(image_size=16, **SMOKE, variational=True)
    assert not torch.equal(fresh.fc_loc.weight, enc.fc_loc.weight), "pretraining must change the encoder"
    again, info2 = study.pretrain_encoder(objective, videos, ckpt, **kw)
    assert info2["loaded"]
    torch.testing.assert_close(again.fc_loc.weight, enc.fc_loc.weight)


def _steps(n, seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        keys.IMAGE: torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8, generator=g),
        keys.STATE: torch.randn(n, 4, generator=g),
        keys.OBJECT_STATE: torch.randn(n, 6, generator=g),
        keys.ACTION: torch.rand(n, 4, generator=g) * 2 - 1,
    }, [n])


@pytest.mark.parametrize("mode", ["frozen", "lpft", "finetune", "state", "random"])
def test_bc_modes_touch_the_right_parameters(mode):
    from torchrl_skills.modules import FitVidEncoder

    torch.manual_seed(0)
    enc = None if mode == "state" else FitVidEncoder(image_size=16, **SMOKE)
    before = None if enc is None else enc.fc_loc.weight.clone()
    out = study.train_bc_policy(mode, _steps(24, 0), _steps(8, 1), encoder=enc, hidden=(16,), steps=3, batch_size=8,
                                finetune_steps=3, finetune_batch_size=4, num_checkpoints=2, seed=0)
    assert math.isfinite(out["val_mse"]) and out["best_step"] is not None
    steps, phases = [c[0] for c in out["val_curve"]], [c[1] for c in out["val_curve"]]
    if mode in ("lpft", "random"):
        # selection covers the whole run: 2 candidates in the probe phase, 2 in the finetuning phase
        assert steps == [2, 3, 5, 6] and phases == ["head", "head", "finetune", "finetune"]
        assert out["probe_val_mse"] == out["val_curve"][1][2]
    elif mode == "finetune":
        assert steps == [2, 3] and phases == ["finetune"] * 2 and math.isnan(out["probe_val_mse"])
    else:
        assert steps == [2, 3] and phases == ["head"] * 2, "head-only modes run the head phase only"
    best = min(out["val_curve"], key=lambda c: c[2])
    assert (out["best_step"], out["best_phase"], out["val_mse"]) == tuple(best)
    if enc is not None:
        torch.testing.assert_close(enc.fc_loc.weight, before)  # the caller's encoder is never changed
        trained = not torch.equal(out["encoder"].fc_loc.weight, before)
        finetuned = out["best_phase"] == "finetune"
        assert trained == finetuned, "the returned encoder changed exactly when a finetuned checkpoint was kept"
    policy = study.make_eval_policy(out)
    td = _steps(1, 2)[0].exclude(keys.ACTION)  # an unbatched env step
    assert policy(td)[keys.ACTION].shape == (4,)


def test_bc_errors():
    with pytest.raises(ValueError, match="unknown BC mode"):
        study.train_bc_policy("linear", _steps(4, 0), _steps(4, 1), encoder=None, hidden=(8,), steps=1,
                              batch_size=2, finetune_steps=1, finetune_batch_size=2)
    with pytest.raises(ValueError, match="encoder=None exactly"):
        study.train_bc_policy("frozen", _steps(4, 0), _steps(4, 1), encoder=None, hidden=(8,), steps=1,
                              batch_size=2, finetune_steps=1, finetune_batch_size=2)


def test_aggregate_csv_and_plot(tmp_path):
    recs = [
        {"magnitude": "in-dist", "objective": "vae", "mode": "frozen", "num_demos": 5, "kept_successes": [0.2, 0.4]},
        {"magnitude": "in-dist", "objective": "vae", "mode": "frozen", "num_demos": 10, "kept_successes": [0.6, 0.8]},
        {"magnitude": "shift-1", "objective": "vae", "mode": "lpft", "num_demos": 5, "kept_successes": [1.0, 0.0]},
        {"magnitude": study.REFERENCE_MAGNITUDE, "objective": "state", "mode": "scratch", "num_demos": 5,
         "kept_successes": [0.9]},
    ]
    rows = {(r["magnitude"], r["mode"]): r for r in study.aggregate_results(recs)}
    pooled = rows[("in-dist", "frozen")]
    assert pooled["num_samples"] == 4 and pooled["demo_counts"] == "5+10"
    assert pooled["success_mean"] == pytest.approx(0.5)
    # standard error by direct computation: sample std / sqrt(n)
    vals = [0.2, 0.4, 0.6, 0.8]
    sd = math.sqrt(sum((v - 0.5) ** 2 for v in vals) / 3)
    assert pooled["success_se"] == pytest.approx(sd / 2)
    assert study.aggregate_results(recs, demo_counts=[10])[0]["num_samples"] == 2
    path = study.write_csv(list(rows.values()), tmp_path / "s.csv")
    with open(path) as f:
        assert len(list(csv.DictReader(f))) == 3
    png = study.plot_shift_results(list(rows.values()), tmp_path / "f.png", magnitudes=["in-dist", "shift-1"])
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_cell_store_rejects_garbage(tmp_path):
    store = study.CellStore(tmp_path)
    cell = study.Cell("in-dist", "vae", "frozen", 5)
    store.root.mkdir(parents=True)
    store.path(cell).write_text("{not json")
    with pytest.raises(ValueError, match="delete the file"):
        store.load(cell)
    with pytest.raises(ValueError, match="at least one"):
        study.mean_se([])


def test_pretraining_levels_off_resumes_and_keeps_candidates(videos, tmp_path):
    ckpt = tmp_path / "enc.pt"
    kw = dict(image_size=16, **SMOKE, steps=40, batch_frames=8, seed=0, eval_every=2, num_candidates=3)
    # patience=1 with an unreachable min_delta: the first evaluation that does not improve by 1000 % stops the run
    enc, info = study.pretrain_encoder("vae", videos, ckpt, patience=1, min_delta=10.0, **kw)
    assert info["stopped_early"] and info["steps"] == 4, info["curve"]
    assert [c[0] for c in info["curve"]] == [2, 4] and all(math.isfinite(c[2]) for c in info["curve"])
    assert sorted(info["candidates"]) == [2, 4]
    assert (tmp_path / "enc_curve.png").read_bytes()[:4] == b"\x89PNG"
    again, info2 = study.pretrain_encoder("vae", videos, ckpt, patience=1, min_delta=10.0, **kw)
    assert info2["loaded"] and info2["curve"] == info["curve"] and sorted(info2["candidates"]) == [2, 4]
    # without patience it runs every step; candidates are thinned to 3, the last always kept
    enc3, info3 = study.pretrain_encoder("vae", videos, tmp_path / "full.pt", **{**kw, "steps": 12})
    assert not info3["stopped_early"] and info3["steps"] == 12
    assert len(info3["candidates"]) == 3 and max(info3["candidates"]) == 12
    torch.testing.assert_close(info3["candidates"][12]["fc_loc.weight"], enc3.fc_loc.weight)


def test_probe_selection_picks_the_lowest_probe_mse(videos, tmp_path):
    from torchrl_skills.modules import FitVidEncoder

    _, info = study.pretrain_encoder("vae", videos, tmp_path / "e.pt", image_size=16, **SMOKE, steps=6,
                                     batch_frames=8, seed=0, eval_every=2)
    enc = FitVidEncoder(image_size=16, **SMOKE, variational=True)
    train, val = _steps(32, 0), _steps(16, 1)
    out = study.select_encoder_by_probe(enc, info["candidates"], train, val, steps=4, batch_size=8, hidden=(8,))
    scores = out["probe_mse_by_step"]
    assert sorted(scores) == sorted(info["candidates"]) and out["probe_mse"] == min(scores.values())
    assert scores[out["step"]] == out["probe_mse"]
    torch.testing.assert_close(enc.fc_loc.weight, info["candidates"][out["step"]]["fc_loc.weight"])
    # the probe is deterministic, so re-scoring the chosen snapshot gives the same figure
    assert study.probe_mse(enc, train, val, steps=4, batch_size=8, hidden=(8,)) == pytest.approx(out["probe_mse"])
    with pytest.raises(ValueError, match="no candidate snapshots"):
        study.select_encoder_by_probe(enc, {}, train, val)
