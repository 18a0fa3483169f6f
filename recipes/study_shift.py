"""Paper B's distribution-shift study for one shift: pretrain per magnitude, adapt by BC, evaluate, plot.

``torchrl-skills study-shift --preset cpu shift=camera`` sweeps one shift (``task``, ``camera``, ``color``,
``noise``, ``morphology``) over its magnitudes. Per (magnitude, objective, encoder seed of ``pretrain.seeds``)
it pretrains a FitVid encoder on that magnitude's videos, measures it (KL per frame, active dims, frozen probe)
and gates it against random inits; per (adaptation mode, number of demos) it trains ``num_seeds`` BC policies on
the target's demos, keeps the ``keep_seeds`` with the lowest held-out action MSE and evaluates them in the target
env. The references (oracle state once, the random CNN frozen and a CNN trained from scratch once per encoder
seed) run per demo count. Results go to ``<run_dir>/<shift>/``: ``cells/*.json`` (one per finished cell, written
atomically: a rerun skips them), ``encoders.csv``, ``results.csv`` (one row per cell), ``summary.csv`` (the
encoder as the unit, per demo count and pooled, Figure 4's aggregation), ``verdicts.csv`` (the T1-T3 contrasts)
and ``figure.png`` (success vs magnitude, frozen vs LP-FT, reference lines). See ``docs/study-shift.md``.

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning from Videos Hard for
    Control?", §3-§4, Figure 4 and Appendix A.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from torchrl_skills import keys
from torchrl_skills.utils.config import config_to_dict, save_config
from torchrl_skills.utils.run import make_logger, seed_everything

__all__ = ["StudyShiftConfig", "DataConfig", "PretrainConfig", "BCConfig", "EvalConfig", "PRESETS", "main"]

log = logging.getLogger(__name__)

_SHIFTS = ("task", "camera", "color", "noise", "morphology")
_OBJECTIVES = ("vae", "fp", "fp_action", "tcn")
_MODES = ("frozen", "lpft", "finetune")
_REFERENCES = ("state", "random_cnn", "scratch_cnn")
_MODELS = ("smoke", "cpu", "paper")


@dataclass
class DataConfig:
    """Shift datasets (cached under ``root``; see ``torchrl_skills.envs.shift_datasets``)."""

    #: where datasets are cached (shared by studies; a complete dataset is reused)
    root: str = "runs/data/shift"
    #: pretraining videos per magnitude (Paper B: 200)
    num_videos: int = 200
    #: held-out validation demos for the offline seed selection
    val_demos: int = 10
    #: image size (None: 64 for MetaWorld shifts, 84 for robosuite shifts, as Paper B)
    image_size: Optional[int] = None
    #: episode step limit (None: 100 for MetaWorld, 80 for robosuite Lift)
    horizon: Optional[int] = None
    #: target task (None: drawer-open-v3 for MetaWorld shifts, Lift for robosuite shifts)
    task: Optional[str] = None
    #: simulator of the noise shift: robosuite (Lift, as Paper B) or metaworld (None: robosuite); others are fixed
    suite: Optional[str] = None
    #: action-noise std of the expert in the target / in-distribution data (Paper B §4.4: 0.05)
    expert_noise: float = 0.05
    #: keep only successful downstream demos
    success_only_demos: bool = True

    def __post_init__(self):
        if self.num_videos < 1 or self.val_demos < 1:
            raise ValueError(f"data.num_videos and data.val_demos must be >= 1, got {self.num_videos}, {self.val_demos}")
        if self.expert_noise < 0:
            raise ValueError(f"data.expert_noise must be >= 0, got {self.expert_noise}")


@dataclass
class PretrainConfig:
    """Encoder pretraining (one encoder per magnitude and objective)."""

    #: objectives: vae (β-VAE reconstruction), fp (forward prediction, n=5), fp_action (action-conditioned), tcn
    objectives: list[str] = field(default_factory=lambda: list(_OBJECTIVES))
    #: FitVid size preset (torchrl_skills.modules.FITVID_PRESETS: smoke, cpu, paper)
    model: str = "paper"
    #: gradient steps
    steps: int = 20000
    #: frames encoded per step (Paper B: twice the episode length, about 200)
    batch_frames: int = 200
    #: Adam learning rate (Paper B A.1)
    lr: float = 1e-3
    #: forward-prediction offset n (Paper B §3)
    horizon: int = 5
    #: β-VAE KL weight on the per-pixel mean squared error (Paper B gives none). 1e-6, chosen on validation data: at
    #: 1e-4 the posterior kept 2-6 nats per frame and the frozen probe did worse than a random CNN's
    beta: float = 1e-6
    #: encoder seeds per (magnitude, objective): the study's statistical unit (Paper B: 3), independent of the
    #: dataset seed; seed s is also the random-CNN and scratch references' init s
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    #: steps between held-out-video loss evaluations and encoder snapshots (None: steps / 10)
    eval_every: Optional[int] = None
    #: stop once the held-out loss has not improved by min_delta (relative) for this many evaluations (None: never)
    patience: Optional[int] = 3
    #: relative improvement of the held-out loss that counts
    min_delta: float = 0.01
    #: share of the videos held out for the validation loss
    val_fraction: float = 0.1
    #: snapshots compared by a frozen probe on the target demos (Paper B A.2); 1: the last one
    num_candidates: int = 4
    #: steps of each frozen probe (the encoder selection and the probe-MSE table)
    probe_steps: int = 300
    #: target demos of those probes (None: the smallest of bc.demo_counts). Fix it when sweeping demo counts, so
    #: every count uses the same encoder snapshot
    probe_demos: Optional[int] = None

    def __post_init__(self):
        bad = [o for o in self.objectives if o not in _OBJECTIVES]
        if bad or not self.objectives:
            raise ValueError(f"pretrain.objectives {self.objectives!r}: expected a non-empty subset of {list(_OBJECTIVES)}")
        if self.model not in _MODELS:
            raise ValueError(f"pretrain.model must be one of {_MODELS}, got {self.model!r}")
        if self.num_candidates < 1 or self.probe_steps < 1:
            raise ValueError(f"pretrain.num_candidates and pretrain.probe_steps must be >= 1, got "
                             f"{self.num_candidates}, {self.probe_steps}")
        if self.probe_demos is not None and self.probe_demos < 1:
            raise ValueError(f"pretrain.probe_demos must be >= 1 (or None), got {self.probe_demos}")
        if self.steps < 1 or self.batch_frames < 2 or not self.lr > 0:
            raise ValueError(f"pretrain: need steps >= 1, batch_frames >= 2, lr > 0; got {self.steps}, {self.batch_frames}, {self.lr}")
        self.seeds = [int(x) for x in self.seeds]
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"pretrain.seeds must be distinct encoder seeds (at least one; Paper B: 3), got {self.seeds}")
        if not self.beta >= 0:
            raise ValueError(f"pretrain.beta must be >= 0, got {self.beta}")


@dataclass
class BCConfig:
    """Downstream behaviour cloning and offline selection."""

    #: adaptation modes of pretrained encoders: frozen, lpft, finetune
    modes: list[str] = field(default_factory=lambda: ["frozen", "lpft"])
    #: reference policies: state (BC on the ground-truth state: the oracle), random_cnn (BC on a frozen randomly
    #: initialised CNN, one cell per init of pretrain.seeds), scratch_cnn (BC training that CNN end to end from its
    #: random init, finetune_steps at lr_finetune)
    references: list[str] = field(default_factory=lambda: list(_REFERENCES))
    #: downstream demo counts (Paper B: 5, 10, 25, 50, 100)
    demo_counts: list[int] = field(default_factory=lambda: [5, 10, 25, 50, 100])
    #: policy MLP hidden sizes (Paper B: 4 x 2048)
    hidden: list[int] = field(default_factory=lambda: [2048] * 4)
    #: head-only steps (frozen, state, and LP-FT's linear probe)
    steps: int = 5000
    #: steps per batch when only the head trains (Paper B: 8 x the episode length)
    batch_size: int = 800
    #: steps that train the encoder too (LP-FT's finetune phase, finetune; random_cnn runs LP-FT's schedule);
    #: None: the same as steps. LP-FT needs finetune_steps >= steps (Kumar et al. 2022; Paper B A.1)
    finetune_steps: Optional[int] = None
    #: batch when the encoder trains too (None: batch_size; Paper B uses one batch size in both phases)
    finetune_batch_size: Optional[int] = None
    #: Adam rate for head-only training (frozen, state, LP phase; Paper B: 1e-3)
    lr_probe: float = 1e-3
    #: Adam rate when the encoder trains (finetune, random CNN, FT phase; Paper B: 1e-4)
    lr_finetune: float = 1e-4
    #: checkpoints per policy compared by held-out MSE
    num_checkpoints: int = 5
    #: BC seeds per setting (Paper B: 5)
    num_seeds: int = 5
    #: seeds kept by lowest held-out MSE (Paper B: 3)
    keep_seeds: int = 3

    def __post_init__(self):
        if any(m not in _MODES for m in self.modes):
            raise ValueError(f"bc.modes {self.modes!r}: expected a subset of {list(_MODES)}")
        if any(r not in _REFERENCES for r in self.references):
            raise ValueError(f"bc.references {self.references!r}: expected a subset of {list(_REFERENCES)}")
        if not self.demo_counts or any(int(n) < 1 for n in self.demo_counts):
            raise ValueError(f"bc.demo_counts must be positive ints, got {self.demo_counts!r}")
        if not 1 <= self.keep_seeds <= self.num_seeds:
            raise ValueError(f"bc.keep_seeds must be in [1, num_seeds={self.num_seeds}], got {self.keep_seeds}")
        ft_steps = self.steps if self.finetune_steps is None else self.finetune_steps
        if self.steps < 1 or ft_steps < 1 or self.num_checkpoints < 1:
            raise ValueError(f"bc.steps, bc.finetune_steps and bc.num_checkpoints must be >= 1, got "
                             f"{self.steps}, {ft_steps}, {self.num_checkpoints}")
        if "lpft" in self.modes and ft_steps < self.steps:
            raise ValueError(
                f"bc.finetune_steps={ft_steps} < bc.steps={self.steps}: LP-FT's finetuning phase needs at least the "
                "probe's step budget (Kumar et al. 2022; Paper B A.1), or it ends where its probe ends. Raise "
                "bc.finetune_steps (or leave it None: the same as bc.steps)")


@dataclass
class EvalConfig:
    """Closed-loop evaluation in the target env."""

    #: rollouts per kept seed (Paper B: 50)
    episodes: int = 50
    #: step limit per rollout (None: the target's horizon)
    max_steps: Optional[int] = None
    #: env seed of the rollouts (every policy sees the same episodes)
    seed: int = 12345
    #: per_episode: rollout i starts from a seed of (seed, i), the same episodes on any number of workers;
    #: chained: the env is seeded once (the runs before sharded evaluation; workers must be 1)
    seeding: str = "per_episode"
    #: processes that run the rollouts (1 = this process; the results do not depend on it)
    workers: int = 1
    #: where workers > 1 run: process (local processes) or ray (a local Ray instance, or ray_address)
    backend: str = "process"
    #: the Ray cluster to join with backend=ray ('' = start a local one)
    ray_address: str = ""
    #: act with the Gaussian policy's mean (true) instead of sampling it (false: Paper B's Gaussian policy acts by
    #: sampling)
    deterministic: bool = False

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"eval.episodes must be >= 1, got {self.episodes}")
        if self.seeding not in ("per_episode", "chained"):
            raise ValueError(f"eval.seeding must be 'per_episode' or 'chained', got {self.seeding!r}")
        if self.workers < 1 or self.backend not in ("process", "ray"):
            raise ValueError(f"eval.workers must be >= 1 and eval.backend 'process' or 'ray', got {self.workers}, "
                             f"{self.backend!r}")
        if self.seeding == "chained" and self.workers > 1:
            raise ValueError("eval.seeding=chained runs in one process: set eval.workers=1 or eval.seeding=per_episode")


@dataclass
class StudyShiftConfig:
    """The study of one shift."""

    #: the shift: task, camera, color, noise, morphology
    shift: str = "camera"
    #: magnitudes to run (None: all of the shift's, in order)
    magnitudes: Optional[list[str]] = None
    #: with magnitudes=None, run only the shift's first N magnitudes (None: all); the smoke preset uses 2, so it
    #: works for every shift
    num_magnitudes: Optional[int] = None
    #: run directory; results go to <run_dir>/<shift>
    run_dir: str = "runs/study-shift"
    #: datasets
    data: DataConfig = field(default_factory=DataConfig)
    #: encoder pretraining
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    #: behaviour cloning and selection
    bc: BCConfig = field(default_factory=BCConfig)
    #: evaluation
    eval: EvalConfig = field(default_factory=EvalConfig)
    #: logger backend: wandb (offline by default), csv, none
    logger: str = "wandb"
    #: base seed (datasets, pretraining, BC seeds)
    seed: int = 0
    #: torch CPU threads (1 is far faster for these small nets on a loaded 2-core machine; restored on return)
    threads: int = 1

    def __post_init__(self):
        if self.shift not in _SHIFTS:
            raise ValueError(f"shift must be one of {list(_SHIFTS)}, got {self.shift!r}")
        if self.logger not in ("wandb", "csv", "none"):
            raise ValueError(f"logger must be wandb, csv or none, got {self.logger!r}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.num_magnitudes is not None and self.num_magnitudes < 1:
            raise ValueError(f"num_magnitudes must be >= 1 (or None: all), got {self.num_magnitudes}")


def smoke() -> StudyShiftConfig:
    """Seconds: 2 magnitudes, 2 tiny videos, 32² images, a few steps (used by the tests)."""
    return StudyShiftConfig(
        shift="camera", num_magnitudes=2, run_dir="runs/study-shift-smoke", logger="none",
        data=DataConfig(root="runs/data/shift-smoke", num_videos=2, val_demos=1, image_size=32, horizon=12,
                        success_only_demos=False),
        pretrain=PretrainConfig(objectives=["vae"], model="smoke", steps=2, batch_frames=8, probe_steps=2,
                                num_candidates=2, seeds=[0]),
        bc=BCConfig(demo_counts=[2], hidden=[32, 32], steps=3, batch_size=16,
                    num_checkpoints=2, num_seeds=2, keep_seeds=1),
        eval=EvalConfig(episodes=1, max_steps=12),
    )


def cpu() -> StudyShiftConfig:
    """One shift in at most about 150 min on a quiet 2-core CPU, replicated at the encoder: 60 videos per
    magnitude, 3 β-VAE encoders per magnitude (β 1e-6), 5 / 10 / 25 demos, 3 BC seeds per cell (keep 2), 20 sampled
    rollouts per kept seed.

    * pretraining: at most 600 steps of 16 frames, held-out loss every 100 steps, stop when it levels off
      (patience 3), 3 snapshots compared by a frozen probe; the random CNN's probe over the same 3 inits is the gate;
    * references: the oracle state, the random CNN frozen and the same CNN trained end to end (scratch), per init;
    * BC: LP-FT as Kumar et al. define it: 300 probe steps, then 300 steps of everything, batch 32 in both phases;
      selection over the whole run by held-out action MSE;
    * images 84² on robosuite (Lift), 64² on MetaWorld, as Paper B.
    """
    return StudyShiftConfig(
        shift="camera", logger="csv", run_dir="runs/study-shift-cpu",
        data=DataConfig(root="runs/data/shift-cpu", num_videos=60, val_demos=5),
        pretrain=PretrainConfig(objectives=["vae"], model="cpu", steps=600, batch_frames=16, eval_every=100,
                                patience=3, num_candidates=3, probe_steps=200, seeds=[0, 1, 2], probe_demos=10),
        bc=BCConfig(demo_counts=[5, 10, 25], hidden=[256] * 4, steps=300, batch_size=32, num_checkpoints=3,
                    num_seeds=3, keep_seeds=2),
        eval=EvalConfig(episodes=20),
    )


def paper() -> StudyShiftConfig:
    """Paper B's sizes (GPU): 200 videos, 4 objectives, demos {5,...,100}, 5 seeds (keep 3), 50 rollouts."""
    return StudyShiftConfig(shift="camera", logger="wandb", run_dir="runs/study-shift")


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def _shift_spec(cfg: StudyShiftConfig):
    """The :class:`ShiftSpec` of ``cfg`` (images 84 px on robosuite, 64 on MetaWorld, as Paper B, unless set)."""
    from torchrl_skills.envs.shift_datasets import make_shift_spec

    robosuite = cfg.shift == "morphology" or (cfg.shift == "noise" and cfg.data.suite in (None, "robosuite"))
    return make_shift_spec(cfg.shift, task=cfg.data.task, image_size=cfg.data.image_size or (84 if robosuite else 64),
                           horizon=cfg.data.horizon, expert_noise=cfg.data.expert_noise, suite=cfg.data.suite)


