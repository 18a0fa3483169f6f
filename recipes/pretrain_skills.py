"""Pretrain parameterized skills (q, π^K, π^Z, π^A) on multi-task demos with the ELBO of Paper A (Eq. 4).

``torchrl-skills pretrain-skills --preset cpu data.root=runs/skills/demos data.tasks=[Stack,PickPlaceCan]``

Reads a :class:`~torchrl_skills.data.DemoDataset`, trains the skill model on whole padded episodes, and writes
``<log.run_dir>/checkpoints/ckpt_<epoch>.pt`` every ``optim.checkpoint_every`` epochs (the paper keeps every 5th
epoch, for finetuning from several pretraining amounts) plus ``config.json``. Re-running the same command resumes
from the last checkpoint. At the end it plots a Figure-2-style segmentation of a few demos (argmax q(k_t)) to
``segmentation.png`` and reports how the skills segment the data (mean segment length, usage).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Algorithm 1, §4.3, App. C.1.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_skills import keys
from torchrl_skills.utils import make_logger
from torchrl_skills.utils.distributed import is_main
from torchrl_skills.training import (
    ActingConfig, DataConfig, LogConfig, OptimConfig, acting_report, check_task_ids, fit_model, load_bc_model,
    open_demos, open_validation_demos, start_run, validation_loader,
)
from torchrl_skills.evaluation.report import format_acting

log = logging.getLogger(__name__)


@dataclass
class SkillLossConfig:
    """Weights and variants of ParameterizedSkillLoss (defaults: Paper A, Appendix C.1)."""

    kl_k_weight: float = 0.1
    """Weight of KL(q(k) || π^K) (paper: 0.1)."""
    kl_z_weight: float = 0.01
    """Weight of the z term (paper: 0.01)."""
    norm_weight: float = 0.1
    """Skill-parameter norm penalty (paper: 0.1)."""
    z_term: str = "mse"
    """"mse" (the reference code: Eq. 4's Gaussian KL with constant variances) or "kl" (Eq. 4 with π^Z's std)."""
    norm_on: str = "argmax"
    """Norm penalty on the argmax-q skill's z ("argmax", DEPS) or q-weighted ("expected")."""
    z_noise_std: float = 0.0
    """Extra Gaussian noise on z while training, on top of q's std (DEPS's 1/100 is q's fixed std)."""
    z_stat: str = "mean"
    """The z that the z term and the norm penalty read: q's "mean" (DEPS) or the "sample"."""
    detached_nll_weight: float = 0.0
    """Weight of an extra NLL with detached skill weights (the reference code's "corrected" term: 1)."""
    finetune_z: str = "mean"
    """z while finetuning: π^Z's "mean" (DEPS) or a "sample" of π^Z."""
    switch_weight: float = 0.0
    """Skill-duration prior: weight of the probability that q switches skill between steps (0 = none, the paper)."""

    def __post_init__(self):
        if self.z_term not in ("kl", "mse"):
            raise ValueError(f"loss.z_term must be 'kl' or 'mse', got {self.z_term!r}")
        if self.norm_on not in ("argmax", "expected"):
            raise ValueError(f"loss.norm_on must be 'argmax' or 'expected', got {self.norm_on!r}")
        if self.z_stat not in ("mean", "sample"):
            raise ValueError(f"loss.z_stat must be 'mean' or 'sample', got {self.z_stat!r}")
        if self.finetune_z not in ("mean", "sample"):
            raise ValueError(f"loss.finetune_z must be 'mean' or 'sample', got {self.finetune_z!r}")
        for name in ("kl_k_weight", "kl_z_weight", "norm_weight", "z_noise_std", "detached_nll_weight", "switch_weight"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"loss.{name} must be finite and >= 0, got {getattr(self, name)}")


def _model_config(**kw):
    from torchrl_skills.modules.skills import SkillModelConfig

    return SkillModelConfig(**kw)


def _smoke_model(num_tasks: int = 4):
    """The smoke presets' tiny skill model (K = 3, Z = 2, widths 16, state features; shared with skills-pipeline)."""
    return _model_config(
        num_skills=3, param_dim=2, image_keys=(), state_dim=9, object_state_dim=23, num_tasks=num_tasks, task_embed_dim=4,
        q_hidden=16, q_layers=1, q_head_hidden=(16,), prior_hidden=16, prior_layers=1, prior_head_hidden=(16,),
        lstm_hidden=16, markov_w_hidden=16, compression_hidden=(16,), subpolicy_mlp=(16,), n_components=1,
    )


