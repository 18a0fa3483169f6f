"""Task prediction from a single observation: Paper A's Appendix-A diagnostic of how much tasks overlap.

Paper A motivates the compressed subpolicy input by training a classifier that predicts which task a **single
observation** comes from (LIBERO-90, ResNet-18 + a two-layer MLP of width 1024, 45 train / 5 test demos per task,
two epochs: 84 % test accuracy). If one observation names the task, an observation-conditioned subpolicy can
memorise each task's demos and the skills need not carry anything; hence π^A sees only a compressed state.

This module holds the pieces, shared by the ``task-prediction`` recipe:

* :func:`episode_folds` / :func:`split_episodes` — a held-out split **by episode**, stratified by task and
  deterministic from a seed: no episode has steps on both sides.
* :func:`step_features` — the per-step inputs (:data:`INPUTS`): ``"full"`` (proprio + object state, plus the
  cameras of the dataset when it has some), ``"proprio"``, ``"proprio_history"`` (the last H proprio vectors,
  zero-padded at the start), ``"compressed"`` (the Markov subpolicy's ``c = tanh(W(z)·[s; 1])``) and
  ``"compressed_z"`` (``[c; z]``, what π^A's head reads). z per step is the posterior mean of the argmax skill
  of q (see :func:`compressed_features`).
* :class:`TaskClassifier` — standardised features (+ one camera encoder per image key) → two-layer MLP → task logits;
  :func:`train_classifier` / :func:`predict_tasks` fit and apply it.
* :func:`task_prediction_metrics` (accuracy, chance levels, per-task accuracy, confusion matrix) and
  :func:`plot_confusion` (the confusion-matrix PNG).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Appendix A and §3.5.

Examples:
    >>> import tempfile
    >>> from torchrl_skills.testing import make_dataset
    >>> ds = make_dataset(tempfile.mkdtemp() + "/demos", num_episodes=6, num_tasks=2, image_keys=())
    >>> train, test = split_episodes(ds.episode_task_ids, num_folds=3, fold=0, seed=0)
    >>> len(train), len(test), set(train) & set(test)
    (4, 2, set())
    >>> f = step_features(ds, "proprio_history", history=3)
    >>> f.x.shape[0] == ds.num_steps, f.x.shape[1], f.task.dtype
    (True, 27, torch.int64)
    >>> clf = TaskClassifier(f.x.shape[1], 2, hidden=(8,))
    >>> clf(f.x[:5]).shape
    torch.Size([5, 2])
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from torchrl_skills import keys

__all__ = [
    "INPUTS", "StepFeatures", "episode_folds", "split_episodes", "step_features", "compressed_features",
    "proprio_history", "TaskClassifier", "train_classifier", "predict_tasks", "task_prediction_metrics",
    "plot_confusion",
]

log = logging.getLogger(__name__)

#: The observation inputs a task classifier can read (see :func:`step_features`).
INPUTS = ("full", "proprio", "compressed", "compressed_z", "proprio_history")

#: Camera entries that ``"full"`` reads when the dataset has them.
CAMERA_KEYS = (keys.IMAGE, keys.WRIST_IMAGE)


# ============================================================================ split
def episode_folds(task_ids: Sequence[int], num_folds: int, seed: int = 0) -> torch.Tensor:
    """The fold (0 … ``num_folds - 1``) of every episode, stratified by task and deterministic from ``seed``.

    Within each task the episodes are shuffled with a generator seeded by ``seed`` and dealt round-robin to the
    folds, so every fold holds ``n_task // num_folds`` or one more of each task's episodes. Holding out fold f
    tests on about ``1 / num_folds`` of each task's demos (Paper A: 5 of 50, ``num_folds=10``).

    Args:
        task_ids: the task id of each episode.
        num_folds: number of folds (>= 2).

    Keyword Args:
        seed: seed of the shuffle.

    Returns:
        int64 ``[num_episodes]``.

    Raises:
        ValueError: ``num_folds < 2``, fewer than two tasks, or a task with fewer than two episodes (it could not
            be on both sides of a split).

    Examples:
        >>> episode_folds([0, 0, 0, 1, 1, 1], num_folds=3, seed=0).sort().values.tolist()
        [0, 0, 1, 1, 2, 2]
    """
    if not isinstance(num_folds, int) or num_folds < 2:
        raise ValueError(f"episode_folds: num_folds must be an int >= 2, got {num_folds!r}")
    task_ids = torch.as_tensor(list(task_ids), dtype=torch.int64)
    tasks, counts = torch.unique(task_ids, return_counts=True)
    if tasks.numel() < 2:
        raise ValueError(
            f"task prediction needs at least two tasks; the episodes are all of task {tasks.tolist()}. "
            "Use a multi-task dataset (or drop the data.tasks filter)"
        )
    few = [int(t) for t, c in zip(tasks, counts) if c < 2]
    if few:
        raise ValueError(
            f"tasks {few} have a single episode; a held-out split by episode needs >= 2 episodes per task "
            "(collect more demos or leave those tasks out)"
        )
    gen = torch.Generator().manual_seed(int(seed))
    folds = torch.empty_like(task_ids)
    for t in tasks.tolist():
        idx = (task_ids == t).nonzero().squeeze(-1)
        idx = idx[torch.randperm(idx.numel(), generator=gen)]
        folds[idx] = torch.arange(idx.numel()) % num_folds
    return folds


def split_episodes(task_ids: Sequence[int], *, num_folds: int, fold: int = 0, seed: int = 0) -> tuple[list[int], list[int]]:
    """``(train, test)`` episode positions (indices into ``task_ids``): fold ``fold`` of :func:`episode_folds` is test.

    Raises:
        ValueError: as :func:`episode_folds`, or ``fold`` outside ``[0, num_folds)``.
    """
    if not 0 <= fold < num_folds:
        raise ValueError(f"split_episodes: fold must be in [0, {num_folds}), got {fold}")
    folds = episode_folds(task_ids, num_folds, seed)
    test = (folds == fold).nonzero().squeeze(-1).tolist()
    train = (folds != fold).nonzero().squeeze(-1).tolist()
    return train, test


# ============================================================================ features
@dataclass
class StepFeatures:
    """The per-step inputs of one kind over a dataset's steps, in storage order.

    Attributes:
        name: the input (one of :data:`INPUTS`).
        x: float32 ``[N, D]`` low-dimensional features.
        task: int64 ``[N]`` task id of each step.
        episode: int64 ``[N]`` position of each step's episode (index into ``ds.episode_ids``).
        images: the dataset's steps (a TensorDict ``[N]``, memory-mapped) when ``image_keys`` is not empty.
        image_keys: the camera entries read from ``images``.
    """

    name: str
    x: torch.Tensor
    task: torch.Tensor
    episode: torch.Tensor
    images: object = None
    image_keys: tuple = ()

    def rows(self, episodes: Sequence[int]) -> torch.Tensor:
        """The step indices of the given episode positions."""
        return torch.isin(self.episode, torch.as_tensor(list(episodes), dtype=torch.int64)).nonzero().squeeze(-1)

    def camera_batch(self, rows: torch.Tensor) -> list[torch.Tensor]:
        """The images of ``rows``, one uint8 ``[n, 3, H, W]`` tensor per camera key."""
        if not self.image_keys:
            return []
        sub = self.images[rows]
        return [sub.get(k).as_subclass(torch.Tensor) for k in self.image_keys]


def proprio_history(state: torch.Tensor, history: int) -> torch.Tensor:
    """``[T, S]`` → ``[T, history * S]``: at step t, ``s_{t-H+1}, …, s_t`` (oldest first), zeros before t = 0.

    Examples:
        >>> proprio_history(torch.tensor([[1.0], [2.0], [3.0]]), 2).tolist()
        [[0.0, 1.0], [1.0, 2.0], [2.0, 3.0]]
    """
    if history < 1:
        raise ValueError(f"proprio_history: history must be >= 1, got {history}")
    T, S = state.shape
    padded = torch.cat([state.new_zeros(history - 1, S), state], 0)
    return padded.unfold(0, history, 1).transpose(1, 2).reshape(T, history * S)


def _step_index(ds) -> tuple[torch.Tensor, torch.Tensor]:
    lengths = torch.as_tensor(ds.episode_lengths, dtype=torch.int64)
    episode = torch.repeat_interleave(torch.arange(ds.num_episodes), lengths)
    task = torch.repeat_interleave(torch.as_tensor(ds.episode_task_ids, dtype=torch.int64), lengths)
    return episode, task


def compressed_features(model, ds, *, with_z: bool = False, batch_size: int = 8) -> torch.Tensor:
    """The Markov subpolicy's compressed state of every step of ``ds`` (storage order), ``[N, markov_dim]``.

    z per step is read from the skill model's posterior q on the whole demo: ``model.encoder`` and ``model.q``
    run under ``set_recurrent_mode(True)`` on padded batches of ``ds.episode_loader(batch_size, shuffle=False)``;
    at each step the skill ``k* = argmax_k q(k_t | τ)`` is taken and z is q's mean for that skill (the
    ``[B, T, K, Z]`` loc at ``k*``), the deterministic z that π^A is trained on in the DEPS-style loss
    (``z_stat="mean"``). Then ``c = model.pi_a.net.compress(s_t, z_t)`` with ``s_t`` the entry π^A reads.
    q reads the whole episode (and the task id when the model embeds it), so z may carry the task: that is what
    ``with_z=True`` (``[c; z]``, the input of π^A's head) measures.

    Args:
        model: a :class:`~torchrl_skills.modules.skills.model.SkillModel` with the Markov subpolicy.
        ds: the :class:`~torchrl_skills.data.DemoDataset`.

    Keyword Args:
        with_z: return ``[c; z]`` instead of c.
        batch_size: episodes per inference batch.

    Raises:
        ValueError: the subpolicy is not the Markov variant, or the model's task table is smaller than the
            dataset's task ids.
    """
    from torchrl.modules import set_recurrent_mode

    net = model.pi_a.net
    if getattr(net, "variant", None) != "markov":
        raise ValueError(
            f"the 'compressed' input needs a skill model with the Markov subpolicy (model.subpolicy='markov'); "
            f"this checkpoint's π^A is {getattr(net, 'variant', type(net).__name__)!r}. Pretrain one with "
            "`torchrl-skills pretrain-skills model.subpolicy=markov` or drop 'compressed' from inputs"
        )
    num_tasks = int(getattr(model.config, "num_tasks", 0) or 0)
    top = max(ds.episode_task_ids)
    if num_tasks and top >= num_tasks:
        raise ValueError(
            f"{ds.root}: task ids go up to {top} but the skill model embeds {num_tasks} tasks; use the skill model "
            "pretrained on this dataset's task table"
        )
    qk = model.q.tensor_keys
    state_key = model.pi_a.tensor_keys.state
    device = next(model.parameters()).device
    out, seen = [], []
    model.eval()
    for batch in ds.episode_loader(batch_size, shuffle=False):
        td = batch.to(device)
        with torch.no_grad(), set_recurrent_mode(True):
            model.encoder(td)
            model.q(td)
            logits, loc = td.get(qk.logits), td.get(qk.loc)  # [B, T, K], [B, T, K, Z]
            idx = logits.argmax(-1)
            z = loc.gather(-2, idx[..., None, None].expand(*idx.shape, 1, loc.shape[-1])).squeeze(-2)
            state = td.get(state_key).to(z.dtype)
            feat = net.compress(state, z)
            if with_z:
                feat = torch.cat([feat, z], -1)
        mask = td.get(keys.MASK)
        out.append(feat[mask].cpu())
        seen += td.get(keys.EPISODE)[:, 0].reshape(-1).tolist()
    if [int(e) for e in seen] != [int(e) for e in ds.episode_ids]:
        raise ValueError(f"{ds.root}: the episode loader's order does not match the dataset's episodes")
    return torch.cat(out, 0).float()


def step_features(ds, name: str, *, history: int = 10, skill_model=None, camera_keys: Sequence | None = None,
                  batch_size: int = 8) -> StepFeatures:
    """The ``name`` input of every step of ``ds`` (one of :data:`INPUTS`).

    * ``"full"``: what the BC baseline sees, ``[proprio; object state]`` (object state when the dataset has it)
      plus the camera entries among ``camera_keys`` (default: every one of ``keys.IMAGE`` / ``keys.WRIST_IMAGE``
      the dataset holds), read per batch from the memory-mapped steps. The task id is never an input.
    * ``"proprio"``: ``keys.STATE`` only.
    * ``"proprio_history"``: :func:`proprio_history` of each episode's proprio with ``history`` steps.
    * ``"compressed"`` / ``"compressed_z"``: :func:`compressed_features` of ``skill_model``.

    Raises:
        ValueError: an unknown ``name``, or ``"compressed"`` without ``skill_model``.
        KeyError: the dataset has no ``keys.STATE``.
    """
    if name not in INPUTS:
        raise ValueError(f"unknown task-prediction input {name!r}; valid inputs: {list(INPUTS)}")
    td = ds.td
    present = set(td.keys(True))
    if keys.STATE not in present:
        raise KeyError(f"{ds.root}: the steps have no {keys.STATE} entry (found: {sorted(map(str, present))[:10]})")
    episode, task = _step_index(ds)
    image_keys: tuple = ()
    if name == "proprio":
        x = td.get(keys.STATE).as_subclass(torch.Tensor).float().clone()
    elif name == "full":
        parts = [td.get(keys.STATE).as_subclass(torch.Tensor).float()]
        if keys.OBJECT_STATE in present:
            parts.append(td.get(keys.OBJECT_STATE).as_subclass(torch.Tensor).float())
        x = torch.cat(parts, -1)
        wanted = CAMERA_KEYS if camera_keys is None else tuple(tuple(k) if isinstance(k, list) else k for k in camera_keys)
        image_keys = tuple(k for k in wanted if k in present)
    elif name == "proprio_history":
        x = torch.cat([proprio_history(ds.episode(e).get(keys.STATE).as_subclass(torch.Tensor).float(), history)
                       for e in ds.episode_ids], 0)
    else:
        if skill_model is None:
            raise ValueError(
                f"the {name!r} input needs a pretrained skill model (skill_model=<pretrain-skills run dir>); "
                "pass one or drop it from inputs"
            )
        x = compressed_features(skill_model, ds, with_z=name == "compressed_z", batch_size=batch_size)
    if x.shape[0] != episode.shape[0]:
        raise ValueError(f"{ds.root}: {name} features have {x.shape[0]} rows for {episode.shape[0]} steps")
    return StepFeatures(name, x, task, episode, images=td if image_keys else None, image_keys=image_keys)


# ============================================================================ classifier
class TaskClassifier(nn.Module):
    """Observation → task logits: standardised features (+ camera encoders) → a two-layer MLP (Paper A, App. A).

    The low-dimensional features are standardised with the training set's mean and std (buffers set by
    :meth:`set_normalization`; constant dims are left unscaled). Each camera gets its own encoder
    (:func:`~torchrl_skills.modules.encoders.make_camera_encoder`: ``"resnet18"`` as the paper, ``"conv"`` at CPU
    scale) whose features are concatenated to the standardised vector. The MLP has one hidden ReLU layer per
    entry of ``hidden`` (Paper A: one of 1024, i.e. two linear layers).

    Args:
        in_dim (int): size of the low-dimensional features.
        num_classes (int): number of tasks.

    Keyword Args:
        hidden (sequence of int): MLP hidden widths.
        num_cameras (int): camera inputs (uint8 or float ``[N, 3, H, W]``).
        camera (str): camera encoder kind.
        camera_dim (int): features per camera.

    Examples:
        >>> clf = TaskClassifier(4, 3, hidden=(8,), num_cameras=1, camera="conv", camera_dim=8)
        >>> clf(torch.zeros(2, 4), [torch.zeros(2, 3, 16, 16, dtype=torch.uint8)]).shape
        torch.Size([2, 3])
    """

    def __init__(self, in_dim: int, num_classes: int, *, hidden: Sequence[int] = (1024,), num_cameras: int = 0,
                 camera: str = "conv", camera_dim: int = 64) -> None:
        super().__init__()
        from torchrl_skills.modules.encoders import make_camera_encoder
        from torchrl_skills.modules.heads import make_mlp

        if num_classes < 2:
            raise ValueError(f"TaskClassifier: num_classes must be >= 2, got {num_classes}")
        self.cameras = nn.ModuleList([make_camera_encoder(camera, out_dim=camera_dim) for _ in range(num_cameras)])
        self.register_buffer("mean", torch.zeros(in_dim))
        self.register_buffer("std", torch.ones(in_dim))
        self.mlp = make_mlp(in_dim + num_cameras * camera_dim, num_classes, tuple(hidden))

    def set_normalization(self, x: torch.Tensor) -> None:
        """Standardise with the mean / std of ``x [N, in_dim]`` (std below 1e-6 is replaced by 1)."""
        std = x.std(0) if x.shape[0] > 1 else torch.ones_like(x[0])
        self.mean.copy_(x.mean(0))
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor, images: Sequence[torch.Tensor] = ()) -> torch.Tensor:
        if len(images) != len(self.cameras):
            raise ValueError(f"TaskClassifier: built for {len(self.cameras)} cameras, got {len(images)} image inputs")
        parts = [(x - self.mean) / self.std]
        for enc, img in zip(self.cameras, images):
            img = img.float() / 255.0 if img.dtype == torch.uint8 else img.float()
            parts.append(enc(img))
        return self.mlp(torch.cat(parts, -1))


def _batches(n: int, batch_size: int, generator: torch.Generator | None):
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    for i in range(0, n, batch_size):
        yield order[i:i + batch_size]


def train_classifier(clf: TaskClassifier, feats: StepFeatures, rows: torch.Tensor, labels: torch.Tensor, *,
                     epochs: int, batch_size: int, lr: float, weight_decay: float = 0.0, seed: int = 0,
                     device: str | torch.device = "cpu", desc: str = "task-prediction") -> list[float]:
    """Fit ``clf`` with Adam and cross-entropy on the steps ``rows`` of ``feats``; returns the mean loss per epoch.

    The normalisation is set from the training rows first. Minibatches are drawn without replacement from a
    generator seeded with ``seed`` (a progress bar shows the loss).

    Args:
        clf: the classifier (moved to ``device``).
        feats: the inputs.
        rows: int64 step indices to train on.
        labels: int64 class of each of ``rows`` (0 … num_classes - 1).

    Raises:
        ValueError: no training rows, or ``epochs`` / ``batch_size`` < 1.
    """
    from torchrl_skills.utils.run import progress

    if rows.numel() == 0:
        raise ValueError("train_classifier: no training steps")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"train_classifier: epochs and batch_size must be >= 1, got {epochs}, {batch_size}")
    clf.to(device)
    clf.set_normalization(feats.x[rows].to(device))
    opt = torch.optim.Adam(clf.parameters(), lr=lr, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(int(seed))
    losses: list[float] = []
    n_batches = -(-rows.numel() // batch_size)
    bar = progress(total=epochs * n_batches, desc=desc, leave=False)
    clf.train()
    for _ in range(epochs):
        total, count = 0.0, 0
        for b in _batches(rows.numel(), batch_size, gen):
            r = rows[b]
            imgs = [im.to(device) for im in feats.camera_batch(r)]
            logits = clf(feats.x[r].to(device), imgs)
            loss = nn.functional.cross_entropy(logits, labels[b].to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * r.numel()
            count += r.numel()
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        losses.append(total / count)
    bar.close()
    return losses


@torch.no_grad()
def predict_tasks(clf: TaskClassifier, feats: StepFeatures, rows: torch.Tensor, *, batch_size: int = 1024,
                  device: str | torch.device = "cpu") -> torch.Tensor:
    """argmax class of each step of ``rows`` (int64 ``[len(rows)]``)."""
    clf.eval()
    out = []
    for i in range(0, rows.numel(), batch_size):
        r = rows[i:i + batch_size]
        imgs = [im.to(device) for im in feats.camera_batch(r)]
        out.append(clf(feats.x[r].to(device), imgs).argmax(-1).cpu())
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.int64)


# ============================================================================ metrics and figure
def task_prediction_metrics(pred: torch.Tensor, target: torch.Tensor, num_classes: int,
                            names: Sequence[str] | None = None) -> dict:
    """Accuracy, chance levels, per-task accuracy and the confusion matrix of step-level task predictions.

    Args:
        pred: int64 predicted class per step.
        target: int64 true class per step.
        num_classes: K.
        names: the class names (default ``"0"`` … ``"K-1"``).

    Returns:
        ``accuracy``; ``balanced_accuracy`` (mean of the per-task accuracies, chance 1/K whatever the episode
        lengths); ``chance`` (the accuracy of always predicting the most frequent test task); ``uniform_chance``
        (1/K); ``per_task`` ``{name: accuracy}`` (None for a task without test steps); ``confusion`` (counts,
        rows = true task, columns = predicted); ``num_steps``.

    Examples:
        >>> m = task_prediction_metrics(torch.tensor([0, 0, 1, 0]), torch.tensor([0, 0, 1, 1]), 2, ["a", "b"])
        >>> m["accuracy"], m["balanced_accuracy"], m["chance"], m["per_task"], m["confusion"]
        (0.75, 0.75, 0.5, {'a': 1.0, 'b': 0.5}, [[2, 0], [1, 1]])
    """
    pred = torch.as_tensor(pred, dtype=torch.int64).reshape(-1)
    target = torch.as_tensor(target, dtype=torch.int64).reshape(-1)
    if pred.shape != target.shape or pred.numel() == 0:
        raise ValueError(f"task_prediction_metrics: need equal, non-empty pred / target, got {tuple(pred.shape)}, "
                         f"{tuple(target.shape)}")
    names = list(names) if names is not None else [str(i) for i in range(num_classes)]
    conf = torch.bincount(target * num_classes + pred, minlength=num_classes * num_classes).reshape(num_classes, num_classes)
    support = conf.sum(1)
    per = [float(conf[k, k] / support[k]) if support[k] else None for k in range(num_classes)]
    valid = [p for p in per if p is not None]
    return {
        "accuracy": float((pred == target).float().mean()),
        "balanced_accuracy": float(np.mean(valid)),
        "chance": float(support.max() / support.sum()),
        "uniform_chance": 1.0 / num_classes,
        "per_task": dict(zip(names, per)),
        "confusion": conf.tolist(),
        "num_steps": int(target.numel()),
    }


def plot_confusion(confusions: Mapping[str, Sequence[Sequence[int]]], path: str | os.PathLike,
                   names: Sequence[str], *, accuracies: Mapping[str, float] | None = None) -> Path:
    """One row-normalised confusion matrix per input, side by side, as a PNG.

    Args:
        confusions: ``{input: K x K counts}`` (rows = true task).
        path: the PNG.
        names: task names (row / column labels).

    Keyword Args:
        accuracies: ``{input: test accuracy}`` shown in the panel titles.

    Examples:
        >>> import tempfile, os
        >>> plot_confusion({"proprio": [[3, 1], [0, 4]]}, os.path.join(tempfile.mkdtemp(), "c.png"), ["a", "b"]).name
        'c.png'
    """
    from torchrl_skills.evaluation.plots import _pyplot, _save

    plt = _pyplot()
    n = len(confusions)
    K = len(names)
    size = max(3.0, 0.35 * K + 1.5)
    fig, axes = plt.subplots(1, n, figsize=(size * n, size + 0.6), squeeze=False)
    for ax, (inp, conf) in zip(axes[0], confusions.items()):
        c = np.asarray(conf, dtype=float)
        rows = c.sum(1, keepdims=True)
        norm = np.divide(c, rows, out=np.zeros_like(c), where=rows > 0)
        ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
        title = inp if accuracies is None or inp not in accuracies else f"{inp}: {100 * accuracies[inp]:.0f} %"
        ax.set_title(title, fontsize=9)
        ax.set_xticks(range(K), names, rotation=90, fontsize=6)
        ax.set_yticks(range(K), names, fontsize=6)
        ax.set_xlabel("predicted", fontsize=7)
        ax.set_ylabel("true task", fontsize=7)
    fig.tight_layout()
    path = _save(fig, path)
    plt.close(fig)
    return path
