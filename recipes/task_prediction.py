"""Predict the task from a single observation (Paper A, Appendix A): how much do the tasks' observations overlap?

``torchrl-skills task-prediction --preset cpu data.root=runs/skills-pipeline/demos
skill_model=runs/skills-pipeline/pretrain-skills/seed95``

Splits a :class:`~torchrl_skills.data.DemoDataset` **by episode** into ``split.num_folds`` folds stratified by task
(seeded; the paper's 45 train / 5 test demos per task is ``num_folds=10``), trains a classifier from one step's
input to its task on the other folds and tests it on the held-out demos, for every input of ``inputs``:

* ``full`` — what the BC baseline sees: proprio + object state (+ the dataset's cameras, each through its own
  encoder: ``classifier.camera``);
* ``proprio`` — the 9-d proprio only;
* ``compressed`` — the Markov subpolicy's ``c = tanh(W(z)·[s; 1])`` of a pretrained skill model (``skill_model``),
  with z the posterior mean of q's argmax skill at each step (see
  :func:`~torchrl_skills.evaluation.task_prediction.compressed_features`); ``compressed_z`` adds z (π^A's head input);
* ``proprio_history`` — the last ``history`` proprio vectors, zero-padded at the episode start.

``split.run_folds`` folds are held out in turn (all of them = cross-validation: every demo is tested once) and
the predictions are pooled. Writes ``results.json`` (test accuracy, chance levels, per-task accuracy, confusion
matrices, per-fold accuracies), ``confusion.png`` and ``config.json`` to ``log.run_dir``.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Appendix A.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_skills.evaluation.task_prediction import INPUTS
from torchrl_skills.utils import make_logger
from torchrl_skills.training import DataConfig, LogConfig, open_demos, start_run

log = logging.getLogger(__name__)


@dataclass
class ClassifierConfig:
    """The task classifier (Paper A: ResNet-18 + a two-layer MLP of width 1024)."""

    hidden: list[int] = field(default_factory=lambda: [1024])
    """MLP hidden widths (paper: [1024], i.e. two linear layers)."""
    camera: str = "conv"
    """Camera encoder of the 'full' input when the dataset has images: "resnet18" (paper) or "conv" (CPU)."""
    camera_dim: int = 64
    """Features per camera."""

    def __post_init__(self):
        self.hidden = [int(h) for h in self.hidden]
        if any(h < 1 for h in self.hidden):
            raise ValueError(f"classifier.hidden must hold positive widths, got {self.hidden}")
        if self.camera not in ("resnet18", "conv"):
            raise ValueError(f"classifier.camera must be 'resnet18' or 'conv', got {self.camera!r}")
        if self.camera_dim < 1:
            raise ValueError(f"classifier.camera_dim must be >= 1, got {self.camera_dim}")


@dataclass
class TrainConfig:
    """Optimisation of each classifier."""

    epochs: int = 2
    """Passes over the training steps (paper: 2, over 4050 demos)."""
    batch_size: int = 256
    """Steps per minibatch."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    seed: int = 0
    """Seed of the init and of the minibatch order (fold f uses seed + f)."""
    device: str = "cpu"
    """Torch device."""
    num_threads: int = 0
    """torch CPU threads (0 = torch's default)."""

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"train.epochs and train.batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError(f"train.lr must be > 0 and train.weight_decay >= 0, got {self.lr}, {self.weight_decay}")
        if self.num_threads < 0:
            raise ValueError(f"train.num_threads must be >= 0 (0 = default), got {self.num_threads}")


@dataclass
class SplitConfig:
    """The held-out split by episode (stratified by task)."""

    num_folds: int = 10
    """Folds per task; one fold is about 1/num_folds of each task's demos (paper: 10, i.e. 45 / 5 of 50)."""
    run_folds: int = 1
    """How many folds are held out in turn (1 = one split as the paper; num_folds = every demo tested once)."""
    seed: int = 0
    """Seed of the split."""

    def __post_init__(self):
        if self.num_folds < 2:
            raise ValueError(f"split.num_folds must be >= 2, got {self.num_folds}")
        if not 1 <= self.run_folds <= self.num_folds:
            raise ValueError(f"split.run_folds must be in [1, split.num_folds={self.num_folds}], got {self.run_folds}")