def _cpu_model(num_tasks: int = 4, object_state_dim: int = 23):
    """The cpu presets' skill model (K = 6, Z = 8, LSTM π^A, widths 64, state features; shared with skills-pipeline)."""
    return _model_config(
        num_skills=6, param_dim=8, subpolicy="lstm", image_keys=(), state_dim=9, object_state_dim=object_state_dim, num_tasks=num_tasks,
        task_embed_dim=8, q_hidden=64, q_layers=1, q_head_hidden=(64,), prior_hidden=64, prior_layers=1,
        prior_head_hidden=(64,), lstm_hidden=64, markov_w_hidden=32, compression_hidden=(64, 64), subpolicy_mlp=(64,),
        n_components=1, action_min_scale=0.05,
    )


@dataclass
class PretrainSkillsConfig:
    """pretrain-skills: multi-task demos in, skill-model checkpoints out."""

    data: DataConfig = field(default_factory=DataConfig)
    """Demos (the pretraining tasks)."""
    model: object = field(default_factory=_model_config)
    """SkillModelConfig (sizes, inputs, subpolicy variant)."""
    loss: SkillLossConfig = field(default_factory=SkillLossConfig)
    """Loss weights."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Epochs, lr, checkpoints, seed."""
    log: LogConfig = field(default_factory=lambda: LogConfig(run_dir="runs/skills/pretrain"))
    """Run directory and logger."""
    segmentation_demos: int = 4
    """Demos drawn in segmentation.png after training (0 = no figure)."""
    acting: ActingConfig = field(default_factory=ActingConfig)
    """What the pretrained model does as a policy: teacher-forced action scores and π^A's use of the state on the
    validation (else training) demos, always; closed-loop rollouts on acting.tasks, against the pretrained BC of
    acting.bc on the same initial states when given (acting.json)."""

    def __post_init__(self):
        if self.segmentation_demos < 0:
            raise ValueError(f"segmentation_demos must be >= 0, got {self.segmentation_demos}")


def smoke() -> PretrainSkillsConfig:
    """Seconds: a tiny model, 2 epochs (tests point data.root at a synthetic dataset); teacher-forced acting scores
    only (acting.tasks=[robosuite/Lift] adds the closed loop on the smoke demos' task)."""
    model = _smoke_model(num_tasks=4)
    return PretrainSkillsConfig(
        data=DataConfig(root="runs/smoke/demos", batch_size=2), model=model,
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1),
        log=LogConfig(run_dir="runs/smoke/pretrain-skills", backend="none"), segmentation_demos=2,
    )


def cpu() -> PretrainSkillsConfig:
    """Minutes on a 2-core CPU (the skills-pipeline cpu sizes): state features (proprio + padded object state +
    task id), K = 6, widths 64, 30 epochs on the pipeline's pretraining tasks."""
    model = _cpu_model(num_tasks=4, object_state_dim=23)
    return PretrainSkillsConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=4,
                        tasks=["robosuite/Stack", "robosuite/PickPlaceCan", "robosuite/PickPlaceMilk"]),
        model=model, optim=OptimConfig(epochs=30, lr=2e-3, checkpoint_every=10, grad_clip=1.0, num_threads=1),
        log=LogConfig(run_dir="runs/skills/pretrain"),
        acting=ActingConfig(tasks=["robosuite/PickPlaceCan", "robosuite/Stack"], num_rollouts=20),
    )


def paper() -> PretrainSkillsConfig:
    """Paper A's sizes (GPU): two 128-px cameras with ResNet-18, 1024-wide nets, K = 10, Z = 2 (the paper's; the
    library's default is 4), the LSTM π^A of the paper's text, 20 epochs, batch 3."""
    return PretrainSkillsConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=3), model=_model_config(param_dim=2),
        optim=paper_optim(),
        log=LogConfig(run_dir="runs/skills/pretrain"),
    )


#: LIBERO-90 has 90 tasks: a dataset imported from all of its files has a 90-row task table (the task id input)
LIBERO_90_TASKS = 90
#: demos 0-44 of each task train, 45-49 are Paper A's validation demos (its Appendix A): the libero90 presets
#: log their loss after every epoch (data.val_demos)
LIBERO_TRAIN_DEMOS = 45
LIBERO_VAL_DEMOS = 5


def paper_optim() -> OptimConfig:
    """Paper A's optimisation (Appendix C) for pretraining and finetuning alike: 20 epochs of Adam at lr 3e-4, a
    checkpoint every 5 (the pretraining sizes PT = 5, 10, 15, 20), on a GPU."""
    return OptimConfig(epochs=20, lr=3e-4, checkpoint_every=5, device="cuda")


