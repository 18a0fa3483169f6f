import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ToyVLAEnv, TransformedEnv

from torchrl_skills import keys
from torchrl_skills.utils.training import (
    LogConfig, OptimConfig, PadObservation, checkpoint_path, fit, fit_model, load_model_checkpoint, resolve_checkpoint,
    results_from_history, start_run, sum_losses,
)


class _Quadratic(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(3))

    def forward(self, td):
        noise = torch.randn(3) * 0.1  # consumes the RNG, so resume must restore it
        return TensorDict({"loss_sq": ((self.w - td["x"] + noise) ** 2).mean(), "metric": self.w.sum().detach()}, [])


def _batches(epoch):
    g = torch.Generator().manual_seed(epoch)
    return [TensorDict({"x": torch.randn(4, 3, generator=g)}, [4]) for _ in range(3)]


def _run(ckpt_dir, epochs, hook=None):
    torch.manual_seed(0)
    model = _Quadratic()
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    out = fit(model, opt, _batches, epochs=epochs, ckpt_dir=ckpt_dir, modules={"m": model}, on_epoch_end=hook)
    return model, out


def test_fit_resumes_after_kill_exactly(tmp_path):
    full, _ = _run(tmp_path / "a", 4)

    class Killed(RuntimeError):
        pass

    def kill_at_3(epoch, metrics):
        if epoch == 3:
            raise Killed
        return {"success_rate": 0.5}

    with pytest.raises(Killed):
        _run(tmp_path / "b", 4, hook=kill_at_3)
    # the checkpoint is written before the evaluation: the crash in epoch 3's evaluation keeps epoch 3's training
    assert checkpoint_path(tmp_path / "b", 3).is_file() and not checkpoint_path(tmp_path / "b", 4).is_file()
    resumed, out = _run(tmp_path / "b", 4)
    assert out["resumed_from"] == 3 and out["epoch"] == 4
    assert [h["epoch"] for h in out["history"]] == [1, 2, 3, 4]
    assert out["history"][0]["success_rate"] == 0.5  # history of the killed run survives
    assert "success_rate" not in out["history"][2]  # epoch 3's evaluation never finished
    assert torch.allclose(resumed.w, full.w)
    # a finished run does nothing more
    again, out2 = _run(tmp_path / "b", 4)
    assert out2["resumed_from"] == 4 and torch.allclose(again.w, full.w)
    assert resolve_checkpoint(tmp_path / "b") == checkpoint_path(tmp_path / "b", 4)
    assert resolve_checkpoint(tmp_path / "b", 2) == checkpoint_path(tmp_path / "b", 2)
    table = results_from_history(out["history"][:2], method="m", task="t", seed=1)
    assert [r.epoch for r in table.records] == [1, 2]


def test_fit_errors(tmp_path):
    model = _Quadratic()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    with pytest.raises(ValueError, match="yielded no batch"):
        fit(model, opt, lambda e: [], epochs=1, ckpt_dir=tmp_path, modules={"m": model})
    with pytest.raises(ValueError, match="checkpoint_every"):
        fit(model, opt, _batches, epochs=1, ckpt_dir=tmp_path, modules={"m": model}, checkpoint_every=0)
    with pytest.raises(KeyError, match="no 'loss_"):
        sum_losses(TensorDict({"x": torch.zeros(())}, []))
    with pytest.raises(FileNotFoundError, match="epoch 7"):
        _run(tmp_path / "c", 1)
        resolve_checkpoint(tmp_path / "c", 7)


def test_pad_observation_in_env():
    env = TransformedEnv(ToyVLAEnv(action_dim=2, state_dim=4), PadObservation(keys.STATE, 6))
    td = env.rollout(3)
    assert td[keys.STATE].shape == (3, 6) and (td[keys.STATE][:, 4:] == 0).all()
    assert env.observation_spec[keys.STATE].shape == (6,)
    with pytest.raises(ValueError, match="more than size=2"):
        TransformedEnv(ToyVLAEnv(action_dim=2, state_dim=4), PadObservation(keys.STATE, 2)).reset()