def _magnitudes(cfg: StudyShiftConfig, spec) -> list[str]:
    if cfg.magnitudes:
        return list(cfg.magnitudes)
    return list(spec.magnitudes)[: cfg.num_magnitudes] if cfg.num_magnitudes else list(spec.magnitudes)


def resolved(cfg: StudyShiftConfig) -> dict:
    """What the run fills in for the ``None`` fields (``--show`` prints it): the target env and the magnitudes."""
    spec = _shift_spec(cfg)
    t = spec.target
    return {"target": {"suite": t.suite, "tasks": list(t.tasks), "robots": list(t.robots), "camera": t.camera,
                       "image_size": t.image_size, "horizon": t.horizon, "expert_noise": t.noise},
            "magnitudes": _magnitudes(cfg, spec),
            "eval_max_steps": cfg.eval.max_steps or t.horizon, "run_dir": str(Path(cfg.run_dir) / cfg.shift)}


def _fingerprint(cfg: StudyShiftConfig) -> str:
    """What a finished cell depends on: everything but the run directory and the logger."""
    d = config_to_dict(cfg)
    for k in ("run_dir", "logger", "magnitudes", "num_magnitudes", "threads"):
        d.pop(k, None)
    d["bc"].pop("modes", None)
    d["bc"].pop("references", None)
    d["bc"].pop("demo_counts", None)
    d["pretrain"].pop("objectives", None)
    d["pretrain"].pop("seeds", None)  # more encoder seeds extend the study (each encoder is its own cells)
    if d["pretrain"].get("probe_demos") is None:  # None is what every run before the option did
        d["pretrain"].pop("probe_demos", None)
    for k in ("workers", "backend", "ray_address"):  # where the rollouts run does not change them
        d["eval"].pop(k, None)
    if d["eval"].get("seeding") == "chained":  # what every run before the option did
        d["eval"].pop("seeding", None)
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def main(cfg: StudyShiftConfig) -> dict:
    """Run (or resume) the study of ``cfg.shift``; returns the summary table, file paths and timings."""
    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _run(cfg)
    finally:
        torch.set_num_threads(previous_threads)