def libero90_data(root: str = "runs/libero90/demos", batch_size: int = 3) -> DataConfig:
    """Paper A's LIBERO-90 pretraining data: the 80 tasks outside Appendix B's 10, demos 0-44 of each for training
    and 45-49 for the validation loss, from a dataset imported with import_libero."""
    from torchrl_skills.envs.libero import paper_a_libero_split

    train, _ = paper_a_libero_split()
    return DataConfig(root=root, tasks=train, num_demos=LIBERO_TRAIN_DEMOS, val_demos=LIBERO_VAL_DEMOS,
                      batch_size=batch_size)


def libero90() -> PretrainSkillsConfig:
    """Paper A on LIBERO-90 (GPU): its 80 pretraining tasks (all but Appendix B's 10), demos 0-44 of each (45-49:
    the validation loss after every epoch), two 128²
    cameras with ResNet-18, 1024-wide nets, K = 10, Z = 2 (the paper's), the LSTM π^A of the paper's text, 20 epochs
    of batch 3 at lr 3e-4, a checkpoint every 5. data.root is a dataset imported from the LIBERO-90 HDF5 files with
    import_libero (docs/libero.md)."""
    return PretrainSkillsConfig(
        data=libero90_data(), model=_model_config(num_tasks=LIBERO_90_TASKS, param_dim=2), optim=paper_optim(),
        log=LogConfig(run_dir="runs/libero90/pretrain-skills"),
    )


def _libero_smoke_model(num_tasks: int = LIBERO_90_TASKS):
    """The libero-smoke skill model: both 128² cameras through the small conv encoder, the 9-d state, a task id,
    K = 3, Z = 2, widths 16 (the LIBERO keys and shapes of libero90, at CPU size)."""
    return _model_config(
        num_skills=3, param_dim=2, camera="conv", camera_dim=8, state_dim=9, object_state_dim=0, num_tasks=num_tasks,
        task_embed_dim=4, q_hidden=16, q_layers=1, q_head_hidden=(16,), prior_hidden=16, prior_layers=1,
        prior_head_hidden=(16,), lstm_hidden=16, markov_w_hidden=16, compression_hidden=(16,), subpolicy_mlp=(16,),
        n_components=1,
    )


def libero_smoke() -> PretrainSkillsConfig:
    """Seconds on CPU: libero90's inputs (two 128² cameras, 9-d state, task id) with a tiny conv model, 2 epochs on
    every task of runs/libero-smoke/demos (an import_libero dataset; tests import generated LIBERO files)."""
    return PretrainSkillsConfig(
        data=DataConfig(root="runs/libero-smoke/demos", batch_size=2), model=_libero_smoke_model(),
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1, num_threads=1),
        log=LogConfig(run_dir="runs/libero-smoke/pretrain-skills", backend="none"), segmentation_demos=0,
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper, "libero90": libero90, "libero-smoke": libero_smoke}


#: kept for the recipes that import it from here
_check_task_ids = check_task_ids


def posterior_skill_sequences(model, batch) -> list[torch.Tensor]:
    """argmax q(k_t | τ) of each (valid part of each) episode of a padded ``[B, T]`` batch."""
    from torchrl.modules import set_recurrent_mode

    td = batch.copy()
    with torch.no_grad(), set_recurrent_mode(True):
        model.encoder(td)
        model.q(td)
    idx = td.get(model.q.tensor_keys.logits).argmax(-1)
    mask = td.get(keys.MASK, None)
    lengths = mask.sum(-1).tolist() if mask is not None else [td.shape[1]] * td.shape[0]
    return [idx[b, : int(n)] for b, n in enumerate(lengths)]