def test_open_demos_filters_tasks_and_counts(tmp_path):
    from torchrl_skills.testing.data import make_dataset
    from torchrl_skills.utils.training import DataConfig, open_demos

    make_dataset(tmp_path / "d", 9, num_tasks=3)
    ds = open_demos(DataConfig(root=str(tmp_path / "d"), tasks=["task_0", "task_2"], num_demos=2))
    assert ds.episode_ids == [0, 2, 3, 5] and ds.episode_task_ids == [0, 2, 0, 2]
    assert open_demos(DataConfig(root=str(tmp_path / "d"))).num_episodes == 9
    with pytest.raises(FileNotFoundError, match="collect-demos"):
        open_demos(DataConfig(root=str(tmp_path / "missing")))
    with pytest.raises(KeyError, match="no task 'task_9'"):
        open_demos(DataConfig(root=str(tmp_path / "d"), tasks=["task_9"]))


class _Loader(list):
    """The part of an EpisodeLoader that fit_model uses."""

    def set_epoch(self, epoch):
        self.epoch = epoch


def test_start_run_seeds_and_saves_config(tmp_path):
    import dataclasses
    import json

    @dataclasses.dataclass
    class Cfg:
        optim: OptimConfig = dataclasses.field(default_factory=lambda: OptimConfig(seed=7))
        log: LogConfig = dataclasses.field(default_factory=lambda: LogConfig(run_dir=str(tmp_path / "run")))

    run_dir = start_run(Cfg())
    a = torch.rand(3)
    torch.manual_seed(7)
    assert run_dir == tmp_path / "run"
    torch.testing.assert_close(a, torch.rand(3))
    assert json.loads((run_dir / "config.json").read_text())["optim"]["seed"] == 7


def test_fit_model_checkpoint_round_trip_and_kind_check(tmp_path):
    import dataclasses

    @dataclasses.dataclass
    class NetConfig:
        width: int = 3

    def build(c):
        return torch.nn.Linear(NetConfig(**c).width, 1)

    torch.manual_seed(0)
    model = build({"width": 3})

    class Loss(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, td):
            return TensorDict({"loss_mse": (self.model(td["x"]) - 1).pow(2).mean()}, [])

    loader = _Loader([TensorDict({"x": torch.randn(4, 3)}, [4])])
    optim = OptimConfig(epochs=2, lr=0.1, checkpoint_every=1)
    out = fit_model(Loss(), model, loader, optim, tmp_path, kind="toy", model_config=NetConfig(), desc="toy")
    assert out["epoch"] == 2 and loader.epoch == 2
    assert out["ckpt"] == checkpoint_path(tmp_path / "checkpoints", 2)
    loaded, payload = load_model_checkpoint(tmp_path, "toy", build, epoch=1)
    assert payload["epoch"] == 1 and payload["model_config"] == {"width": 3}
    assert payload["path"] == str(checkpoint_path(tmp_path / "checkpoints", 1))
    latest, _ = load_model_checkpoint(tmp_path, "toy", build)
    torch.testing.assert_close(latest.weight, model.weight)
    assert not torch.equal(loaded.weight, model.weight)  # epoch 1 weights, before the second step
    with pytest.raises(ValueError, match="not a train-toy checkpoint"):
        load_model_checkpoint(tmp_path, "other", build, recipe="train-toy")
    # the file is read once (it used to be read a second time to load the weights)
    reads = []
    real = torch.load
    torch.load = lambda *a, **k: reads.append(a[0]) or real(*a, **k)
    try:
        again, _ = load_model_checkpoint(tmp_path, "toy", build, epoch=1)
    finally:
        torch.load = real
    assert len(reads) == 1, reads
    torch.testing.assert_close(again.weight, loaded.weight)