def _run(cfg: StudyShiftConfig) -> dict:
    import torch

    from torchrl_skills.envs.shift_datasets import make_collection_env, make_shift_dataset, make_target_demos
    from torchrl_skills.modules import FITVID_PRESETS, FitVidEncoder
    from torchrl_skills import studies as study

    t_start = time.perf_counter()
    seed_everything(cfg.seed)
    spec = _shift_spec(cfg)
    magnitudes = _magnitudes(cfg, spec)
    for m in magnitudes:
        spec.source(m)  # validates the label
    run_dir = Path(cfg.run_dir) / cfg.shift
    run_dir.mkdir(parents=True, exist_ok=True)
    fp = _fingerprint(cfg)
    fp_file = run_dir / "fingerprint.txt"
    if fp_file.is_file() and fp_file.read_text().strip() != fp:
        raise ValueError(
            f"{run_dir}: holds results of a different configuration (fingerprint {fp_file.read_text().strip()}, "
            f"this config {fp}); pass another run_dir=... or delete {run_dir}"
        )
    fp_file.write_text(fp)
    save_config(cfg, run_dir / "config.json")
    logger = make_logger(cfg.logger, run_dir, exp_name=f"study-{cfg.shift}", config=config_to_dict(cfg))
    image_key, state_key, object_key, action_key = keys.IMAGE, keys.STATE, keys.OBJECT_STATE, keys.ACTION
    entries = [image_key, state_key, object_key, action_key]
    timings = {}

    # ---- data: downstream demos + validation demos in the target, videos per magnitude; the dataset cache is
    # shared by studies, so two runs on one data.root take turns here instead of writing the same files
    t0 = time.perf_counter()
    from torchrl_skills.utils.lock import lock_run_dir, unlock_run_dir

    lock_run_dir(cfg.data.root, wait=True, what="dataset cache")
    try:
        success_only = cfg.data.success_only_demos
        demos = make_target_demos(spec, cfg.data.root, max(cfg.bc.demo_counts), seed=cfg.seed + 1, role="demos",
                                  success_only=success_only)
        val_ds = make_target_demos(spec, cfg.data.root, cfg.data.val_demos, seed=cfg.seed + 2, role="validation",
                                   success_only=success_only)
        videos = {m: make_shift_dataset(spec, m, cfg.data.root, cfg.data.num_videos, seed=cfg.seed) for m in magnitudes}
    finally:
        unlock_run_dir(cfg.data.root)
    val = study.load_steps(val_ds, entries)
    demo_cache: dict = {}

    def demo_steps(n: int):
        if n not in demo_cache:
            demo_cache[n] = study.load_steps(demos.first_n(int(n)), entries)
        return demo_cache[n]

    timings["data_s"] = time.perf_counter() - t0
    log.info("study %s: stage 1/3 data ready (%.0f s): %d target demos, %d validation demos, %d videos x %d magnitudes",
             cfg.shift, timings["data_s"], demos.num_episodes, val_ds.num_episodes, cfg.data.num_videos, len(magnitudes))

    # ---- pretraining, one encoder per (magnitude, objective, seed), until the held-out loss levels off; then the
    # snapshot with the best frozen probe on the target demos (Paper B A.2). Each encoder's information (KL per
    # frame, active dims) and its probe against the random CNN's over the same inits: the gate
    t0 = time.perf_counter()
    model = dict(FITVID_PRESETS[cfg.pretrain.model])
    size = spec.target.image_size
    pc = cfg.pretrain

    def random_encoder(seed: int):
        torch.manual_seed(seed)  # the initialisation pretrain_encoder(seed=seed) starts from
        return FitVidEncoder(image_size=size, widths=model["widths"], blocks_per_stage=model["blocks_per_stage"],
                             latent_dim=model["latent_dim"], variational=True)

    probe_demos = cfg.pretrain.probe_demos or min(cfg.bc.demo_counts)
    if probe_demos > demos.num_episodes:
        raise ValueError(f"pretrain.probe_demos={probe_demos} > the {demos.num_episodes} target demos collected "
                         f"(the largest of bc.demo_counts); lower it or add a larger demo count")
    probe_train = demo_steps(probe_demos)
    probe_kw = dict(steps=pc.probe_steps, batch_size=min(64, cfg.bc.batch_size), hidden=tuple(cfg.bc.hidden[:2]),
                    seed=cfg.seed)
    info_frames = val[image_key][:512]
    random_probes = {s: study.probe_mse(random_encoder(s), probe_train, val, **probe_kw) for s in pc.seeds}
    rand_mean, rand_se = study.mean_se(list(random_probes.values()))
    random_info = {s: study.encoder_information(random_encoder(s), info_frames) for s in pc.seeds}
    log.info("study %s: random CNN probe MSE %.4f ± %.4f over %d inits (the gate)", cfg.shift, rand_mean, rand_se,
             len(pc.seeds))
    encoders, pretrain_info, encoder_rows, informative = {}, {}, [], {}
    for s in pc.seeds:
        encoder_rows.append({"magnitude": study.REFERENCE_MAGNITUDE, "objective": "random_cnn", "encoder_seed": s,
                             "probe_mse": random_probes[s], **random_info[s]})
    n_enc = len(magnitudes) * len(cfg.pretrain.objectives) * len(pc.seeds)
    for i, (m, obj, seed) in enumerate((m, obj, seed) for m in magnitudes for obj in cfg.pretrain.objectives
                                       for seed in pc.seeds):
        enc, info = study.pretrain_encoder(
            obj, videos[m], run_dir / "encoders" / f"{m}__{obj}__s{seed}.pt".replace("/", "_"), image_size=size,
            widths=model["widths"], blocks_per_stage=model["blocks_per_stage"], latent_dim=model["latent_dim"],
            steps=pc.steps, batch_frames=pc.batch_frames, lr=pc.lr, horizon=pc.horizon, beta=pc.beta,
            seed=seed, eval_every=pc.eval_every, patience=pc.patience, min_delta=pc.min_delta,
            val_fraction=pc.val_fraction, num_candidates=pc.num_candidates, desc=f"pretrain {obj} {m} s{seed}")
        sel = study.select_encoder_by_probe(enc, info["candidates"], probe_train, val, **probe_kw)
        encoders[(m, obj, seed)] = enc
        meas = study.encoder_information(enc, info_frames)
        good = bool(sel["probe_mse"] < rand_mean)
        informative[(m, obj, seed)] = good
        curve = info["curve"]
        row = {"magnitude": m, "objective": obj, "encoder_seed": seed, "steps": info["steps"],
               "stopped_early": info["stopped_early"], "first_val_loss": curve[0][2] if curve else None,
               "last_val_loss": curve[-1][2] if curve else None, "selected_step": sel["step"],
               "probe_mse": sel["probe_mse"], "random_cnn_probe_mean": rand_mean, "random_cnn_probe_se": rand_se,
               "probe_margin_in_random_se": (rand_mean - sel["probe_mse"]) / rand_se if rand_se > 0 else math.nan,
               "informative": good, **meas, "probe_mse_by_step": sel["probe_mse_by_step"], "figure": info["figure"]}
        encoder_rows.append(row)
        pretrain_info[f"{m}/{obj}/s{seed}"] = {k: v for k, v in info.items() if k != "candidates"} | {"selection": sel}
        logger.log_scalar(f"pretrain/{m}/{obj}/s{seed}/final_loss", float(info["final_loss"] or 0.0))
        logger.log_scalar(f"pretrain/{m}/{obj}/s{seed}/probe_mse", float(sel["probe_mse"]))
        log.info("study %s: stage 2/3 encoder %d/%d %s/%s seed %d: %d steps%s, snapshot %d, probe MSE %.4f (random "
                 "CNN %.4f ± %.4f: %s), KL %.1f nats/frame, %d/%d active dims", cfg.shift, i + 1, n_enc, m, obj, seed,
                 info["steps"], " (levelled off)" if info["stopped_early"] else "", sel["step"], sel["probe_mse"],
                 rand_mean, rand_se, "informative" if good else "NOT informative", meas["kl_nats_per_frame"],
                 meas["active_dims"], meas["latent_dim"])
    study.write_csv(encoder_rows, run_dir / "encoders.csv")
    timings["pretrain_s"] = time.perf_counter() - t0

    # ---- cells: the oracle once per demo count; the random CNN (frozen) and the scratch CNN once per init; every
    # pretrained encoder in every adaptation mode
    ref_cells = {"state": lambda n: [study.Cell(study.REFERENCE_MAGNITUDE, "state", "scratch", n)],
                 "random_cnn": lambda n: [study.Cell(study.REFERENCE_MAGNITUDE, "random_cnn", "frozen", n, s)
                                          for s in pc.seeds],
                 "scratch_cnn": lambda n: [study.Cell(study.REFERENCE_MAGNITUDE, "scratch_cnn", "finetune", n, s)
                                           for s in pc.seeds]}
    cells = [c for ref in cfg.bc.references for n in cfg.bc.demo_counts for c in ref_cells[ref](int(n))]
    cells += [study.Cell(m, obj, mode, int(n), seed) for m in magnitudes for obj in cfg.pretrain.objectives
              for mode in cfg.bc.modes for n in cfg.bc.demo_counts for seed in pc.seeds]
    max_steps = cfg.eval.max_steps or spec.target.horizon
    if cfg.eval.workers > 1:
        from functools import partial

        from torchrl_skills.evaluation.distributed import ShardedEvaluator, ignore_policy

        eval_env = ShardedEvaluator(partial(ignore_policy, partial(make_collection_env, spec.target, seed=cfg.eval.seed)),
                                    workers=cfg.eval.workers, backend=cfg.eval.backend, address=cfg.eval.ray_address)
    else:
        eval_env = make_collection_env(spec.target, seed=cfg.eval.seed)
    # BCConfig holds every BCSettings field (plus the sweep's own), under the same names
    bc = study.BCSettings(**{f.name: getattr(cfg.bc, f.name) for f in dataclasses.fields(study.BCSettings)})
    bc.hidden = tuple(bc.hidden)
    ctx = study.StudyContext(demos=demo_steps, val=val, encoders=encoders, make_random_encoder=random_encoder,
                             eval_env=eval_env, bc=bc, num_seeds=cfg.bc.num_seeds, keep_seeds=cfg.bc.keep_seeds,
                             eval_episodes=cfg.eval.episodes, max_steps=max_steps, seed=cfg.seed, eval_seed=cfg.eval.seed,
                             eval_seeding=cfg.eval.seeding, deterministic=cfg.eval.deterministic)
    store = study.CellStore(run_dir)

    def on_done(cell, record):
        logger.log_scalar(f"success/{cell.cell_id}", float(record["success_mean"]))

    t0 = time.perf_counter()
    try:
        records, stats = study.run_cells(cells, lambda c: study.run_study_cell(c, ctx), store,
                                         desc=f"study {cfg.shift} stage 3/3", on_done=on_done)
    finally:
        eval_env.close()
    timings["cells_s"] = time.perf_counter() - t0

    # ---- tables, verdicts and figure
    for rec in records:
        rec["shift"] = cfg.shift
        if rec["magnitude"] != study.REFERENCE_MAGNITUDE:
            rec["informative"] = informative.get((rec["magnitude"], rec["objective"], rec.get("encoder_seed")))
    columns = ["shift", "magnitude", "objective", "mode", "num_demos", "encoder_seed", "informative", "success_mean",
               "success_se", "kept_successes", "num_episodes", "kept_seeds", "kept_val_mse", "val_mse", "best_steps",
               "best_phases", "kept_best_phases", "probe_val_mse", "num_train_steps", "train_s", "eval_s", "wall_s"]
    results_csv = study.write_csv(records, run_dir / "results.csv", columns)
    order = {m: i for i, m in enumerate([study.REFERENCE_MAGNITUDE] + magnitudes)}

    def sort(rows):
        return sorted(rows, key=lambda r: (order.get(r["magnitude"], 99), r["objective"], r["mode"], str(r["num_demos"])))

    summary = sort(study.aggregate_by_encoder(records))
    pooled = sort(study.aggregate_by_encoder(records, pool_demo_counts=True))
    summary_csv = study.write_csv(summary + pooled, run_dir / "summary.csv")
    from torchrl_skills.studies.verdicts import encoder_units, final_verdicts, shift_contrasts

    units = encoder_units([r for r in records if r["magnitude"] != study.REFERENCE_MAGNITUDE])
    verdicts = final_verdicts(shift_contrasts(units, cfg.shift, informative=informative))
    verdict_cols = ["shift", "test", "objective", "num_demos", "terms", "estimate", "se", "se_bootstrap", "se_binomial",
                    "ci", "p_support", "p_contradict", "p_support_holm", "p_contradict_holm", "mdd", "verdict", "why"]
    verdicts_csv = study.write_csv(verdicts, run_dir / "verdicts.csv", verdict_cols)
    for v in verdicts:
        est = v["estimate"]
        log.info("study %s: %s (%s, %s demos) %s = %s: %s%s", cfg.shift, v["test"], v["objective"], v["num_demos"],
                 v["terms"], est if isinstance(est, str) else f"{est:+.3f} ± {v['se']:.3f} (p {v['p_support']:.3f}, "
                 f"Holm in this shift {v.get('p_support_holm', float('nan')):.3f}, MDD {v['mdd']:.3f})", v["verdict"],
                 f" ({v['why']})" if v.get("why") else "")
    figure = study.plot_shift_results(pooled, run_dir / "figure.png", magnitudes=magnitudes,
                                      title=f"{cfg.shift} shift ({spec.target.suite}: {', '.join(spec.target.tasks)})",
                                      xlabel=f"{cfg.shift} shift magnitude")
    timings["total_s"] = time.perf_counter() - t_start
    cell_walls = [r["wall_s"] for r in records if "wall_s" in r]
    return {
        "shift": cfg.shift,
        "magnitudes": magnitudes,
        "cells_run": stats["run"],
        "cells_skipped": stats["skipped"],
        "summary": summary,
        "pooled": pooled,
        "verdicts": verdicts,
        "random_cnn_probe": {"mean": rand_mean, "se": rand_se, "by_init": random_probes},
        "results_csv": str(results_csv),
        "summary_csv": str(summary_csv),
        "verdicts_csv": str(verdicts_csv),
        "figure": str(figure),
        "timings": timings,
        "mean_cell_wall_s": sum(cell_walls) / len(cell_walls) if cell_walls else 0.0,
        "pretrain": pretrain_info,
        "encoders": encoder_rows,
        "encoders_csv": str(run_dir / "encoders.csv"),
    }