def segmentation_report(model, ds, run_dir: Path, num_demos: int, name: str = "segmentation.png", *,
                        tolerance: int = 3, n_random: int = 100) -> dict:
    """Segment every demo of ``ds`` with q, plot up to ``num_demos`` of them and return segment statistics.

    When the demos carry the expert's phases (``keys.EXPERT_PHASE``, as scripted robosuite demos do), the
    segmentation is scored against them (:func:`~torchrl_skills.evaluation.segmentation.score_segmentation`:
    NMI, boundary precision / recall / F1 within ±``tolerance`` steps, the same scores of ``n_random`` random
    segmentations with the same segment lengths, skills per task) under ``"vs_phases"``, and the phases are drawn
    under the skills. ``"mechanism"`` holds :func:`~torchrl_skills.evaluation.mechanism.skill_mechanism`.
    """
    from torchrl_skills.evaluation.mechanism import skill_mechanism
    from torchrl_skills.evaluation.metrics import segment_statistics
    from torchrl_skills.evaluation.plots import plot_skill_segmentation
    from torchrl_skills.evaluation.segmentation import score_segmentation

    model.eval()
    all_seqs, titles, frames, phases, task_ids = [], [], [], [], []
    names = {t["task_id"]: t["name"] for t in ds.metadata["tasks"]}
    for batch in ds.episode_loader(batch_size=8, shuffle=False):
        seqs = posterior_skill_sequences(model, batch)
        all_seqs += seqs
        ids = batch[keys.TASK_ID][:, 0].reshape(-1).tolist()
        task_ids += [names.get(int(t), str(t)) for t in ids]
        titles += [f"{names.get(int(t), t)} (demo {int(e)})" for t, e in zip(ids, batch[keys.EPISODE][:, 0])]
        if keys.EXPERT_PHASE in batch.keys(True):
            phases += [batch[keys.EXPERT_PHASE][b, : len(s)] for b, s in enumerate(seqs)]
        if keys.IMAGE in batch.keys(True):
            frames += [batch[keys.IMAGE][b, : len(s)] for b, s in enumerate(seqs)]
    stats = segment_statistics(all_seqs, num_skills=model.config.num_skills)
    if phases:
        stats["vs_phases"] = score_segmentation(all_seqs, phases, model.config.num_skills, tolerance=tolerance,
                                                task_ids=task_ids, n_random=n_random)
    stats["mechanism"] = skill_mechanism(model, ds.episode_loader(batch_size=8, shuffle=False))
    if num_demos:
        # one demo per task first, then fill up
        order, seen = [], set()
        for i, t in enumerate(task_ids):
            if t not in seen:
                seen.add(t)
                order.append(i)
        order += [i for i in range(len(titles)) if i not in order]
        pick = order[:num_demos]
        plot_skill_segmentation(
            [all_seqs[i] for i in pick], run_dir / name, titles=[titles[i] for i in pick],
            frames=[frames[i] for i in pick] if frames else None, num_skills=model.config.num_skills,
            phases=[phases[i] for i in pick] if phases else None,
            phase_names=ds.metadata.get("expert_phases") if phases else None,
        )
    return stats


def pretrained_acting(model, cfg: PretrainSkillsConfig, ds, run_dir: Path) -> dict:
    """:func:`~torchrl_skills.training.acting_report` of the pretrained model (with the BC run of
    ``cfg.acting.bc`` as the reference), logged and written to ``<run_dir>/acting.json``."""
    import json
    import os

    from torchrl_skills.utils.config import json_safe

    bc = load_bc_model(cfg.acting.bc, device=cfg.optim.device)[0] if cfg.acting.bc else None
    report = acting_report(model, cfg.acting, ds, open_validation_demos(cfg.data), bc_actor=bc)
    log.info("pretrain-skills acting diagnostics:\n%s", format_acting(report))
    tmp = run_dir / "acting.json.tmp"
    tmp.write_text(json.dumps(json_safe(report), indent=1))
    os.replace(tmp, run_dir / "acting.json")
    return report


def main(cfg: PretrainSkillsConfig) -> dict:
    """Pretrain; returns the final epoch's metrics, the checkpoint path and the segmentation statistics."""
    from torchrl_skills.modules.normalization import fit_input_normalization
    from torchrl_skills.modules.skills import make_skill_model
    from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss

    start = time.time()
    run_dir = start_run(cfg)
    ds = open_demos(cfg.data)
    _check_task_ids(ds, cfg.model.num_tasks, "model")
    log.info("pretrain-skills: %d episodes, %d steps, tasks %s", ds.num_episodes, ds.num_steps,
             sorted({t["name"] for t in ds.metadata["tasks"] if t["task_id"] in set(ds.episode_task_ids)}))
    model = make_skill_model(cfg.model).to(cfg.optim.device)
    fit_input_normalization(model, ds)  # the training demos' statistics, stored in every checkpoint
    loss = ParameterizedSkillLoss.from_model(model, **dataclasses.asdict(cfg.loss))
    loader = ds.episode_loader(cfg.data.batch_size, shuffle=True, seed=cfg.optim.seed)
    logger = make_logger(cfg.log.backend, run_dir, "pretrain-skills", project=cfg.log.project)
    out = fit_model(loss, model, loader, cfg.optim, run_dir, kind="skills", model_config=cfg.model, logger=logger,
                    desc="pretrain-skills", val_loader=validation_loader(cfg.data))
    stats = segmentation_report(model, ds, run_dir, cfg.segmentation_demos) if ds.num_episodes and is_main() else {}
    acting = pretrained_acting(model, cfg, ds, run_dir) if is_main() else {}
    last = out["history"][-1] if out["history"] else {}
    return {
        "epochs": out["epoch"],
        "resumed_from": out["resumed_from"],
        "checkpoint": str(out["ckpt"]),
        "final": {k: v for k, v in last.items() if isinstance(v, (int, float))},
        "segments": stats,
        "segmentation_png": str(run_dir / "segmentation.png") if cfg.segmentation_demos else None,
        "acting": acting,
        "wall_time_s": round(time.time() - start, 1),
    }