def test_a_changed_config_is_refused_on_rerun(tmp_path):
    """issue 11: rerunning a run directory with another config silently returned the old weights."""
    from torchrl_skills.recipes import pretrain_skills as P
    from torchrl_skills.testing import write_multitask_demos

    write_multitask_demos(tmp_path / "demos", per_task=1)
    cfg = P.smoke()
    cfg.data.root, cfg.log.run_dir, cfg.segmentation_demos = str(tmp_path / "demos"), str(tmp_path / "run"), 0
    first = P.main(cfg)
    changed = P.smoke()
    changed.data.root, changed.log.run_dir, changed.segmentation_demos = cfg.data.root, cfg.log.run_dir, 0
    changed.optim.lr = 0.5
    with pytest.raises(ValueError, match=r"optim.lr: 0.001 -> 0.5.*log.fresh=true"):
        P.main(changed)
    # extending the run (more epochs) and changing the logger are allowed
    longer = P.smoke()
    longer.data.root, longer.log.run_dir, longer.segmentation_demos = cfg.data.root, cfg.log.run_dir, 0
    longer.optim.epochs, longer.log.backend = cfg.optim.epochs + 1, "csv"
    assert P.main(longer)["epochs"] == cfg.optim.epochs + 1
    # fewer epochs than the checkpoints hold is a change too
    shorter = P.smoke()
    shorter.data.root, shorter.log.run_dir, shorter.segmentation_demos = cfg.data.root, cfg.log.run_dir, 0
    with pytest.raises(ValueError, match="optim.epochs"):
        P.main(shorter)
    # fresh=true starts over with the new config
    changed.log.fresh = True
    out = P.main(changed)
    assert out["resumed_from"] == 0 and first["resumed_from"] == 0
    with pytest.raises(ValueError, match="is a file"):
        (tmp_path / "afile").write_text("x")
        file_cfg = P.smoke()
        file_cfg.data.root, file_cfg.log.run_dir = cfg.data.root, str(tmp_path / "afile")
        P.main(file_cfg)


def test_epoch_lines_off_sends_the_epoch_metrics_to_debug_only(tmp_path, caplog):
    """A pipeline's cells print one line each: inside epoch_lines(False), fit logs no epoch at INFO."""
    import logging

    from torchrl_skills.utils.training import epoch_lines

    with caplog.at_level(logging.DEBUG, logger="torchrl_skills"):
        _run(tmp_path / "shown", 3)
        shown = [r for r in caplog.records if " epoch " in r.getMessage()]
        caplog.clear()
        with epoch_lines(False):
            _run(tmp_path / "quiet", 3)
        quiet = [r for r in caplog.records if " epoch " in r.getMessage()]
    assert {r.levelno for r in shown} == {logging.INFO} and len(shown) == 3
    assert len(quiet) == 3 and {r.levelno for r in quiet} == {logging.DEBUG}


def test_wandb_loggers_of_one_process_are_separate_runs_and_say_offline_once(tmp_path, monkeypatch, caplog):
    """A pipeline makes one wandb logger per job: each must be its own run (wandb.init hands back an open run), and
    the offline message reaches the terminal once."""
    import logging

    pytest.importorskip("wandb")
    from torchrl_skills.utils import run

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setattr(run, "_WANDB_TOLD", False)
    with caplog.at_level(logging.DEBUG, logger="torchrl_skills"):
        a = run.make_logger("wandb", tmp_path / "a", "a")
        dir_a = str(a.experiment.dir)
        b = run.make_logger("wandb", tmp_path / "b", "b")
        dir_b = str(b.experiment.dir)
    import wandb

    wandb.finish()
    assert dir_a.startswith(str(tmp_path / "a")) and dir_b.startswith(str(tmp_path / "b"))
    told = [r.levelno for r in caplog.records if "wandb is offline" in r.getMessage()]
    assert told == [logging.INFO, logging.DEBUG]


# ---------------------------------------------------------------- validation demos (issue 13: LIBERO's 45 + 5 split)
def test_validation_demos_are_the_next_ones_of_each_task_and_disjoint_from_training(tmp_path):
    from torchrl_skills.testing.data import make_dataset
    from torchrl_skills.utils.training import DataConfig, open_demos, open_validation_demos

    make_dataset(tmp_path / "d", 12, num_tasks=3)  # episode e belongs to task e % 3: 4 per task
    cfg = DataConfig(root=str(tmp_path / "d"), tasks=["task_0", "task_2"], num_demos=2, val_demos=1)
    train, val = open_demos(cfg), open_validation_demos(cfg)
    assert train.episode_ids == [0, 2, 3, 5]
    assert val.episode_ids == [6, 8] and val.episode_task_ids == [0, 2]  # the third demo of each task
    assert open_validation_demos(DataConfig(root=str(tmp_path / "d"), num_demos=2)) is None
    with pytest.raises(ValueError, match="task 'task_0' has 4 episodes here, fewer than n=5.*val_demos=3"):
        open_validation_demos(DataConfig(root=str(tmp_path / "d"), num_demos=2, val_demos=3))
    with pytest.raises(ValueError, match="needs data.num_demos > 0"):
        DataConfig(val_demos=5)


