"""The demos a job trains and validates on (:class:`~torchrl_skills.data.DemoDataset` subsets of a DataConfig)."""
from __future__ import annotations

from pathlib import Path

from torchrl_skills.training.configs import DataConfig

__all__ = ["open_demos", "open_validation_demos", "validation_loader", "check_task_ids"]


def open_demos(cfg: DataConfig, *, tasks: list[str] | None = None):
    """The :class:`~torchrl_skills.data.DemoDataset` subset a recipe trains on.

    Raises:
        FileNotFoundError: no dataset at ``cfg.root`` (run ``torchrl-skills collect-demos`` first).
    """
    from torchrl_skills.data import DemoDataset

    root = Path(cfg.root)
    if not root.exists():
        raise FileNotFoundError(
            f"no demo dataset at {root}; collect one with `torchrl-skills collect-demos` or set data.root=..."
        )
    ds = DemoDataset.open(root)
    tasks = list(tasks if tasks is not None else cfg.tasks)
    if tasks:
        ds = ds.filter(tasks=tasks)
    if cfg.num_demos:
        ds = ds.first_n(cfg.num_demos)  # the first N of each task left in the subset
    if ds.num_episodes == 0:
        raise ValueError(
            f"{root}: no episodes left for tasks={tasks or 'all'} "
            f"(tasks here: {[t['name'] for t in ds.metadata['tasks']]})"
        )
    return ds


def open_validation_demos(cfg: DataConfig, *, tasks: list[str] | None = None):
    """The validation demos of ``cfg``: episodes ``num_demos .. num_demos + val_demos - 1`` of each task (None when
    ``cfg.val_demos`` is 0). They never overlap :func:`open_demos`'s training set.

    Raises:
        ValueError: a task has fewer than ``num_demos + val_demos`` demos (the message names the task).
    """
    if not cfg.val_demos:
        return None
    from torchrl_skills.data import DemoDataset

    ds = DemoDataset.open(Path(cfg.root))
    tasks = list(tasks if tasks is not None else cfg.tasks)
    if tasks:
        ds = ds.filter(tasks=tasks)
    try:
        return ds.demo_range(cfg.num_demos, cfg.num_demos + cfg.val_demos)
    except ValueError as e:
        raise ValueError(f"{e}; data.num_demos={cfg.num_demos} + data.val_demos={cfg.val_demos} demos per task are "
                         "needed (lower data.val_demos, or 0 for no validation)") from None


def validation_loader(cfg: DataConfig, batch_size: int | None = None):
    """An unshuffled EpisodeLoader over :func:`open_validation_demos` (None without validation demos), for
    :func:`fit_model`'s ``val_loader``."""
    ds = open_validation_demos(cfg)
    return None if ds is None else ds.episode_loader(batch_size or cfg.batch_size, shuffle=False)


def check_task_ids(ds, num_tasks: int, where: str) -> None:
    """Refuse demos whose task ids do not fit a model's task embedding of ``num_tasks`` (``where`` names the config).

    Raises:
        ValueError: the largest task id is ``num_tasks`` or more (the message gives the dataset's table size).
    """
    if num_tasks <= 0:
        return
    top = max(ds.episode_task_ids)
    if top >= num_tasks:
        raise ValueError(
            f"{ds.root}: task ids go up to {top} but {where}.num_tasks={num_tasks}; set {where}.num_tasks="
            f"{len(ds.metadata['tasks'])} (the dataset's task table size)"
        )
