"""Smoke-sized recipe runs for tests: a pretrain-skills run and a finetune-skills run on Lift from it."""
from __future__ import annotations

from pathlib import Path

__all__ = ["smoke_skill_runs"]


def smoke_skill_runs(root: str | Path, demos: str | Path | None = None) -> dict:
    """Write synthetic multitask demos (unless ``demos`` is given), pretrain the smoke skill model on Stack +
    PickPlaceCan for 1 epoch under ``<root>/pre``, and finetune it on Lift with the smoke preset under ``<root>/ft``
    (its closed-loop evaluation in robosuite included).

    Returns:
        ``{"demos", "pre", "ft", "finetune" (the finetune job's summary), "finetune_cfg"}``.
    """
    from torchrl_skills.recipes import finetune_skills as F
    from torchrl_skills.recipes import pretrain_skills as P
    from torchrl_skills.testing.data import write_multitask_demos

    root = Path(root)
    if demos is None:
        demos = root / "demos"
        write_multitask_demos(demos)
    pc = P.smoke()
    pc.data.root, pc.data.tasks, pc.log.run_dir = str(demos), ["Stack", "PickPlaceCan"], str(root / "pre")
    pc.optim.epochs, pc.segmentation_demos = 1, 0
    P.main(pc)
    fc = F.smoke()
    fc.pretrained, fc.log.run_dir = str(root / "pre"), str(root / "ft")
    fc.data.root, fc.data.tasks, fc.eval.dataset_task = str(demos), ["Lift"], "Lift"
    return {"demos": Path(demos), "pre": root / "pre", "ft": root / "ft", "finetune": F.main(fc), "finetune_cfg": fc}