class _NoisyLinear(torch.nn.Module):
    """A loss that draws from the global RNG in every forward (as the skill ELBO's reparameterised samples do)."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 1)

    def forward(self, td):
        pred = self.lin(td["x"]) + 0.1 * torch.randn(td.shape[0], 1)
        return TensorDict({"loss_mse": (pred - td["y"]).pow(2).mean(), "bias": self.lin.bias.sum().detach()}, [])


def _xy(seed, n=4):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g)
    return TensorDict({"x": x, "y": x.sum(-1, keepdim=True)}, [n])


def _fit_noisy(ckpt_dir, val):
    torch.manual_seed(0)
    loss = _NoisyLinear()
    opt = torch.optim.Adam(loss.parameters(), lr=0.1)
    out = fit(loss, opt, lambda e: [_xy(e), _xy(e + 100)], epochs=3, ckpt_dir=ckpt_dir, modules={"m": loss},
              val_batches=val)
    return loss, out


def test_fit_validation_loss_is_the_mean_over_the_validation_batches_and_leaves_training_alone(tmp_path):
    val = [_xy(1000, 5), _xy(1001, 3)]
    with_val, out = _fit_noisy(tmp_path / "a", val)
    without, out0 = _fit_noisy(tmp_path / "b", None)
    # the validation pass must not move the training random stream: same weights with and without it
    for a, b in zip(with_val.parameters(), without.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert "val_loss" not in out0["history"][-1]
    # direct computation after the last epoch: the loss of each batch with the noise drawn after manual_seed(epoch)
    torch.manual_seed(3)
    with torch.no_grad():
        direct = []
        for td in val:
            pred = with_val.lin(td["x"]) + 0.1 * torch.randn(td.shape[0], 1)
            direct.append(float((pred - td["y"]).pow(2).mean()))
    last = out["history"][-1]
    assert last["val_loss"] == pytest.approx(sum(direct) / 2, rel=1e-6)
    assert last["val_loss_mse"] == pytest.approx(last["val_loss"], rel=1e-6)
    assert last["val_bias"] == pytest.approx(float(with_val.lin.bias.detach()), rel=1e-6)
    assert with_val.training  # back in train mode


def test_early_stop_on_the_validation_loss_stops_saves_evaluates_and_resumes(tmp_path):
    """fit stops once the validation loss has not improved for `patience` epochs, saves and evaluates that epoch as
    the last one, and a rerun returns it without training on; a run whose validation loss keeps falling is not
    stopped."""
    from tensordict import TensorDict

    from torchrl_skills.utils.training import fit

    class L(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))

        def forward(self, td):
            return TensorDict({"loss_sq": (self.w - td["x"]).pow(2).mean()}, [])

    def run(target, ckpt, patience=2, epochs=30):
        torch.manual_seed(0)
        loss = L()
        opt = torch.optim.SGD(loss.parameters(), lr=0.5)
        seen = []
        out = fit(loss, opt, lambda e: [TensorDict({"x": torch.ones(4)}, [4])], epochs=epochs, ckpt_dir=ckpt,
                  modules={"loss": loss}, checkpoint_every=100, val_batches=[TensorDict({"x": torch.full((4,), target)}, [4])],
                  early_stop_patience=patience, early_stop_min_delta=1e-6,
                  on_epoch_end=lambda e, m: seen.append((e, m["last_epoch"])) or {})
        return out, seen

    # train on x = 1: w -> 1 in a few SGD steps; the validation target 1 stops improving once w is there
    out, seen = run(1.0, tmp_path / "a")
    stopped = out["epoch"]
    assert out.get("early_stopped") and stopped < 30
    assert seen[-1] == (stopped, True) and all(not last for _, last in seen[:-1])
    assert checkpoint_path(tmp_path / "a", stopped).is_file()
    again, seen2 = run(1.0, tmp_path / "a")
    assert again["epoch"] == stopped and again.get("early_stopped") and seen2 == []
    # patience 0: every epoch
    full, _ = run(1.0, tmp_path / "b", patience=0)
    assert full["epoch"] == 30 and not full.get("early_stopped")