@dataclass
class TaskPredictionConfig:
    """task-prediction: demos in, held-out task-prediction accuracy per observation input out."""

    data: DataConfig = field(default_factory=lambda: DataConfig(batch_size=8))
    """Demos (data.batch_size: episodes per skill-model inference batch for 'compressed')."""
    inputs: list[str] = field(default_factory=lambda: ["full", "proprio", "compressed", "proprio_history"])
    """Inputs to classify from, one classifier each: full, proprio, compressed, compressed_z, proprio_history."""
    history: int = 10
    """H of proprio_history (steps, the current one included)."""
    skill_model: str = ""
    """pretrain-skills run dir or checkpoint for 'compressed' / 'compressed_z' (needed only by those)."""
    skill_model_epoch: int = 0
    """Which checkpoint of skill_model (0 = the latest)."""
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    """Classifier sizes."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Classifier optimisation."""
    split: SplitConfig = field(default_factory=SplitConfig)
    """Held-out demos."""
    log: LogConfig = field(default_factory=lambda: LogConfig(run_dir="runs/task-prediction"))
    """Run directory and logger."""

    def __post_init__(self):
        self.inputs = list(self.inputs)
        if not self.inputs:
            raise ValueError(f"inputs is empty; give one or several of {list(INPUTS)}")
        unknown = [i for i in self.inputs if i not in INPUTS]
        if unknown:
            raise ValueError(f"unknown inputs {unknown}; valid inputs: {list(INPUTS)}")
        if len(set(self.inputs)) != len(self.inputs):
            raise ValueError(f"inputs has duplicates: {self.inputs}")
        needs = [i for i in self.inputs if i.startswith("compressed")]
        if needs and not self.skill_model:
            raise ValueError(
                f"inputs {needs} need a pretrained skill model, but skill_model is empty; pass "
                "skill_model=<pretrain-skills run dir> (e.g. runs/skills-pipeline/pretrain-skills/seed95) or drop "
                f"{needs} from inputs"
            )
        if self.history < 1:
            raise ValueError(f"history must be >= 1, got {self.history}")
        if self.skill_model_epoch < 0:
            raise ValueError(f"skill_model_epoch must be >= 0 (0 = latest), got {self.skill_model_epoch}")


def smoke() -> TaskPredictionConfig:
    """Seconds: a 32-wide MLP, 3 epochs, 2 folds (tests point data.root at a synthetic dataset)."""
    return TaskPredictionConfig(
        data=DataConfig(root="runs/smoke/demos", batch_size=8), inputs=["full", "proprio", "proprio_history"],
        history=3, classifier=ClassifierConfig(hidden=[32], camera="conv", camera_dim=8),
        train=TrainConfig(epochs=3, batch_size=32, lr=3e-3, num_threads=1),
        split=SplitConfig(num_folds=2, run_folds=1), log=LogConfig(run_dir="runs/smoke/task-prediction", backend="none"),
    )


def cpu() -> TaskPredictionConfig:
    """About a minute on one CPU core for the skills-pipeline demos (10 tasks x 10 state-only demos): the paper's
    MLP (width 1024), 30 epochs, 5 folds of 2 demos per task held out in turn (every demo tested once)."""
    return TaskPredictionConfig(
        data=DataConfig(root="runs/skills-pipeline/demos", batch_size=8),
        inputs=["full", "proprio", "compressed", "proprio_history"], history=10,
        skill_model="runs/skills-pipeline/pretrain-skills/seed95",
        classifier=ClassifierConfig(hidden=[1024], camera="conv", camera_dim=64),
        train=TrainConfig(epochs=30, batch_size=256, lr=1e-3, num_threads=1),
        split=SplitConfig(num_folds=5, run_folds=5), log=LogConfig(run_dir="runs/task-prediction"),
    )


def paper() -> TaskPredictionConfig:
    """Paper A's setup (GPU): ResNet-18 on the cameras + MLP 1024, 2 epochs, 45 / 5 demos per task, one split."""
    return TaskPredictionConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=8), inputs=["full", "proprio", "proprio_history"],
        classifier=ClassifierConfig(hidden=[1024], camera="resnet18", camera_dim=64),
        train=TrainConfig(epochs=2, batch_size=64, lr=3e-4, device="cuda"),
        split=SplitConfig(num_folds=10, run_folds=1), log=LogConfig(run_dir="runs/task-prediction"),
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def _short(name: str) -> str:
    return name.split("/", 1)[-1]


