"""The study's library pieces on synthetic data: pretraining objectives, BC modes, selection, tables, plots."""
from __future__ import annotations

import csv
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.testing import make_dataset
from torchrl_skills.utils import study

SMOKE = dict(widths=(8, 16), blocks_per_stage=1, latent_dim=16)


@pytest.fixture(autouse=True)
def _one_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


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
    if mode in ("lpft", "random"):
        assert out["best_step"] >= 3, "LP-FT candidates: the probe's end and the finetuning phase"
    if mode in ("frozen", "state"):
        assert out["best_step"] <= 3, "head-only modes run the head phase only"
    if enc is not None:
        torch.testing.assert_close(enc.fc_loc.weight, before)  # the caller's encoder is never changed
        trained = not torch.equal(out["encoder"].fc_loc.weight, before)
        finetuned = mode == "finetune" or (mode in ("lpft", "random") and out["best_step"] > 3)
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