def _fit_input(cfg: TaskPredictionConfig, feats, folds: torch.Tensor, label_of: torch.Tensor, num_classes: int) -> dict:
    """Hold out each of the first ``split.run_folds`` folds in turn; pooled test / train predictions."""
    from torchrl_skills.evaluation.task_prediction import TaskClassifier, predict_tasks, train_classifier

    test_pred, test_true, fold_acc, train_acc, losses = [], [], [], [], []
    for fold in range(cfg.split.run_folds):
        train_rows = feats.rows((folds != fold).nonzero().squeeze(-1).tolist())
        test_rows = feats.rows((folds == fold).nonzero().squeeze(-1).tolist())
        torch.manual_seed(cfg.train.seed + fold)
        clf = TaskClassifier(feats.x.shape[1], num_classes, hidden=cfg.classifier.hidden,
                             num_cameras=len(feats.image_keys), camera=cfg.classifier.camera,
                             camera_dim=cfg.classifier.camera_dim)
        y_train = label_of[feats.task[train_rows]]
        loss = train_classifier(clf, feats, train_rows, y_train, epochs=cfg.train.epochs,
                                batch_size=cfg.train.batch_size, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                                seed=cfg.train.seed + fold, device=cfg.train.device,
                                desc=f"task-prediction {feats.name} fold {fold}")
        pred = predict_tasks(clf, feats, test_rows, device=cfg.train.device)
        y_test = label_of[feats.task[test_rows]]
        test_pred.append(pred)
        test_true.append(y_test)
        fold_acc.append(float((pred == y_test).float().mean()))
        train_acc.append(float((predict_tasks(clf, feats, train_rows, device=cfg.train.device) == y_train).float().mean()))
        losses.append(loss[-1])
    return {"pred": torch.cat(test_pred), "true": torch.cat(test_true), "fold_accuracy": fold_acc,
            "train_accuracy": sum(train_acc) / len(train_acc), "final_loss": sum(losses) / len(losses)}


def main(cfg: TaskPredictionConfig) -> dict:
    """Train and test one task classifier per input; returns the test metrics per input and the file paths."""
    from torchrl_skills.evaluation.task_prediction import episode_folds, plot_confusion, step_features, task_prediction_metrics
    from torchrl_skills.recipes.finetune_skills import load_skill_model

    start = time.time()
    run_dir = start_run(cfg, optim=cfg.train)
    ds = open_demos(cfg.data)
    folds = episode_folds(ds.episode_task_ids, cfg.split.num_folds, cfg.split.seed)  # raises on < 2 tasks
    task_ids = sorted(set(ds.episode_task_ids))
    names = [_short(ds.tasks[t]["name"]) for t in task_ids]
    label_of = torch.full((max(task_ids) + 1,), -1, dtype=torch.int64)
    label_of[torch.tensor(task_ids)] = torch.arange(len(task_ids))
    skill_model = None
    if any(i.startswith("compressed") for i in cfg.inputs):
        skill_model, _ = load_skill_model(cfg.skill_model, cfg.skill_model_epoch, cfg.train.device)
    log.info("task-prediction: %d episodes, %d steps, %d tasks, inputs %s", ds.num_episodes, ds.num_steps,
             len(task_ids), cfg.inputs)
    logger = make_logger(cfg.log.backend, run_dir, "task-prediction", project=cfg.log.project)
    results: dict = {}
    for i, name in enumerate(cfg.inputs):
        feats = step_features(ds, name, history=cfg.history, skill_model=skill_model, batch_size=cfg.data.batch_size)
        fit = _fit_input(cfg, feats, folds, label_of, len(task_ids))
        m = task_prediction_metrics(fit["pred"], fit["true"], len(task_ids), names)
        m.update(fold_accuracy=fit["fold_accuracy"], train_accuracy=fit["train_accuracy"],
                 final_loss=fit["final_loss"], input_dim=int(feats.x.shape[1]),
                 cameras=[str(k) for k in feats.image_keys])
        results[name] = m
        for key in ("accuracy", "balanced_accuracy", "train_accuracy"):
            logger.log_scalar(f"{name}/{key}", m[key], step=i)
        log.info("task-prediction %s: test accuracy %.3f (chance %.3f), train %.3f", name, m["accuracy"],
                 m["chance"], m["train_accuracy"])
    png = plot_confusion({k: v["confusion"] for k, v in results.items()}, run_dir / "confusion.png", names,
                         accuracies={k: v["accuracy"] for k, v in results.items()})
    test_demos = int((folds < cfg.split.run_folds).sum())
    out = {
        "accuracy": {k: v["accuracy"] for k, v in results.items()},
        "chance": next(iter(results.values()))["chance"],
        "uniform_chance": 1.0 / len(task_ids),
        "tasks": names,
        "num_episodes": ds.num_episodes,
        "num_test_episodes": test_demos,
        "num_test_steps": next(iter(results.values()))["num_steps"],
        "inputs": results,
        "confusion_png": str(png),
        "wall_time_s": round(time.time() - start, 1),
    }
    (Path(run_dir) / "results.json").write_text(json.dumps(out, indent=2))
    # the returned metrics leave the confusion matrices to results.json / confusion.png
    out["inputs"] = {k: {n: x for n, x in v.items() if n != "confusion"} for k, v in results.items()}
    out["results_json"] = str(Path(run_dir) / "results.json")
    return out
